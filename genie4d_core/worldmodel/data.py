"""Object point trajectories and true actions from the synthetic worlds, and the window sampler of training.

Each dynamic object of a synthetic scene (``genie4d_core.synth``; preset object counts, e.g. tum-dynamic = 1 cyclist
+ 3 walkers) gives one :class:`ObjectTrajectory`: ``n_points`` surface points fixed on its parts (the ground-truth
3D point-track anchors of ``synth.tracks``, all faces but the bottom) sampled every ``step_s`` seconds in the world
frame (z up, metres), plus the true action of every step interval. These are **ground-truth 4D points** (no
rendering). Training augments them with random subsets, one-sided (partial-view) subsets and noise so that the
encoder also takes the partial clouds of a real perception stage; optionally (``DataConfig.visibility``,
``DataConfig.perceived``) with the points the camera saw, or with what the semantic-4D runner itself showed of the
object (:mod:`.perceived`, rendered and run once, then cached), carried along the object's true motion.

Window layout (:class:`WindowSampler`): L consecutive steps of one object, step 0 = context (t−1), step 1 = the
"current" step t whose point centroid is the window's translation anchor (all L point sets are expressed relative to
it; with ``canonical`` the window is also rotated about z so that the principal horizontal axis of the current
step's points is the x axis, see :func:`canonical_yaw`; for ``motion_aligned_classes`` its sign follows the step
t−1 -> t, see :func:`motion_aligned_yaw`; with ``heading_tracking`` the yaw is the object's heading tracked over
its whole trajectory up to t, see :func:`heading_step`), steps 2..L−1 = the future.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.synth.presets import get_preset
from genie4d_core.synth.scene import ACTION_NAMES, build_scene
from genie4d_core.synth.tracks import anchor_positions, sample_track_anchors

N_ACTIONS = len(ACTION_NAMES)


@dataclass(frozen=True)
class DataConfig:
    """Which synthetic worlds and how they are cut into steps."""

    preset: str = "tum-dynamic"
    """Synthetic preset (its n_cyclists / n_walkers decide the objects per scene)."""
    seeds: tuple[int, ...] = tuple(range(48))
    """Generator seeds (training: < 1000; held-out: >= 1000)."""
    duration_s: float = 60.0
    """Scene length [s] (no rendering, so long scenes are cheap)."""
    step_s: float = 0.2
    """World-model time step [s] (action spans are 0.8–2.5 s, i.e. 4–12 steps)."""
    n_points: int = 64
    """Surface points per object and step."""
    visibility: bool = False
    """Also render each scene's camera (geometry only) and record which points it sees at each step
    (``ObjectTrajectory.visible``, for ``AugmentConfig.visible_prob``)."""
    perceived: bool = False
    """Also run each scene through the semantic-4D runner and keep what it shows of each object at each step
    (``ObjectTrajectory.perceived``, for ``AugmentConfig.perceived_prob``; cached). Added by
    :func:`.perceived.with_perceived_views`, which training applies to its data set: this module sits below the
    perception stage and does not run it."""


@dataclass(frozen=True, eq=False)
class ObjectTrajectory:
    """One dynamic object of one scene sampled every step."""

    seed: int
    instance_id: int
    class_id: int
    kind: str
    """``cyclist`` or ``walker``."""
    t_s: np.ndarray
    """(S,) step times [s since sequence start]."""
    points_m: np.ndarray
    """(S, N, 3) float32 world-frame surface points [m]."""
    heading_rad: np.ndarray
    """(S,) yaw of the object frame in the world [rad]."""
    action: np.ndarray
    """(S−1,) int true action of step interval [t_k, t_k+1) (the action at its midpoint)."""
    pure: np.ndarray
    """(S−1,) bool: the interval lies inside one action span (no action change within the step)."""
    visible: np.ndarray | None = None
    """(S, N) bool: the point is seen by the sequence's camera at that step (``DataConfig.visibility``), or None."""
    perceived: tuple[np.ndarray | None, ...] | None = None
    """Per step: the object's points as the perception stage showed them, (n, 3) float32 in the object's body frame
    (relative to the centroid of ``points_m``, rotated by −``heading_rad``), or None where it was not found
    (``DataConfig.perceived``); None without."""


