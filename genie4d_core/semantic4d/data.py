"""Training / evaluation pairs from the synthetic sequences (``genie4d_core.synth``), with dense ground truth.

For a pair (reference i, target j):

* ``X_recon`` = ^iX^j_j: frame j's depth back-projected with K (pinhole; sequences are generated with
  ``distort=False``) and moved into frame i's camera frame with the ground-truth poses.
* ``X_track`` = ^iX^i_j: frame i's depth back-projected, and every pixel moved to where its surface point is at
  time j. This is EXACT, not an approximation: each pixel's primitive id says whether it lies on the static world
  (it does not move) or on a part of a dynamic object (rigid box part: it is carried by that part's pose
  ``T_world_parts(t_j) · T_world_parts(t_i)^-1``). Points occluded or out of view at time j keep their ground truth
  (St4RTrack's APD counts every frame, no occlusion mask).
* ``valid_i`` / ``valid_j``: depth in (0, max_depth_m) (sky has depth 0); ``dynamic_i``: pixel on a moving object.

Clips: ``clip_len`` frames at a stride from ``strides`` (the seed: 24 frames at stride 1-6); the reference is the
clip's first frame. Images are cropped (bottom/right) to a multiple of ``multiple`` pixels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.geometry import T_inverse


@dataclass(frozen=True)
class DataConfig:
    """Which synthetic sequences and how pairs are sampled."""

    preset: str = "tum-dynamic"
    """Synthetic preset (``tum-dynamic`` has moving cyclists/walkers and an RGB pinhole camera)."""
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7)
    """Generator seeds of the sequences (training seeds must stay below the held-out base 1000)."""
    duration_s: float = 5.0
    """Length of each sequence [s]; must hold a clip (clip_len - 1) * max(strides) + 1 frames."""
    resolution_scale: float = 0.25
    """Image scale relative to the preset (0.25 -> 160 x 120 for tum-dynamic)."""
    clip_len: int = 24
    """Frames per clip."""
    strides: tuple[int, ...] = (1, 2, 3, 4, 5, 6)
    """Frame strides a clip is sampled at."""
    max_depth_m: float = 20.0
    """Pixels deeper than this (and sky, depth 0) are invalid."""
    multiple: int = 8
    """Crop images to a multiple of this (the model's patch size)."""
    slam_prior: bool = False
    """Give every pair the SLAM's inputs (:meth:`SequenceFrames.slam_inputs`: depth priors, relative pose and the
    SLAM's points for each head): the VIO and the dense BA run on each sequence first
    (:mod:`~genie4d_core.semantic4d.slam_inputs`), as the graph makes them, not from the ground truth."""
    slam_cache_dir: str | None = None
    """Where those SLAM inputs are cached per sequence (None: computed at every start)."""


class SequenceFrames:
    """One synthetic sequence with cached per-frame renders and the dense ground truth of any frame pair."""

    def __init__(self, preset: str, seed: int, duration_s: float, resolution_scale: float = 0.25,
                 max_depth_m: float = 20.0, multiple: int = 8, geometry=None) -> None:
        from genie4d_core.synth import generate

        self.seed = int(seed)
        self.geometry = geometry
        """The SLAM's :class:`~genie4d_core.semantic4d.slam_inputs.SlamGeometry` of this sequence, or None; with it
        :meth:`pair` adds the SLAM inputs."""
        self.seq = generate(preset, seed, duration_s, resolution_scale=resolution_scale, distort=False)
        cam = self.seq.camera
        self.H = cam.height - cam.height % multiple
        self.W = cam.width - cam.width % multiple
        if self.H <= 0 or self.W <= 0:
            raise ConfigError(f"image {cam.width}x{cam.height} is smaller than the crop multiple {multiple}")
        self.K = cam.K.astype(np.float64)
        self.max_depth_m = float(max_depth_m)
        self.t_ns = self.seq.frame_times_ns()
        self.n_frames = len(self.t_ns)
        self._cache: dict[int, dict] = {}
        self._priors: dict[int, np.ndarray] = {}
        scene = self.seq.scene
        self._n_static = len(scene.static)
        self._offsets = scene.object_quad_offsets()
        self._faces = [o_.shape[1] for o_, _, _ in scene.part_faces]
        self._parts = [o_.shape[0] for o_, _, _ in scene.part_faces]
        v, u = np.mgrid[0:self.H, 0:self.W].astype(np.float64)
        self._rays = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1],
                               np.ones_like(u)], axis=-1)  # (H, W, 3), pixel centres at integer coordinates

    def frame(self, k: int) -> dict:
        """Cached render of frame k: image (3,H,W) float32 0..1, depth (H,W), prim (H,W), instances (H,W),
        T_world_cam (4,4), t_s."""
        if k in self._cache:
            return self._cache[k]
        if not 0 <= k < self.n_frames:
            raise ConfigError(f"frame {k} out of range 0..{self.n_frames - 1}")
        f = self.seq.render_frame(k)
        img = f.image[: self.H, : self.W]
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        d = {"image": np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32) / 255.0,
             "depth": f.depth_m[: self.H, : self.W].astype(np.float64),
             "prim": f.prim_id[: self.H, : self.W], "instances": f.instances[: self.H, : self.W],
             "T_world_cam": np.asarray(f.T_world_cam, np.float64),
             "t_s": float(self.seq.t_s(int(self.t_ns[k])))}
        self._cache[k] = d
        return d

    def valid(self, k: int) -> np.ndarray:
        d = self.frame(k)["depth"]
        return (d > 0) & (d < self.max_depth_m)

    def points_cam(self, k: int) -> np.ndarray:
        """(H, W, 3) frame k's depth back-projected into its camera frame [m]."""
        return self._rays * self.frame(k)["depth"][..., None]

    def points_world_at(self, k: int, t_s: float) -> np.ndarray:
        """(H, W, 3) world positions at time t_s of the surface points frame k sees (dense scene flow)."""
        f = self.frame(k)
        T = f["T_world_cam"]
        P = self.points_cam(k) @ T[:3, :3].T + T[:3, 3]
        prim = f["prim"]
        scene = self.seq.scene
        for o, (obj, off) in enumerate(zip(scene.objects, self._offsets, strict=True)):
            sel = (prim >= off) & (prim < off + self._parts[o] * self._faces[o])
            if not sel.any():
                continue
            part = (prim[sel] - off) // self._faces[o]
            A = obj.T_world_parts(f["t_s"])[part]  # (n, 4, 4) at frame k's time
            B = obj.T_world_parts(t_s)[part]
            M = B @ np.linalg.inv(A)
            P[sel] = np.einsum("nij,nj->ni", M[:, :3, :3], P[sel]) + M[:, :3, 3]
        return P

    def pair(self, i: int, j: int) -> dict[str, torch.Tensor]:
        """Tensors of the pair (reference i, target j): img_i, img_j [3,H,W]; X_track, X_recon [3,H,W] in frame
        i's camera frame [m]; valid_i, valid_j, dynamic_i [H,W] bool; K [3,3]; T_j_i [4,4] (cam i -> cam j)."""
        fi, fj = self.frame(i), self.frame(j)
        T_i_w = T_inverse(fi["T_world_cam"])
        Pw = self.points_world_at(i, fj["t_s"])
        X_track = Pw @ T_i_w[:3, :3].T + T_i_w[:3, 3]
        T_i_j = T_i_w @ fj["T_world_cam"]
        X_recon = self.points_cam(j) @ T_i_j[:3, :3].T + T_i_j[:3, 3]

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))

        out = {"img_i": torch.from_numpy(fi["image"]), "img_j": torch.from_numpy(fj["image"]),
               "X_track": t(X_track.transpose(2, 0, 1)), "X_recon": t(X_recon.transpose(2, 0, 1)),
               "valid_i": torch.from_numpy(self.valid(i)), "valid_j": torch.from_numpy(self.valid(j)),
               "dynamic_i": torch.from_numpy(fi["instances"] > 0), "K": t(self.K),
               "T_j_i": t(T_inverse(T_i_j)), "i": torch.tensor(i), "j": torch.tensor(j)}
        if self.geometry is not None:
            out.update({k: torch.from_numpy(v) for k, v in self.slam_inputs(i, j).items()})
        return out

    def slam_inputs(self, i: int, j: int) -> dict[str, np.ndarray]:
        """The SLAM's inputs of the pair (reference i, target j): ``prior_i``, ``prior_j`` (2, H, W) float32 (inverse
        depth where measured, its mask: :meth:`SlamGeometry.prior`), ``pose_j_i`` (13,) float32: the first three
        rows of the SLAM's T_j_i (camera i -> camera j [m]), row-major, and 1 (0 and zeros when it has no such
        pose); ``geo_track`` and ``geo_recon`` (4, H, W): frame i's measured points in camera i, and frame j's moved
        into camera i with that pose (x y z [m], then the 0/1 mask; all 0 without a pose)."""
        g = self.geometry
        if g is None:
            raise ConfigError(f"sequence seed {self.seed} has no SLAM geometry")
        T = g.relative_pose(int(self.t_ns[i]), int(self.t_ns[j]))
        pose = np.zeros(13, np.float32) if T is None else np.r_[T[:3].ravel(), 1.0].astype(np.float32)
        for k in (i, j):
            if k not in self._priors:
                self._priors[k] = g.prior(int(self.t_ns[k]), self.K, self.W, self.H)
        pi, pj = self._priors[i], self._priors[j]
        geo_recon = np.zeros((4, self.H, self.W), np.float32)
        if T is not None:  # frame j's measured points moved into camera i
            P = self._lift(pj)
            T_i_j = T_inverse(T)
            geo_recon[:3] = np.einsum("ab,bhw->ahw", T_i_j[:3, :3], P) + T_i_j[:3, 3, None, None]
            geo_recon[3] = pj[1]
        return {"prior_i": pi, "prior_j": pj, "pose_j_i": pose,
                "geo_track": np.concatenate([self._lift(pi), pi[1:2]]).astype(np.float32), "geo_recon": geo_recon}

    def _lift(self, prior: np.ndarray) -> np.ndarray:
        """(3, H, W) camera-frame points of a (2, H, W) prior's measured pixels [m] (0 elsewhere)."""
        z = np.zeros(prior.shape[1:])
        known = prior[1] > 0.5
        z[known] = 1.0 / prior[0][known]
        return (self._rays * z[..., None]).transpose(2, 0, 1)


