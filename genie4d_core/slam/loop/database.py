"""Keyframe database for place recognition: an inverted file from word to (keyframe, weight), so a query touches only
the keyframes that share words with it and stays fast as the map grows."""
from __future__ import annotations

import numpy as np


class PlaceDatabase:
    """Bags of words of keyframes, by an integer key (added in increasing order)."""

    def __init__(self, n_words: int) -> None:
        self.n_words = int(n_words)
        self._keys: list[int] = []
        self._post_rows: list[list[int]] = [[] for _ in range(self.n_words)]
        self._post_w: list[list[float]] = [[] for _ in range(self.n_words)]
        self._arrays: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # word -> packed posting list (cache)

    def __len__(self) -> int:
        return len(self._keys)

    @property
    def keys(self) -> list[int]:
        return list(self._keys)

    def add(self, key: int, bow: tuple[np.ndarray, np.ndarray]) -> None:
        if self._keys and key <= self._keys[-1]:
            raise ValueError(f"keys must increase: {key} after {self._keys[-1]}")
        row = len(self._keys)
        self._keys.append(int(key))
        for w, x in zip(bow[0].tolist(), bow[1].tolist(), strict=True):
            self._post_rows[w].append(row)
            self._post_w[w].append(x)
            self._arrays.pop(w, None)

    def _posting(self, w: int) -> tuple[np.ndarray, np.ndarray]:
        arr = self._arrays.get(w)
        if arr is None:
            arr = (np.asarray(self._post_rows[w], np.int64), np.asarray(self._post_w[w], np.float64))
            self._arrays[w] = arr
        return arr

    def query(self, bow: tuple[np.ndarray, np.ndarray], max_key: int | None = None, top: int = 5
              ) -> list[tuple[int, float]]:
        """The ``top`` keyframes most similar to ``bow`` (key, L1 score), best first; only keys ≤ ``max_key``."""
        n = len(self._keys)
        if n == 0 or len(bow[0]) == 0:
            return []
        rows, vals = [], []
        for w, x in zip(bow[0].tolist(), bow[1].tolist(), strict=True):
            r, v = self._posting(w)
            if len(r):
                rows.append(r)
                vals.append(np.minimum(v, x))
        if not rows:
            return []
        scores = np.bincount(np.concatenate(rows), weights=np.concatenate(vals), minlength=n)
        if max_key is not None:
            limit = int(np.searchsorted(np.asarray(self._keys), max_key, side="right"))
            scores = scores[:limit]
        if len(scores) == 0:
            return []
        k = min(top, len(scores))
        best = np.argpartition(-scores, k - 1)[:k]
        best = best[np.argsort(-scores[best])]
        return [(self._keys[i], float(scores[i])) for i in best if scores[i] > 0]