def object_trajectories(seed: int, cfg: DataConfig) -> list[ObjectTrajectory]:
    """Every dynamic object of scene ``seed`` as an :class:`ObjectTrajectory`."""
    if cfg.step_s <= 0 or cfg.duration_s < 3 * cfg.step_s:
        raise ConfigError(f"step_s={cfg.step_s} must be > 0 and duration_s={cfg.duration_s} at least 3 steps")
    if cfg.n_points < 8:
        raise ConfigError(f"n_points={cfg.n_points} too small (>= 8)")
    p = get_preset(cfg.preset)
    scene = build_scene(int(seed), cfg.duration_s, n_cyclists=p.n_cyclists, n_walkers=p.n_walkers, mono=True)
    anchors = sample_track_anchors(scene, int(seed), 0, cfg.n_points)
    n_steps = int(np.floor(cfg.duration_s / cfg.step_s + 1e-9)) + 1
    t = np.arange(n_steps) * cfg.step_s
    pts = np.stack([anchor_positions(scene, anchors, float(tk)) for tk in t]).astype(np.float32)  # (S, K·N, 3)
    vis = None
    if cfg.visibility:
        from genie4d_core.worldmodel.visibility import sequence_visibility

        vis = sequence_visibility(cfg.preset, int(seed), cfg.duration_s, t,
                                  [pts[:, anchors.object_index == k] for k in range(len(scene.objects))])
    headings = np.array([[o.plan.evaluate(float(tk))[3] for tk in t] for o in scene.objects]).reshape(-1, len(t))
    out = []
    for k, obj in enumerate(scene.objects):
        sel = anchors.object_index == k
        plan = obj.plan
        mid = 0.5 * (t[:-1] + t[1:])
        seg_mid = np.clip(np.searchsorted(plan.t0_s, mid, side="right") - 1, 0, len(plan.t0_s) - 1)
        seg_a = np.clip(np.searchsorted(plan.t0_s, t[:-1] + 1e-9, side="right") - 1, 0, len(plan.t0_s) - 1)
        seg_b = np.clip(np.searchsorted(plan.t0_s, t[1:] - 1e-9, side="right") - 1, 0, len(plan.t0_s) - 1)
        out.append(ObjectTrajectory(int(seed), obj.instance_id, obj.class_id, obj.kind, t, pts[:, sel],
                                    headings[k], plan.action[seg_mid].astype(np.int64), seg_a == seg_b,
                                    None if vis is None else vis[k]))
    return out


def build_dataset(cfg: DataConfig) -> list[ObjectTrajectory]:
    """All objects of all ``cfg.seeds``."""
    return [o for s in cfg.seeds for o in object_trajectories(s, cfg)]


@dataclass(frozen=True)
class AugmentConfig:
    """Point-set augmentation of training windows (imitates partial, noisy perception output)."""

    min_points: int = 24
    """Fewest points kept per step (the count is drawn per batch in [min_points, N])."""
    partial_prob: float = 0.5
    """Probability that a window keeps the points facing a random horizontal direction instead of a random
    subset (the same points at every step of the window)."""
    noise_m: float = 0.005
    """Gaussian point noise σ [m] (independent per step)."""
    visible_prob: float = 0.0
    """Probability that a window keeps the points the camera saw at its current step (trajectories with
    ``visible``, at least ``min_visible`` of them seen; the same points at every step, as the runner's registered
    history holds them) instead of a random subset or side."""
    min_visible: int = 8
    """Fewest seen points for a visible-view window."""
    perceived_prob: float = 0.0
    """Probability that a window carries what perception showed of the object at its current step
    (trajectories with ``perceived``, at least ``min_perceived`` points) along the object's true motion, instead of
    true surface points (the same points at every step, as the runner's registered history holds them)."""
    min_perceived: int = 16
    """Fewest perceived points for a perceived-view window."""


