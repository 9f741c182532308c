"""Shedding images when the odometry falls behind: the queue is thinned evenly, the newest image kept."""
from __future__ import annotations

import numpy as np
import pytest

from genie4d_core.slam.backlog import thinning_drop_index

INTERVAL_NS = 50_000_000  # 20 Hz


def _shed(n_arrivals: int, capacity: int) -> list[int]:
    """Images arriving at 20 Hz into a queue of ``capacity`` that nothing drains; stamps left in it."""
    queue: list[int] = []
    for k in range(n_arrivals):
        if len(queue) >= capacity:
            del queue[thinning_drop_index(queue, previous_ns=0)]
        queue.append((k + 1) * INTERVAL_NS)
    return queue


def test_a_backlog_is_thinned_evenly_and_keeps_the_newest_image() -> None:
    kept = _shed(16, 8)  # twice what fits
    assert len(kept) == 8 and kept[-1] == 16 * INTERVAL_NS
    gaps = np.diff([0, *kept]) / INTERVAL_NS
    assert gaps.max() <= 3, gaps  # dropping the oldest would leave one pause of 8 intervals
    assert gaps.max() - gaps.min() <= 2, gaps


def test_a_long_backlog_spreads_the_gaps_instead_of_one_pause() -> None:
    kept = _shed(80, 8)  # 4 s of images into 8 slots
    gaps = np.diff([0, *kept]) / INTERVAL_NS
    assert gaps.max() <= 2.5 * gaps.mean(), gaps


def test_without_a_previous_image_the_oldest_goes_first() -> None:
    queue = [k * INTERVAL_NS for k in range(1, 6)]
    assert thinning_drop_index(queue, previous_ns=None) == 0
    assert thinning_drop_index(queue, previous_ns=0) == 0  # every removal leaves 2 intervals: the oldest wins ties


def test_the_image_between_the_closest_neighbours_is_shed() -> None:
    assert thinning_drop_index([100, 200, 210, 400], previous_ns=0) == 1  # 200 sits between 100 and 210
    assert thinning_drop_index([5], previous_ns=0) == 0
    with pytest.raises(ValueError):
        thinning_drop_index([], previous_ns=0)
