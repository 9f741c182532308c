"""Training the place vocabulary on ORB descriptors of synthetic training worlds (seeds apart from every evaluation
seed), so the shipped vocabulary is our own."""
from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from genie4d_core.slam.loop.vocabulary import Vocabulary, train_vocabulary

log = logging.getLogger("genie4d.slam.loop")

TRAINING_SEEDS = tuple(range(500, 506))
"""Synthetic worlds the shipped vocabulary was trained on (the VIO matrix uses 0-9 and 100-109)."""


def training_descriptors(presets: Sequence[str], seeds: Sequence[int], duration_s: float, every_n_frames: int,
                         orb_features: int = 600, progress: bool = False) -> list[np.ndarray]:
    """ORB descriptors of every ``every_n_frames``-th frame of each preset x seed (default trajectories)."""
    from tqdm import tqdm

    from genie4d_core.synth import generate

    orb = cv2.ORB_create(nfeatures=orb_features, fastThreshold=10)
    jobs = [(p, s) for p in presets for s in seeds]
    out: list[np.ndarray] = []
    for preset, seed in tqdm(jobs, desc="vocabulary images", disable=not progress):
        seq = generate(preset, int(seed), duration_s)
        for index in range(0, len(seq.frame_times_ns()), every_n_frames):
            img = seq.render_frame(index).image
            gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
            _, desc = orb.detectAndCompute(gray, None)
            if desc is not None:
                out.append(desc)
    return out


def train_place_vocabulary(out: str | Path, presets: Sequence[str] = ("euroc", "tum-dynamic", "phone"),
                           seeds: Sequence[int] = TRAINING_SEEDS, duration_s: float = 30.0, every_n_frames: int = 10,
                           n_words: int = 1024, iterations: int = 8, seed: int = 0,
                           progress: bool = False) -> Vocabulary:
    """Render the training worlds, cluster their descriptors and save the vocabulary to ``out`` (.npz)."""
    descs = training_descriptors(presets, seeds, duration_s, every_n_frames, progress=progress)
    log.info("vocabulary: %d images, %d descriptors", len(descs), sum(len(d) for d in descs))
    vocab = train_vocabulary(descs, n_words=n_words, iterations=iterations, seed=seed)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    vocab.save(out)
    return vocab