def subsample_points(points: np.ndarray, n_keep: int, rng: np.random.Generator, partial_prob: float = 0.0,
                     noise_m: float = 0.0, ref_step: int = 1, visible: np.ndarray | None = None) -> np.ndarray:
    """Windows (B, L, N, 3) -> (B, L, n_keep, 3): the SAME points of a window are kept at every step (an object
    tracked over time), chosen on step ``ref_step``: a random subset or (with ``partial_prob``) the n_keep points
    farthest along a random horizontal direction (a one-sided view); plus independent Gaussian noise. visible
    (B, N) bool or None: windows with a True row keep only those points (random ones of them, repeated where fewer
    than n_keep are seen: the view the camera had)."""
    B, L, n, _ = points.shape
    ref = points[:, ref_step]  # (B, N, 3)
    score = rng.random((B, n))
    ang = rng.uniform(0, 2 * np.pi, B)
    v = np.stack([np.cos(ang), np.sin(ang)], axis=-1)  # (B, 2)
    view = np.einsum("bnk,bk->bn", ref[..., :2] - ref[..., :2].mean(axis=1, keepdims=True), v)
    side = rng.random(B) < partial_prob
    score = np.where(side[:, None], view + 0.05 * score, score)
    idx = np.argsort(-score, axis=-1)[:, :n_keep]  # (B, n_keep)
    if visible is not None:
        for b in np.flatnonzero(visible.any(axis=1)):
            seen = np.flatnonzero(visible[b])
            idx[b] = rng.permutation(seen)[:n_keep] if len(seen) >= n_keep else \
                np.r_[seen, rng.choice(seen, n_keep - len(seen))]
    out = np.take_along_axis(points, np.broadcast_to(idx[:, None, :, None], (B, L, n_keep, 3)), axis=2)
    if noise_m > 0:
        out = out + rng.normal(0.0, noise_m, out.shape).astype(out.dtype)
    return out


def canonical_yaw(points: np.ndarray, minor: np.ndarray | bool = False) -> np.ndarray:
    """points (..., n, 3) -> (...,) yaw [rad] of the set's horizontal principal axis — the major axis, or the
    minor one where ``minor`` (...,) is true (objects wider than long, e.g. pedestrians: their minor axis is the
    walking direction) — its sign fixed by the third moment along the axis (so the same shape always gets the same
    frame; ambiguous only for shapes symmetric under a half turn, e.g. the walker)."""
    xy = points[..., :2] - points[..., :2].mean(axis=-2, keepdims=True)
    cov = np.einsum("...ni,...nj->...ij", xy, xy)
    _, vec = np.linalg.eigh(cov)
    axis = np.where(np.asarray(minor)[..., None], vec[..., :, 0], vec[..., :, 1])  # (..., 2)
    proj = np.einsum("...ni,...i->...n", xy, axis)
    sign = np.where((proj ** 3).sum(axis=-1) < 0, -1.0, 1.0)
    return np.arctan2(sign * axis[..., 1], sign * axis[..., 0])


