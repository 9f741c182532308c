"""A long revisiting motion inside the synthetic street: laps of a stadium-shaped circuit (two straights joined by
half circles) around the street's middle, the camera looking outward at the façades and the end walls, slightly
down. The loop-closure benchmark's long run (three laps, about five minutes): every place comes back once a lap.

The body starts at rest (``still_s``) in the middle of the southern straight, speeds up smoothly over ``ramp_s``,
drives ``laps`` laps counter-clockwise at ``speed_mps`` and slows down to rest at its start. The path and the look
direction are sampled at 100 Hz and low-passed (:meth:`SplineTrajectory.from_recorded`, ``smoothing_s``) so the
curvature steps between straights and arcs reach the IMU as smooth accelerations.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from genie4d_core.geometry import so3_batch as _so3
from genie4d_core.synth.trajectory import SplineTrajectory, look_mount

CIRCUIT_NAME = "circuit"
"""The name ``--trajectory`` takes for this motion (instead of a file)."""


@dataclass(frozen=True)
class CircuitConfig:
    laps: int = 3
    half_length_m: float = 22.0
    """Half the length of each straight [m] (the street is 80 m long between its end walls)."""
    radius_m: float = 4.0
    """Radius of the half circles = half the distance between the straights [m] (the street is 18 m wide)."""
    height_m: float = 1.5
    speed_mps: float = 1.2
    still_s: float = 3.0
    ramp_s: float = 4.0
    pitch_down_deg: float = 10.0
    smoothing_s: float = 0.25
    start_ns: int = 1_403_636_579_763_555_584

    def __post_init__(self) -> None:
        if self.laps < 1 or self.half_length_m <= 0 or self.radius_m <= 0 or self.speed_mps <= 0 or \
                self.ramp_s <= 0 or self.still_s < 0:
            raise ValueError(f"circuit: laps >= 1 and positive lengths, speed and ramp; got {self}")

    @property
    def perimeter_m(self) -> float:
        return 4.0 * self.half_length_m + 2.0 * np.pi * self.radius_m


def _on_circuit(s_m: np.ndarray, L: float, r: float) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) positions and (N,) travel headings [rad] at arc lengths ``s_m`` from the middle of the southern
    straight, counter-clockwise."""
    P = 4.0 * L + 2.0 * np.pi * r
    s = np.mod(np.asarray(s_m, float) + L, P)  # from the south-west corner
    xy = np.zeros((len(s), 2))
    heading = np.zeros(len(s))
    arc = np.pi * r
    south = s < 2 * L
    east = (s >= 2 * L) & (s < 2 * L + arc)
    north = (s >= 2 * L + arc) & (s < 4 * L + arc)
    west = s >= 4 * L + arc
    xy[south] = np.column_stack([-L + s[south], np.full(south.sum(), -r)])
    heading[south] = 0.0
    a = (s[east] - 2 * L) / r - np.pi / 2  # angle on the eastern half circle
    xy[east] = np.column_stack([L + r * np.cos(a), r * np.sin(a)])
    heading[east] = a + np.pi / 2
    xy[north] = np.column_stack([L - (s[north] - 2 * L - arc), np.full(north.sum(), r)])
    heading[north] = np.pi
    a = (s[west] - 4 * L - arc) / r + np.pi / 2
    xy[west] = np.column_stack([-L + r * np.cos(a), r * np.sin(a)])
    heading[west] = a + np.pi / 2
    return xy, heading


def circuit_trajectory(T_body_cam: np.ndarray, config: CircuitConfig | None = None) -> SplineTrajectory:
    """The body trajectory of a camera mounted with ``T_body_cam`` (4x4) driving the circuit (see the module)."""
    cfg = config or CircuitConfig()
    rate_hz = 100.0
    dt = 1.0 / rate_hz
    distance = cfg.laps * cfg.perimeter_m
    # Speed profile: still, a smoothstep ramp up, cruise, a ramp down that ends at rest at the total distance.
    ramp_distance = 0.5 * cfg.speed_mps * cfg.ramp_s
    cruise_s = max(distance - 2.0 * ramp_distance, 0.0) / cfg.speed_mps
    total_s = cfg.still_s + 2.0 * cfg.ramp_s + cruise_s
    t = np.arange(0.0, total_s + 1.0 + dt / 2, dt)  # one more still second at the end

    def smooth(u: np.ndarray) -> np.ndarray:
        u = np.clip(u, 0.0, 1.0)
        return u * u * (3.0 - 2.0 * u)

    v = cfg.speed_mps * (smooth((t - cfg.still_s) / cfg.ramp_s)
                         - smooth((t - cfg.still_s - cfg.ramp_s - cruise_s) / cfg.ramp_s))
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    s *= distance / max(s[-1], 1e-9)  # exactly the laps (the numeric integral is off by a hair)
    xy, heading = _on_circuit(s, cfg.half_length_m, cfg.radius_m)
    heading = np.unwrap(heading)
    yaw = heading - np.pi / 2  # outward: the right of a counter-clockwise travel
    pitch = np.radians(cfg.pitch_down_deg)
    R_look = _so3.exp(np.column_stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw])) @ \
        _so3.exp(np.array([0.0, pitch, 0.0]))[None]
    R = R_look @ look_mount(np.asarray(T_body_cam, float)[:3, :3])[None]
    p = np.column_stack([xy, np.full(len(t), cfg.height_m)])
    t_ns = cfg.start_ns + np.round(t * 1e9).astype(np.int64)
    return SplineTrajectory.from_recorded(t_ns, p, _so3.matrix_to_quat_xyzw(R), smoothing_s=cfg.smoothing_s,
                                          rate_hz=rate_hz)
