"""Saved place maps: the keyframes a :class:`~genie4d_core.slam.loop.LoopCloser` has joined into its map frame, written
to a folder and read back, so a later run on the same place localises against them.

A folder holds ``places.json`` (format, version, counts, the camera, the vocabulary's digest, free ``extra``
metadata) and ``places.npz``: per keyframe its stamp, segment, path length, optimised pose ``T_map_body``, bag of
words, and its landmarks (ORB descriptors at their pixels, positions in the map frame), concatenated with offsets.
Only keyframes in the map's frame are saved (a segment that never re-joined has no known place in it).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.slam.loop.vocabulary import DESCRIPTOR_BYTES, Vocabulary

FORMAT = "genie4d-place-map"
VERSION = 1
_ARRAYS = ("t_ns", "segment", "path_m", "T_map_body", "lm_offsets", "lm_desc", "lm_map", "bow_offsets", "bow_words",
           "bow_weights")


def vocabulary_digest(vocabulary: Vocabulary) -> str:
    """SHA-256 of a vocabulary's words and weights: a map's bags of words are only comparable under the same one."""
    h = hashlib.sha256(np.ascontiguousarray(vocabulary.words).tobytes())
    h.update(np.ascontiguousarray(vocabulary.idf, np.float64).tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class SavedKeyframe:
    t_ns: int
    segment: int
    path_m: float
    T_map_body: np.ndarray  # (4, 4)
    bow: tuple[np.ndarray, np.ndarray]  # word ids (B,), weights (B,)
    lm_desc: np.ndarray  # (M, 32) uint8
    lm_map: np.ndarray  # (M, 3) landmark positions in the map frame [m]


@dataclass(frozen=True)
class PlaceMap:
    keyframes: list[SavedKeyframe]
    vocabulary_sha256: str
    meta: dict


def write_place_map(folder: str | Path, keyframes: list[SavedKeyframe], vocabulary: Vocabulary,
                    meta: dict | None = None) -> Path:
    """Write ``keyframes`` to ``folder`` (created; files replaced). Returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lm_n = np.array([len(k.lm_desc) for k in keyframes], np.int64)
    bow_n = np.array([len(k.bow[0]) for k in keyframes], np.int64)
    arrays = {
        "t_ns": np.array([k.t_ns for k in keyframes], np.int64),
        "segment": np.array([k.segment for k in keyframes], np.int64),
        "path_m": np.array([k.path_m for k in keyframes], np.float64),
        "T_map_body": np.array([k.T_map_body for k in keyframes], np.float64).reshape(-1, 4, 4),
        "lm_offsets": np.concatenate([[0], np.cumsum(lm_n)]).astype(np.int64),
        "lm_desc": np.concatenate([k.lm_desc for k in keyframes] or [np.zeros((0, DESCRIPTOR_BYTES))]
                                  ).astype(np.uint8).reshape(-1, DESCRIPTOR_BYTES),
        "lm_map": np.concatenate([k.lm_map for k in keyframes] or [np.zeros((0, 3))]).astype(np.float64
                                                                                               ).reshape(-1, 3),
        "bow_offsets": np.concatenate([[0], np.cumsum(bow_n)]).astype(np.int64),
        "bow_words": np.concatenate([k.bow[0] for k in keyframes] or [np.zeros(0)]).astype(np.int64),
        "bow_weights": np.concatenate([k.bow[1] for k in keyframes] or [np.zeros(0)]).astype(np.float64),
    }
    tmp = folder / "places.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    tmp.replace(folder / "places.npz")
    info = {"format": FORMAT, "version": VERSION, "keyframes": len(keyframes), "landmarks": int(lm_n.sum()),
            "vocabulary_sha256": vocabulary_digest(vocabulary), "vocabulary_words": vocabulary.size,
            **(meta or {})}
    (folder / "places.json").write_text(json.dumps(info, indent=2))
    return folder


def read_place_map(folder: str | Path) -> PlaceMap:
    """Read a folder written by :func:`write_place_map`; ConfigError naming what is wrong when it is not one."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"place map {folder}: no such folder")
    try:
        info = json.loads((folder / "places.json").read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"place map {folder}: places.json is missing or unreadable ({exc})") from None
    if not isinstance(info, dict) or info.get("format") != FORMAT or info.get("version") != VERSION:
        raise ConfigError(f"place map {folder}: not a {FORMAT} version {VERSION} (places.json says "
                          f"{info.get('format') if isinstance(info, dict) else info!r})")
    try:
        with np.load(folder / "places.npz") as z:
            a = {k: np.asarray(z[k]) for k in _ARRAYS}
    except (OSError, KeyError, ValueError, EOFError) as exc:
        raise ConfigError(f"place map {folder}: places.npz is missing, truncated or incomplete ({exc})") from None
    n = len(a["t_ns"])
    lo, bo = a["lm_offsets"], a["bow_offsets"]
    consistent = (n == info.get("keyframes") and all(len(a[k]) == n for k in ("segment", "path_m", "T_map_body"))
                  and a["T_map_body"].shape[1:] == (4, 4) and lo.shape == (n + 1,) and bo.shape == (n + 1,)
                  and lo[0] == 0 and bo[0] == 0 and np.all(np.diff(lo) >= 0) and np.all(np.diff(bo) >= 0)
                  and lo[-1] == len(a["lm_desc"]) == len(a["lm_map"]) and bo[-1] == len(a["bow_words"])
                  == len(a["bow_weights"]) and a["lm_desc"].shape[1:] == (DESCRIPTOR_BYTES,)
                  and a["lm_map"].shape[1:] == (3,) and np.all(np.isfinite(a["T_map_body"]))
                  and np.all(np.isfinite(a["lm_map"])))
    if not consistent:
        raise ConfigError(f"place map {folder}: places.npz does not match places.json or is inconsistent")
    words_max = int(info.get("vocabulary_words", 0))
    if len(a["bow_words"]) and (a["bow_words"].min() < 0 or a["bow_words"].max() >= words_max):
        raise ConfigError(f"place map {folder}: word ids outside its vocabulary of {words_max}")
    kfs = [SavedKeyframe(int(a["t_ns"][i]), int(a["segment"][i]), float(a["path_m"][i]), a["T_map_body"][i].copy(),
                         (a["bow_words"][bo[i]:bo[i + 1]].copy(), a["bow_weights"][bo[i]:bo[i + 1]].copy()),
                         a["lm_desc"][lo[i]:lo[i + 1]].astype(np.uint8), a["lm_map"][lo[i]:lo[i + 1]].copy())
           for i in range(n)]
    return PlaceMap(kfs, str(info.get("vocabulary_sha256", "")), info)