def motion_aligned_yaw(yaw_rad: np.ndarray, step_m: np.ndarray, min_step_m: float = 0.02) -> np.ndarray:
    """Flip a canonical yaw (...,) by a half turn where the object's last observed horizontal step ``step_m``
    (..., 2 or 3) [m, world axes] points backwards along the axis by more than ``min_step_m``: an object whose shape is
    symmetric under a half turn (a walker) then gets the frame of its direction of travel, so that moving along
    its axis always looks the same and only the speed tells forward from back. Shorter steps keep the yaw."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    along = c * step_m[..., 0] + s * step_m[..., 1]
    return np.where(along < -min_step_m, np.angle(np.exp(1j * (yaw_rad + np.pi))), yaw_rad)


def heading_step(prev_yaw_rad: float | None, points: np.ndarray, step_m: np.ndarray | None, minor: bool,
                 front_step_m: float | None = None) -> float:
    """One update of a tracked object heading [rad] from the object's newest point set ``points`` (n, 3) and its
    centroid step since the previous observation ``step_m`` (2 or 3,) [m, world axes; None on the first one].

    The axis comes from the points (:func:`canonical_yaw`), its sign from continuity with ``prev_yaw_rad`` (a
    flip by more than a quarter turn between two steps is taken for the axis's sign ambiguity, not a motion);
    the first observation keeps the shape's third-moment sign. With ``front_step_m`` (objects symmetric under a
    half turn, whose front cannot be read from one point set: pedestrians; and objects whose third-moment sign
    may be wrong from the start: cyclists) a step along the axis longer than ``front_step_m`` backwards flips the
    heading by a half turn: a fast step along the axis is taken as forward (pedestrians and cyclists move
    backwards slower than forwards)."""
    yaw = float(canonical_yaw(points, minor))
    if prev_yaw_rad is not None and abs(np.angle(np.exp(1j * (yaw - prev_yaw_rad)))) > np.pi / 2:
        yaw = float(np.angle(np.exp(1j * (yaw + np.pi))))
    if front_step_m is not None and step_m is not None:
        along = np.cos(yaw) * step_m[0] + np.sin(yaw) * step_m[1]
        if along < -front_step_m:
            yaw = float(np.angle(np.exp(1j * (yaw + np.pi))))
    return yaw


def track_heading(points_m: np.ndarray, minor: bool, front_step_m: float | None = None) -> np.ndarray:
    """(S, n, 3) point sets of one object, step by step -> (S,) tracked heading [rad] (causal: step k uses
    steps 0..k only; :func:`heading_step` at every step)."""
    cen = points_m.mean(axis=1)
    out = np.zeros(len(points_m))
    prev: float | None = None
    for k in range(len(points_m)):
        prev = heading_step(prev, points_m[k], cen[k] - cen[k - 1] if k else None, minor, front_step_m)
        out[k] = prev
    return out


def rotate_yaw(points: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Rotate (..., n, 3) points about z by yaw_rad (...,) (broadcast over the leading axes)."""
    c, s = np.cos(yaw_rad)[..., None], np.sin(yaw_rad)[..., None]
    x, y = points[..., 0], points[..., 1]
    return np.stack([c * x - s * y, s * x + c * y, points[..., 2]], axis=-1).astype(points.dtype)


