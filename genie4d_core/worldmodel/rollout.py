"""Runtime API of the world model (used by the ROS ``world_model`` node): keep a rolling per-object latent state from
observed 4D points, infer the latent action between consecutive observations, and roll objects forward under a
user-chosen action (codebook index).

Objects: points whose ``label`` is a dynamic class (``CLASS_TABLE`` ``dynamic``) are grouped by ``track_id`` or
``instance`` when the array has such a field (non-zero), else by 3D proximity over all dynamic labels together
(single-linkage clusters: links of ``cluster_link_m``, or 3 x the points' median nearest-neighbour spacing where
they are sparser; each cluster takes its majority label, so a rider whose pixels are part cyclist, part pedestrian
is one object). Groups without ids are associated with the objects of the previous observation by nearest centroid
(< 1.5 m, whatever their label). Each object keeps its last two observed point sets; they are re-expressed
relative to the newest centroid (the translation anchor) and encoded, so the latents of one object always share
one frame. With ``register_motion`` (the default) the older set is the newest one moved back by the object's motion
between the two observations (:func:`registration.register_yaw`): a perception stage sees different points of an
object at each step (the visible side changes), and without correspondences the centroid and axis of the two sets
move with that change of view, not with the object. The registration starts from no motion, the centroid shift and
the object's previous step (constant velocity) and keeps the best fit.

For models with ``heading_tracking`` each object also keeps its tracked heading, and the frame is rotated into it.
The first observation reads it from the shape (``data.heading_step``). With ``register_motion`` every later one
turns it by the registered yaw and, for ``front_from_speed_classes``, sets it to the direction of a step longer than
``front_step_m`` (:func:`registered_heading`): the principal axis of a partial view follows the viewing direction
as often as the object. Without registration every observation re-reads the shape. An object that leaves the view
and comes back starts a new track and a new heading.

From an object's third observation in a row, its inferred action also carries a :class:`OneStepCheck`: how well the
predictor forecast the newest state, against holding the previous one (copy-last).

Observations are expected about ``step_s`` apart (the model's time step); gaps that deviate by more than 50 % are
accepted and counted in ``irregular_steps``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from genie4d_core.errors import ConfigError, Genie4DError
from genie4d_core.synth.scene import DYNAMIC_CLASS_IDS
from genie4d_core.worldmodel.clusters import CLUSTER_LINK_M, MIN_OBJECT_POINTS, cluster_points
from genie4d_core.worldmodel.data import canonical_yaw, heading_step, motion_aligned_yaw, rotate_yaw
from genie4d_core.worldmodel.model import chamfer_m, pair_motion
from genie4d_core.worldmodel.registration import YawMotion, register_yaw

ROLLOUT_DTYPE = np.dtype([("x", np.float32), ("y", np.float32), ("z", np.float32), ("t", np.float32),
                          ("label", np.uint32)])
ASSOCIATE_M = 1.5


@dataclass(frozen=True)
class InferredAction:
    """The latent action of one object between the previous and the current observation."""

    object_id: int
    action: int
    probabilities: np.ndarray
    """(codebook_size,) softmax over negative code distances; sums to 1."""
    one_step: OneStepCheck | None = None
    """How well the model predicted this step from the two before it (None until an object has been seen three
    times in a row)."""


@dataclass(frozen=True)
class OneStepCheck:
    """The predictor's one-step forecast of the newest observation, from the two observations before it (in the
    frame of the previous observation: centroid and heading), under the code inferred from the pair previous ->
    newest, against holding the previous state (copy-last)."""

    latent_error: float
    """Mean over latent dimensions of (ẑ_t − z_t)²."""
    copy_last_error: float
    """The same for ẑ_t = z_{t−1}."""
    decoded_error_m: float
    """Symmetric Chamfer of the decoded forecast against the newest points [m]."""
    hold_still_error_m: float
    """The same for the previous points held still [m]."""


@dataclass
class _Object:
    object_id: int
    label: int
    history: list[np.ndarray] = field(default_factory=list)
    """Last observed point sets (n, 3) world [m], oldest first (at most 2)."""
    last_action: int | None = None
    yaw_rad: float | None = None
    """Tracked heading of the object frame (models with ``heading_tracking``), updated on every observation."""
    back_motion: YawMotion | None = None
    """``register_motion``: the motion taking the newest points back to the previous observation."""
    frame_yaw_rad: float | None = None
    """Heading of the latest encoding's frame: the frame of the one-step check at the next observation."""


