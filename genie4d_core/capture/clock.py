"""Device → host clock alignment from one-way message timing.

Every client message may carry ``sent_ns`` (device clock at send). The host notes its own receive time; the
difference ``host_recv - device_sent = offset + delay`` with ``delay >= 0``, so the *lower envelope* of the
differences tracks the offset. The aligner keeps the minimum per ``window_s`` of device time, fits a line through
the last ``windows`` minima (slope = drift), and moves the applied offset toward the fit by at most
``max_slew_ppm`` of elapsed device time, so published stamps never jump and stay monotonic: frames and IMU use
one mapping, because they share the device clock.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass
class ClockEstimate:
    offset_ns: int  # applied: host = device + offset
    drift_ppm: float  # fitted drift of the host clock relative to the device clock
    samples: int
    min_delay_spread_ns: int  # spread of the window minima around the fit (how good the estimate is)


class ClockAligner:
    def __init__(self, window_s: float = 1.0, windows: int = 30, max_slew_ppm: float = 2000.0):
        self.window_ns = int(window_s * 1e9)
        self.max_slew = max_slew_ppm * 1e-6
        self._minima: deque[tuple[int, int]] = deque(maxlen=windows)  # (device_ns, host - device)
        self._cur_window: int | None = None
        self._cur_min: tuple[int, int] | None = None
        self._offset: float | None = None
        self._target: float | None = None
        self._slope = 0.0
        self._last_update_dev: int | None = None
        self.samples = 0
        self._spread = 0

    def observe(self, device_ns: int, host_ns: int) -> None:
        d = int(host_ns) - int(device_ns)
        self.samples += 1
        w = int(device_ns) // self.window_ns
        if self._offset is None:
            self._offset = self._target = float(d)
            self._last_update_dev = int(device_ns)
        if self._cur_window is None or w != self._cur_window:
            if self._cur_min is not None:
                self._minima.append(self._cur_min)
                self._refit()
            self._cur_window, self._cur_min = w, (int(device_ns), d)
        elif d < self._cur_min[1]:
            self._cur_min = (int(device_ns), d)
        # a sample below the current estimate proves the offset is at most d; until the fit has data it
        # becomes the target (reached through the slew limit, so the mapping stays monotonic)
        if len(self._minima) < 3 and d < self._target:
            self._target = float(d)

    def _refit(self) -> None:
        pts = np.array(self._minima, dtype=np.float64)
        if len(pts) >= 3 and pts[-1, 0] - pts[0, 0] > 0:
            x = pts[:, 0] - pts[-1, 0]
            slope, intercept = np.polyfit(x, pts[:, 1], 1)
            self._slope = float(slope)
            self._target = float(intercept)
            self._spread = int(np.max(np.abs(pts[:, 1] - (slope * x + intercept))))
        else:
            self._target = float(pts[:, 1].min())

    def to_host(self, device_ns: int) -> int:
        """Host stamp [ns] of a device stamp; the applied offset slews toward the estimate."""
        if self._offset is None:
            raise RuntimeError("ClockAligner.to_host before any observation")
        dev = int(device_ns)
        if self._last_update_dev is not None and dev > self._last_update_dev:
            step = self.max_slew * (dev - self._last_update_dev)
            target = self._target + self._slope * (dev - (self._minima[-1][0] if self._minima else dev))
            self._offset += float(np.clip(target - self._offset, -step, step))
            self._last_update_dev = dev
        return dev + round(self._offset)

    def estimate(self) -> ClockEstimate:
        return ClockEstimate(round(self._offset or 0.0), self._slope * 1e6, self.samples, self._spread)
