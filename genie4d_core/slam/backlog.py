"""Which image to shed when the odometry falls behind the camera.

Dropping the oldest queued images leaves one long pause (a full queue of 8 at 20 Hz is 0.4 s without images), and a
machine that stays busy makes such pauses one after another: the KLT tracks break and the IMU carries the pose
alone. Thinning keeps the tracks: the image shed is the one whose neighbours are closest in time, so a backlog
turns the stream into 10 Hz, then 6.7 Hz, ... with the gaps spread evenly, and the newest image is always kept.
"""
from __future__ import annotations

from collections.abc import Sequence


def thinning_drop_index(stamps_ns: Sequence[int], previous_ns: int | None = None) -> int:
    """Index (into ``stamps_ns``, oldest first) of the image to shed: the one whose removal leaves the shortest gap
    between its neighbours, ties to the oldest. ``previous_ns``: stamp of the last image taken for processing (the
    oldest queued image's left neighbour); None (nothing processed yet) makes shedding the oldest cost only its own
    interval, so it goes first. The newest
    image is never chosen while there are two or more. Raises ValueError on an empty queue."""
    n = len(stamps_ns)
    if n == 0:
        raise ValueError("thinning_drop_index: no image queued")
    if n == 1:
        return 0
    best_i, best_gap = 0, None
    for i in range(n - 1):
        left = stamps_ns[i - 1] if i > 0 else previous_ns
        gap = stamps_ns[i + 1] - (left if left is not None else stamps_ns[i])
        if best_gap is None or gap < best_gap:
            best_i, best_gap = i, gap
    return best_i
