"""A flat binary visual vocabulary over ORB descriptors (256 bit) and the bag of words of one image.

Words are cluster centres of ORB descriptors found by k-majority (k-means under the Hamming distance, each centre
the bitwise majority of its members), trained by :func:`train_vocabulary` on images of training worlds. A bag of words
is a sparse, L1-normalised tf-idf vector: word ids (sorted) and weights. Two bags score
``sum_w min(a_w, b_w)`` in [0, 1] (the L1 score of DBoW-style place recognition).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

DESCRIPTOR_BYTES = 32
"""ORB descriptor size [bytes] (256 bits)."""


@dataclass(frozen=True)
class Vocabulary:
    """``words`` (W, 32) uint8 binary centres; ``idf`` (W,) inverse document frequency of each word."""

    words: np.ndarray
    idf: np.ndarray

    def __post_init__(self) -> None:
        if self.words.ndim != 2 or self.words.shape[1] != DESCRIPTOR_BYTES or self.words.dtype != np.uint8:
            raise ValueError(f"vocabulary words must be (W, {DESCRIPTOR_BYTES}) uint8, got {self.words.shape} "
                             f"{self.words.dtype}")
        if self.idf.shape != (len(self.words),):
            raise ValueError("vocabulary idf must have one weight per word")

    @property
    def size(self) -> int:
        return len(self.words)

    def assign(self, descriptors: np.ndarray) -> np.ndarray:
        """(N,) nearest word of each (N, 32) uint8 descriptor (Hamming)."""
        if len(descriptors) == 0:
            return np.zeros(0, np.int64)
        return _nearest(descriptors, self.words)

    def bow(self, descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bag of words of one image: (word ids (K,) int64 sorted, weights (K,) float64 summing to 1)."""
        w = self.assign(descriptors)
        if len(w) == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        ids, counts = np.unique(w, return_counts=True)
        weights = counts / len(w) * self.idf[ids]
        total = weights.sum()
        return ids, (weights / total if total > 0 else np.full(len(ids), 1.0 / len(ids)))

    def save(self, path: str | Path) -> None:
        np.savez_compressed(path, words=self.words, idf=self.idf)

    @classmethod
    def load(cls, path: str | Path) -> Vocabulary:
        try:
            with np.load(path) as z:
                return cls(np.asarray(z["words"], np.uint8), np.asarray(z["idf"], np.float64))
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path}: not a genie4d place vocabulary ({exc})") from exc


def bow_score(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> float:
    """L1 similarity of two bags of words in [0, 1]."""
    common, ia, ib = np.intersect1d(a[0], b[0], assume_unique=True, return_indices=True)
    return float(np.minimum(a[1][ia], b[1][ib]).sum()) if len(common) else 0.0


def _nearest(descriptors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    matches = cv2.BFMatcher(cv2.NORM_HAMMING).match(np.ascontiguousarray(descriptors, np.uint8),
                                                    np.ascontiguousarray(centres, np.uint8))
    out = np.empty(len(descriptors), np.int64)
    for m in matches:
        out[m.queryIdx] = m.trainIdx
    return out


def _majority(bits: np.ndarray) -> np.ndarray:
    """Bitwise majority of (N, 256) bool rows -> (32,) uint8."""
    return np.packbits(bits.mean(axis=0) > 0.5)


def train_vocabulary(images_descriptors: list[np.ndarray], n_words: int = 1024, iterations: int = 8,
                     seed: int = 0, max_descriptors: int = 200_000) -> Vocabulary:
    """k-majority clustering of the descriptors of many images (a list of (N_i, 32) uint8 arrays, one per image);
    the idf of a word is log(images / images containing it)."""
    per_image = [np.asarray(d, np.uint8).reshape(-1, DESCRIPTOR_BYTES) for d in images_descriptors]
    allv = np.concatenate([d for d in per_image if len(d)]) if any(len(d) for d in per_image) else None
    if allv is None or len(allv) < n_words:
        raise ValueError(f"{0 if allv is None else len(allv)} descriptors cannot make {n_words} words")
    rng = np.random.default_rng(seed)
    if len(allv) > max_descriptors:
        allv = allv[rng.choice(len(allv), max_descriptors, replace=False)]
    centres = allv[rng.choice(len(allv), n_words, replace=False)].copy()
    bits = np.unpackbits(allv, axis=1).astype(bool)
    for _ in range(iterations):
        assign = _nearest(allv, centres)
        order = np.argsort(assign, kind="stable")
        bounds = np.searchsorted(assign[order], np.arange(n_words + 1))
        for w in range(n_words):
            members = order[bounds[w]:bounds[w + 1]]
            if len(members):
                centres[w] = _majority(bits[members])
            else:  # an empty word restarts at a random descriptor
                centres[w] = allv[rng.integers(len(allv))]
    present = np.zeros(n_words)
    for d in per_image:
        if len(d):
            present[np.unique(_nearest(d, centres))] += 1
    idf = np.log(len(per_image) / np.maximum(present, 1.0))
    return Vocabulary(centres, np.maximum(idf, 1e-3))