class WindowSampler:
    """Random windows of ``length`` consecutive steps of one object (see the module docstring for the layout)."""

    def __init__(self, trajectories: list[ObjectTrajectory], length: int, seed: int = 0,
                 augment: AugmentConfig | None = None, canonical: bool = False,
                 minor_axis_classes: tuple[int, ...] = (), motion_aligned_classes: tuple[int, ...] = (),
                 heading_tracking: bool = False, front_from_speed_classes: tuple[int, ...] = (),
                 front_step_m: float = 0.2) -> None:
        if length < 3:
            raise ConfigError(f"window length {length} < 3 (context, current, next)")
        self.trajs = [o for o in trajectories if len(o.t_s) >= length]
        if not self.trajs:
            longest = max((len(o.t_s) for o in trajectories), default=0)
            raise ConfigError(f"no object trajectory has {length} steps (the longest has {longest}); use longer "
                              "sequences")
        self.length = length
        self.rng = np.random.default_rng(seed)
        self.augment = augment
        self.canonical = canonical
        self.minor_axis_classes = tuple(minor_axis_classes)
        self.motion_aligned_classes = tuple(motion_aligned_classes)
        self.n_windows = np.array([len(o.t_s) - length + 1 for o in self.trajs])
        self.heading_tracking = bool(heading_tracking and canonical)
        # Tracked headings over the whole trajectory (causal), from its full point sets.
        self.tracked_yaw = [track_heading(o.points_m.astype(np.float64), o.class_id in self.minor_axis_classes,
                                          front_step_m if o.class_id in front_from_speed_classes else None)
                            for o in self.trajs] if self.heading_tracking else []

    def sample(self, batch: int) -> dict[str, np.ndarray]:
        """points (B, L, n, 3) float32 relative to the anchor (and, when ``canonical``, rotated by −yaw_rad about z),
        points_full (B, L, N, 3) the same without augmentation (same anchor and frame),
        anchor_m (B, 3), yaw_rad (B,), action (B, L−1), pure (B, L−1), heading_rad (B, L), class_id (B,)."""
        p = self.n_windows / self.n_windows.sum()
        oi = self.rng.choice(len(self.trajs), size=batch, p=p)
        return self.windows([(int(i), int(self.rng.integers(0, self.n_windows[i]))) for i in oi])

    def _perceived_windows(self, pts: np.ndarray, picks: list[tuple[int, int]], a: AugmentConfig) -> np.ndarray:
        """Windows (B, L, n, 3) with, at probability ``a.perceived_prob``, the object's perceived view of its current
        step (n points of it, drawn with repeats where fewer) carried along its true centroid and heading."""
        pts = pts.copy()
        L, n = pts.shape[1], pts.shape[2]
        for b, (i, s) in enumerate(picks):
            o = self.trajs[i]
            view = o.perceived[s + 1] if o.perceived is not None else None
            if view is None or len(view) < a.min_perceived or self.rng.random() >= a.perceived_prob:
                continue
            body = view[self.rng.choice(len(view), n, replace=len(view) < n)].astype(np.float64)
            cen = o.points_m[s:s + L].mean(axis=1)  # (L, 3)
            moved = rotate_yaw(np.broadcast_to(body, (L, n, 3)), o.heading_rad[s:s + L]) + cen[:, None]
            if a.noise_m > 0:
                moved = moved + self.rng.normal(0.0, a.noise_m, moved.shape)
            pts[b] = moved
        return pts

    def windows(self, picks: list[tuple[int, int]]) -> dict[str, np.ndarray]:
        """The windows (trajectory index, first step) as in :meth:`sample`."""
        L = self.length
        pts = np.stack([self.trajs[i].points_m[s:s + L] for i, s in picks])  # (B, L, N, 3)
        full = pts
        if self.augment is not None:
            a = self.augment
            n_keep = int(self.rng.integers(a.min_points, pts.shape[2] + 1))
            vis = None
            if a.visible_prob > 0:
                vis = np.zeros(pts.shape[:1] + pts.shape[2:3], bool)
                for b, (i, s) in enumerate(picks):
                    v = self.trajs[i].visible
                    if v is not None and v[s + 1].sum() >= a.min_visible and self.rng.random() < a.visible_prob:
                        vis[b] = v[s + 1]
            pts = subsample_points(pts, n_keep, self.rng, a.partial_prob, a.noise_m, visible=vis)
            if a.perceived_prob > 0:
                pts = self._perceived_windows(pts, picks, a)
        anchor = pts[:, 1].mean(axis=1)  # (B, 3)
        rel = (pts - anchor[:, None, None]).astype(np.float32)
        cls = np.array([self.trajs[i].class_id for i, _ in picks])
        if self.heading_tracking:
            yaw = np.array([self.tracked_yaw[i][s + 1] for i, s in picks])
        elif self.canonical:
            yaw = canonical_yaw(rel[:, 1], np.isin(cls, self.minor_axis_classes))
            if self.motion_aligned_classes:
                step = -rel[:, 0].mean(axis=1)  # centroid step t−1 -> t (the current centroid is the origin)
                yaw = np.where(np.isin(cls, self.motion_aligned_classes), motion_aligned_yaw(yaw, step), yaw)
        else:
            yaw = np.zeros(len(rel))
        if self.canonical:
            rel = rotate_yaw(rel, -yaw[:, None])
        if self.augment is None:
            rel_full = rel  # nothing was dropped or perturbed
        else:
            rel_full = (full - anchor[:, None, None]).astype(np.float32)
            if self.canonical:
                rel_full = rotate_yaw(rel_full, -yaw[:, None])
        return {"points": rel, "points_full": rel_full, "anchor_m": anchor, "yaw_rad": yaw,
                "action": np.stack([self.trajs[i].action[s:s + L - 1] for i, s in picks]),
                "pure": np.stack([self.trajs[i].pure[s:s + L - 1] for i, s in picks]),
                "heading_rad": np.stack([self.trajs[i].heading_rad[s:s + L] for i, s in picks]),
                "class_id": cls}