def registered_heading(prev_yaw_rad: float, back_motion: YawMotion, step_m: np.ndarray,
                       front_step_m: float | None) -> float:
    """Heading update from the registered motion: the previous heading turned by the object's registered yaw
    (``back_motion`` takes the newest points back, so the object turned by −its yaw); with ``front_step_m``, a
    horizontal step longer than that sets the heading to the step's direction (fast steps are forward)."""
    yaw = prev_yaw_rad - back_motion.yaw_rad
    if front_step_m is not None and float(np.hypot(step_m[0], step_m[1])) > front_step_m:
        yaw = float(np.arctan2(step_m[1], step_m[0]))
    return float(np.angle(np.exp(1j * yaw)))


class WorldModelRunner:
    """Stateful inference around a trained :class:`~genie4d_core.worldmodel.model.WorldModel`."""

    def __init__(self, model, step_s: float, n_points: int, register_motion: bool = True,
                 cluster_link_m: float = CLUSTER_LINK_M) -> None:
        if cluster_link_m <= 0:
            raise ConfigError(f"cluster_link_m must be > 0, got {cluster_link_m}")
        self.model = model.eval()
        self.register_motion = bool(register_motion)
        self.cluster_link_m = float(cluster_link_m)
        self.codebook_size: int = model.cfg.n_codes
        self.step_s: float = float(step_s)
        self.n_points = int(n_points)
        self.objects: dict[int, _Object] = {}
        self._next_id = 1
        self._last_stamp_s: float | None = None
        self.irregular_steps = 0
        self.dropped_groups = 0
        self._rng = np.random.default_rng(0)

    @classmethod
    def from_checkpoint(cls, path: str | Path | None = None, backend: str = "torch", onnx_dir: str = "",
                        device: str = "cpu") -> WorldModelRunner:
        """Load a checkpoint (None = the shipped ``checkpoints/default.pt``). backend ``onnxruntime``: its encoder,
        latent-action MLP, predictor and decoder run as ONNX graphs (``onnx_dir``, a ``genie4d export --model
        world-model`` folder of this checkpoint; empty = exported now into the cache); device: backend torch only."""
        from genie4d_core.compute.device import resolve_device
        from genie4d_core.worldmodel.evaluate import DEFAULT_CHECKPOINT
        from genie4d_core.worldmodel.train import load_checkpoint

        torch.set_num_threads(1)
        ck = str(path) if path is not None else str(DEFAULT_CHECKPOINT)
        model, cfg, _ = load_checkpoint(ck)
        if backend not in ("torch", "onnxruntime"):
            raise ConfigError(f"world model backend {backend!r}: torch or onnxruntime")
        if backend == "onnxruntime":
            if device != "cpu":
                raise ConfigError(f"device {device!r}: the onnxruntime backend runs on the CPU (device cpu)")
            from genie4d_core.export.bundle import (
                cache_dir,
                load_bundle,
                use_onnx_world_model,
                world_model_specs,
                write_bundle,
            )

            src = {"world_model": ck}
            folder = Path(onnx_dir) if onnx_dir else cache_dir(src, None)
            if not onnx_dir and not (folder / "manifest.json").is_file():
                write_bundle("world-model", world_model_specs(model, cfg.data.n_points), folder, src, None)
            model = use_onnx_world_model(model, load_bundle(folder, "world-model", src))
        elif onnx_dir:
            raise ConfigError("onnx_dir is read by backend onnxruntime only")
        else:
            model = model.to(resolve_device(device))
        return cls(model, cfg.data.step_s, cfg.data.n_points)

    @property
    def device(self) -> torch.device:
        """Where the model's tensors live (the CPU for the onnxruntime backend)."""
        return self.model.lam.vq.codebook.device

    # ------------------------------------------------------------------ observation
    def _groups(self, points: np.ndarray) -> list[tuple[int | None, int, np.ndarray]]:
        names = points.dtype.names or ()
        missing = [f for f in ("x", "y", "z", "label") if f not in names]
        if missing:
            raise ConfigError(f"observe: points need fields x, y, z, label; missing {', '.join(missing)}")
        xyz = np.stack([points["x"], points["y"], points["z"]], axis=1).astype(np.float64)
        label = points["label"].astype(np.int64)
        finite = np.isfinite(xyz).all(axis=1)
        dyn = finite & np.isin(label, list(DYNAMIC_CLASS_IDS))
        ids = None
        for f in ("track_id", "instance"):
            if f in names:
                ids = points[f].astype(np.int64)
                break
        out: list[tuple[int | None, int, np.ndarray]] = []
        if ids is not None and np.any(ids[dyn] > 0):
            for i in np.unique(ids[dyn & (ids > 0)]):
                sel = dyn & (ids == i)
                lab = int(np.bincount(label[sel]).argmax())
                out.append((int(i), lab, xyz[sel]))
            return out
        # one cluster set over all dynamic labels (see the module docstring)
        sel = np.flatnonzero(dyn)
        if len(sel):
            cl = cluster_points(xyz[sel], self.cluster_link_m)
            for c in np.unique(cl):
                members = sel[cl == c]
                out.append((None, int(np.bincount(label[members]).argmax()), xyz[members]))
        return out

    def _associate(self, groups: list[tuple[int | None, int, np.ndarray]]) -> dict[int, tuple[int, np.ndarray]]:
        result: dict[int, tuple[int, np.ndarray]] = {}
        free = {k: o for k, o in self.objects.items() if o.history}
        for gid, lab, pts in sorted(groups, key=lambda g: -len(g[2])):
            if len(pts) < MIN_OBJECT_POINTS:
                self.dropped_groups += 1
                continue
            if gid is not None:
                oid = gid
            else:
                c = pts.mean(axis=0)
                best, best_d = None, ASSOCIATE_M
                for k, o in free.items():
                    if k not in result:  # any dynamic label: a flickering majority label is still one object
                        d = float(np.linalg.norm(o.history[-1].mean(axis=0) - c))
                        if d < best_d:
                            best, best_d = k, d
                if best is None:
                    while self._next_id in self.objects or self._next_id in result:
                        self._next_id += 1
                    best = self._next_id
                oid = best
            result[oid] = (lab, pts)
        return result

    def _fixed_size(self, history: list[np.ndarray]) -> np.ndarray:
        """(C, n_points, 3): each set drawn down (or up, with repeats) to n_points; sets of one size (the registered
        history: the same points at every step) keep the same points."""
        n = self.n_points
        out = []
        for pts in history:
            if len(pts) == n:
                out.append(pts)
                continue
            if not out or len(pts) != len(history[0]):
                idx = self._rng.choice(len(pts), n, replace=True) if len(pts) < n else \
                    np.sort(self._rng.choice(len(pts), n, replace=False))
            out.append(pts[idx])
        return np.stack(out)

    @torch.no_grad()
    def _encode(self, obj: _Object) -> tuple[torch.Tensor, np.ndarray, float, torch.Tensor]:
        """(z (C, T, d) of the history relative to the newest centroid (rotated into the object's tracked heading,
        or the newest step's canonical frame, when the model uses one), anchor (3,), yaw [rad], the history's points
        (C, n, 3) in that frame)."""
        anchor = obj.history[-1].mean(axis=0)
        hist = self._fixed_size(obj.history) - anchor
        if len(hist) == 1:
            hist = np.concatenate([hist, hist])  # no motion seen yet: the context repeats the only state
        c = self.model.cfg
        if not c.canonical_yaw:
            yaw = 0.0
        elif c.heading_tracking and obj.yaw_rad is not None:  # updated by observe()
            yaw = obj.yaw_rad
        else:
            yaw = float(canonical_yaw(hist[-1], obj.label in c.minor_axis_classes))
            if obj.label in c.motion_aligned_classes:
                yaw = float(motion_aligned_yaw(np.float64(yaw), hist[-1].mean(axis=0) - hist[-2].mean(axis=0)))
        obj.frame_yaw_rad = yaw
        z, pts = self._encode_in(hist, yaw)
        return z, anchor, yaw, pts

    def _encode_in(self, hist: np.ndarray, yaw: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(C, n, 3) points relative to the anchor -> (z (C, T, d), the points rotated by −yaw (C, n, 3))."""
        if yaw:
            hist = rotate_yaw(hist, np.full(len(hist), -yaw))
        pts = torch.as_tensor(hist, dtype=torch.float32, device=self.device)
        return self.model.encoder(pts), pts

    @torch.no_grad()
    def _one_step(self, obj: _Object, sets: list[np.ndarray]) -> OneStepCheck:
        """The check of :class:`OneStepCheck` on three point sets of the same points (oldest first), relative to
        the middle one's centroid (the previous step, as training windows are anchored on their current step),
        rotated into the previous encoding's heading."""
        z, pts = self._encode_in(self._fixed_size(sets) - sets[1].mean(axis=0), obj.frame_yaw_rad)
        motion = pair_motion(pts[1:2], pts[2:3]) if self.model.cfg.lam_motion else None
        code = self.model.lam.vq.distances(self.model.lam.encode(z[1:2], z[2:3], motion)).argmin(dim=-1)
        pred = self.model.rollout(z[None, :2], code[None])[0, 0]
        dec, _ = self.model.decoder(pred[None])
        return OneStepCheck(float((pred - z[2]).pow(2).mean()), float((z[1] - z[2]).pow(2).mean()),
                            float(chamfer_m(dec, pts[2:3])[0]), float(chamfer_m(pts[1:2], pts[2:3])[0]))

    @staticmethod
    def _constant_velocity(obj: _Object, pts: np.ndarray) -> tuple[YawMotion, ...]:
        """The object's previous step as a start of the registration of ``pts`` (empty when none is known): the same
        yaw, and the same displacement of the centroid."""
        m = obj.back_motion
        if m is None:
            return ()
        prev = obj.history[-1].mean(axis=0)
        c = pts.mean(axis=0)
        return (YawMotion(m.yaw_rad, c + (m.apply(prev[None])[0] - prev) - rotate_yaw(c[None], m.yaw_rad)[0], 0.0),)

    def observe(self, points: np.ndarray, stamp_s: float) -> list[InferredAction]:
        """Take one observation (structured array: float x, y, z [m, odom frame], uint label, optional track_id /
        instance) at ``stamp_s``; returns the latent action of every object seen in this and the previous call
        (empty on the first call). Objects not seen in this observation are forgotten."""
        if not isinstance(points, np.ndarray) or points.dtype.names is None:
            raise ConfigError("observe: points must be a numpy structured array with fields x, y, z, label")
        if not np.isfinite(stamp_s):
            raise ConfigError(f"observe: stamp_s must be finite, got {stamp_s}")
        if self._last_stamp_s is not None:
            dt = stamp_s - self._last_stamp_s
            if dt <= 0:
                raise ConfigError(f"observe: stamp {stamp_s} s not after the previous one ({self._last_stamp_s} s)")
            if abs(dt - self.step_s) > 0.5 * self.step_s:
                self.irregular_steps += 1
        self._last_stamp_s = float(stamp_s)
        seen = self._associate(self._groups(points))
        out: list[InferredAction] = []
        new: dict[int, _Object] = {}
        for oid, (lab, pts) in seen.items():
            obj = self.objects.get(oid) or _Object(oid, lab)
            obj.label = lab
            had_history = bool(obj.history)
            check_sets = None
            if had_history and self.register_motion:
                motion = register_yaw(pts, obj.history[-1], initial=self._constant_velocity(obj, pts))
                back = motion.apply(pts)  # the newest points at the previous step
                if obj.back_motion is not None and obj.frame_yaw_rad is not None:  # and once more to the one before
                    check_sets = [obj.back_motion.apply(back), back, pts]
                obj.history, obj.back_motion = [back, pts], motion
            else:
                if not self.register_motion and len(obj.history) == 2 and obj.frame_yaw_rad is not None:
                    check_sets = [*obj.history, pts]
                obj.history = [*obj.history, pts][-2:]
            check = self._one_step(obj, check_sets) if check_sets is not None else None
            if self.model.cfg.canonical_yaw and self.model.cfg.heading_tracking:
                c = self.model.cfg
                step = obj.history[-1].mean(axis=0) - obj.history[-2].mean(axis=0) if had_history else None
                front = c.front_step_m if lab in c.front_from_speed_classes else None
                if had_history and self.register_motion and obj.yaw_rad is not None:
                    obj.yaw_rad = registered_heading(obj.yaw_rad, obj.back_motion, step, front)
                else:
                    obj.yaw_rad = heading_step(obj.yaw_rad, obj.history[-1], step, lab in c.minor_axis_classes, front)
            new[oid] = obj
            if had_history:
                z, _, _, hist_pts = self._encode(obj)
                with torch.no_grad():
                    motion = pair_motion(hist_pts[-2:-1], hist_pts[-1:]) if self.model.cfg.lam_motion else None
                    e = self.model.lam.encode(z[-2:-1], z[-1:], motion)
                    d = self.model.lam.vq.distances(e)[0]
                    cb = self.model.lam.vq.codebook
                    scale = float((torch.cdist(cb, cb) ** 2).sum() / max(len(cb) * (len(cb) - 1), 1))
                    p = torch.softmax(-d / max(0.1 * scale, 1e-9), dim=0).double().cpu().numpy()
                p = p / p.sum()
                a = int(np.argmin(d.cpu().numpy()))
                obj.last_action = a
                out.append(InferredAction(oid, a, p, check))
        self.objects = new
        return out

    # ------------------------------------------------------------------ rollout
    def _check_action(self, action: int, name: str = "action") -> int:
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)):
            raise ConfigError(f"{name} must be an integer codebook index in [0, {self.codebook_size}), got "
                              f"{action!r}")
        if not 0 <= int(action) < self.codebook_size:
            raise ConfigError(f"{name} {int(action)} is outside the codebook: valid latent actions are 0.."
                              f"{self.codebook_size - 1}")
        return int(action)

    @torch.no_grad()
    def rollout(self, action: int, horizon: int, object_id: int | None = None) -> list[np.ndarray]:
        """Roll the tracked objects ``horizon`` steps: ``object_id`` (or every object when None) under ``action``,
        the other objects under their last inferred action (stop-like 'hold' when none was inferred yet: their
        last points are kept still). Returns one structured array (``ROLLOUT_DTYPE``: x y z t label) per step,
        t = seconds after the last observation."""
        a = self._check_action(action)
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ConfigError(f"horizon must be an integer >= 1, got {horizon!r}")
        if not self.objects:
            raise Genie4DError("rollout: no state yet — call observe() with points of at least one dynamic object "
                               "first")
        if object_id is not None and object_id not in self.objects:
            raise ConfigError(f"rollout: unknown object_id {object_id}; tracked objects: "
                              f"{sorted(self.objects)}")
        steps: list[list[np.ndarray]] = [[] for _ in range(int(horizon))]
        for oid, obj in self.objects.items():
            act = a if object_id is None or oid == object_id else obj.last_action
            if act is None:
                pts = obj.history[-1]
                for k in range(int(horizon)):
                    steps[k].append(self._pack(pts, (k + 1) * self.step_s, obj.label))
                continue
            z, anchor, yaw, _ = self._encode(obj)
            zs = self.model.rollout(z[None], torch.full((1, int(horizon)), act, dtype=torch.long,
                                                        device=self.device))[0]
            dec, _ = self.model.decoder(zs)
            dec = rotate_yaw(dec.cpu().numpy().astype(np.float64), np.full(len(dec), yaw)) + anchor
            for k in range(int(horizon)):
                steps[k].append(self._pack(dec[k], (k + 1) * self.step_s, obj.label))
        return [np.concatenate(s) if s else np.zeros(0, ROLLOUT_DTYPE) for s in steps]

    @staticmethod
    def _pack(xyz: np.ndarray, t_s: float, label: int) -> np.ndarray:
        out = np.zeros(len(xyz), ROLLOUT_DTYPE)
        out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        out["t"] = t_s
        out["label"] = label
        return out