def collate(pairs: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack a list of pair dicts into a batch (leading dimension B)."""
    return {k: torch.stack([p[k] for p in pairs]) for k in pairs[0]}


def clip_frames(n_frames: int, start: int, stride: int, clip_len: int) -> list[int]:
    """Frame indices of a clip; ConfigError if it does not fit."""
    last = start + (clip_len - 1) * stride
    if start < 0 or last >= n_frames:
        raise ConfigError(f"clip start {start} stride {stride} x {clip_len} frames needs frame {last}, the "
                          f"sequence has {n_frames}")
    return [start + k * stride for k in range(clip_len)]


def _geometry(cfg: DataConfig, seed: int):
    """The SLAM geometry of a training sequence when ``cfg.slam_prior`` (else None)."""
    if not cfg.slam_prior:
        return None
    from genie4d_core.semantic4d.slam_inputs import slam_geometry

    return slam_geometry(cfg.preset, seed, cfg.duration_s, cfg.slam_cache_dir)


class PairSampler:
    """Deterministic random (reference, target) pairs from clips of the configured sequences."""

    def __init__(self, cfg: DataConfig, seed: int = 0) -> None:
        self.cfg = cfg
        self.sequences = [SequenceFrames(cfg.preset, s, cfg.duration_s, cfg.resolution_scale, cfg.max_depth_m,
                                         cfg.multiple, _geometry(cfg, s)) for s in cfg.seeds]
        need = (cfg.clip_len - 1) * max(cfg.strides) + 1
        for s in self.sequences:
            if s.n_frames < need:
                raise ConfigError(f"sequence seed {s.seed} has {s.n_frames} frames; a clip of {cfg.clip_len} at "
                                  f"stride {max(cfg.strides)} needs {need}: raise duration_s")
        self.rng = np.random.default_rng([int(seed), 0x5E4D])

    def draw(self) -> tuple[int, int, int]:
        """The next pair's (sequence index, reference frame, target frame), without rendering anything."""
        q = int(self.rng.integers(len(self.sequences)))
        s = self.sequences[q]
        stride = int(self.rng.choice(self.cfg.strides))
        start = int(self.rng.integers(0, s.n_frames - (self.cfg.clip_len - 1) * stride))
        frames = clip_frames(s.n_frames, start, stride, self.cfg.clip_len)
        j = frames[int(self.rng.integers(len(frames)))]
        return q, frames[0], j

    def pair(self, drawn: tuple[int, int, int]) -> tuple[int, dict[str, torch.Tensor]]:
        """(sequence index, pair dict) of a ``draw()`` (rendered and cached by its sequence)."""
        q, i, j = drawn
        return q, self.sequences[q].pair(i, j)

    def sample(self) -> tuple[int, dict[str, torch.Tensor]]:
        """(sequence index, pair dict): ``pair(draw())``."""
        return self.pair(self.draw())


class PairStream(torch.utils.data.IterableDataset):
    """The pairs one rank trains on, in the order the training loop consumes them, for DataLoader workers.

    Replays the run's sampler from ``rng_state`` (its state at the first step to come): of each step's ``batch``
    draws, this rank takes those at ``rank``, ``rank + world``, ...; worker w of k renders every k-th of them, and the
    DataLoader hands them out in order. Items: (draw (q, i, j), sequence index q, pair dict)."""

    def __init__(self, cfg: DataConfig, seed: int, rng_state: dict, steps: int, batch: int, rank: int = 0,
                 world: int = 1) -> None:
        super().__init__()
        self.cfg, self.seed, self.rng_state = cfg, int(seed), rng_state
        self.steps, self.batch, self.rank, self.world = int(steps), int(batch), int(rank), int(world)

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        w, k = (info.id, info.num_workers) if info is not None else (0, 1)
        sampler = PairSampler(self.cfg, seed=self.seed)
        sampler.rng.bit_generator.state = self.rng_state
        n = 0
        for _ in range(self.steps):
            for b in range(self.batch):
                d = sampler.draw()
                if b % self.world != self.rank:
                    continue
                if n % k == w:
                    q, pair = sampler.pair(d)
                    yield d, q, pair
                n += 1
