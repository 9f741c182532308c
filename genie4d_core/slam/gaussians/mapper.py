"""Incremental Gaussian mapping (MonoGS-style windowed optimisation) as keyframes arrive.

Each keyframe (image, metric pose, depth + optional confidence, e.g. from the dense BA) is validated, resized to the
mapping resolution, and used to seed new Gaussians where the current map does not explain it (low rendered alpha or a
surface in front of the rendered one). Then ``iters_per_keyframe`` optimisation steps run over a window of recent
keyframes (the newest one twice as often), with periodic densification (clone small / split large Gaussians whose
screen-space positional gradient is large) and pruning (transparent or oversized Gaussians).

Resolution trade-off: cost per step is roughly linear in rendered pixels and in Gaussians per tile; the default
(1/4 of the input resolution, 4 steps per keyframe) is chosen to keep up with a ~3-4 keyframes/s rate on 2 CPU cores.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from genie4d_core.errors import Genie4DError
from genie4d_core.geometry.resample import resize_nearest
from genie4d_core.slam.gaussians.losses import LossConfig, depth_to_normals, mapping_loss
from genie4d_core.slam.gaussians.model import PARAM_NAMES, GaussianModel
from genie4d_core.slam.gaussians.rasterizer import RasterConfig, RenderOutput, render
from genie4d_core.types import CameraModel

SEED_VISIBILITY = ("render", "points")
"""Values of ``MapperConfig.seed_visibility``."""


class MapperError(Genie4DError):
    """A keyframe was rejected (non-finite or non-rigid pose, empty / invalid depth, wrong image size)."""


@dataclass(frozen=True)
class MapperConfig:
    """Gaussian mapper settings."""

    downscale: int = 4
    """Mapping resolution = input resolution / downscale (images: area filter; depth: nearest)."""
    iters_per_keyframe: int = 4
    """Optimisation steps run after each keyframe."""
    window: int = 8
    """Keyframes in the optimisation window (the newest ones); older ones are visited with ``p_old``."""
    p_old: float = 0.1
    """Probability that a step visits a random keyframe older than the window (against forgetting)."""
    seed_stride: int = 2
    """Seed one Gaussian per stride × stride block of mapping-resolution pixels."""
    seed_opacity: float = 0.7
    """Initial opacity of seeded Gaussians."""
    seed_scale_factor: float = 0.7
    """Seeded σ = factor · stride · z / f (a pixel footprint) [m]."""
    seed_alpha_max: float = 0.6
    """Pixels whose rendered alpha is below this get new Gaussians."""
    seed_front_ratio: float = 0.85
    """... and so do pixels whose target depth is below this fraction of the rendered depth (new surface in front)."""
    seed_visibility: str = "render"
    """How seeding finds what the map already covers. ``"render"``: a full render's alpha and depth (the two tests
    above). ``"points"``: a z-buffer of the Gaussian centres on the seed grid (one cell per ``seed_stride`` block):
    the centres of Gaussians with opacity >= ``seed_alpha_max / 2`` are binned into cells, a cell is covered when at
    least 2 of the 3 x 3 cells around it hold one (a seeded Gaussian's footprint spans about a cell; one cell alone
    seeded 20 % fewer Gaussians than the render on the dev seed, 2 of 9 15 % more, the cell itself 3x more), and its
    depth is the nearest centre in those 9 cells. No compositing: ~3 ms instead of a render (50–60 ms at 188x120 and
    10k Gaussians), but blind to Gaussians grown far wider than a cell by the optimisation."""
    lr_means_rel: float = 2e-3
    """Learning rate of positions, relative to the median seed depth [m / m]."""
    lr_f_dc: float = 0.02
    """Learning rate of the SH-DC colour."""
    lr_opacity: float = 0.05
    """Learning rate of opacity logits."""
    lr_log_scales: float = 0.01
    """Learning rate of log-scales."""
    lr_quats: float = 0.005
    """Learning rate of quaternions."""
    densify_every: int = 12
    """Densify / prune after this many steps (0 disables densification)."""
    densify_grad_px: float = 0.0004
    """Mean screen-space positional gradient norm above which a Gaussian is cloned / split [per px]."""
    split_scale_px: float = 3.0
    """Gaussians larger than this on screen (σ at their seed view) are split, smaller ones cloned [px]."""
    prune_opacity: float = 0.02
    """Gaussians below this opacity are removed."""
    prune_scale_m: float = 1.0
    """Gaussians with a σ above this are removed [m]."""
    refine_final_lr_scale: float = 0.1
    """``refine`` lowers the learning rates log-linearly to this fraction over its steps (1 = constant)."""
    fill_depth_px: int = 0
    """Pixels without target depth (e.g. where the dense BA returned none) within this many mapping-resolution
    pixels of a valid one take the nearest valid depth, at confidence ``fill_confidence``: they are then seeded and
    weakly held by the depth loss instead of being shaped by colour alone (0 = off). Normals still come from the
    measured depth only."""
    fill_confidence: float = 0.3
    """Depth-loss confidence of filled pixels (0..1; measured ones keep theirs, 1 without a confidence map)."""
    max_gaussians: int = 60_000
    """Hard cap on the map size (seeding and densification stop there)."""
    seed: int = 0
    """Seed of the keyframe-sampling and split random draws."""
    exposure: bool = False
    """Per-keyframe affine exposure (gain e^a, bias b) applied to the render before the photometric loss and learnt
    with it (MonoGS-style), so that auto-exposure changes are not baked into the Gaussians' colours."""
    lr_exposure: float = 0.01
    """Learning rate of the exposure parameters (Adam)."""
    transient_front: bool = False
    """Gaussians seeded by the front rule (``seed_front_ratio``: a surface in front of what the map holds there —
    mostly a moving object, or a depth outlier) are transient: rendered at time t with their opacity times
    exp(−½ ((t − t_seed) / σ_t)²), σ_t learnt per Gaussian from ``transient_sigma_s``; the others are static. A
    static map either keeps a walker's Gaussians, which then occlude the background in every view, or loses them;
    with this they show only around the time they were seen. Renders for training and for ``render(..., t_ns=)``
    use the time; ``static_model()`` (what the exports hold) leaves the transient ones out."""
    transient_sigma_s: float = 0.5
    """Initial temporal std. dev. σ_t of a transient Gaussian [s]."""
    lr_transient: float = 0.05
    """Learning rate (Adam) of the transient Gaussians' log σ_t."""
    raster: RasterConfig = field(default_factory=RasterConfig)
    """Rasterizer settings."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Loss weights."""


@dataclass
class MapKeyframe:
    """A keyframe at mapping resolution (h, w)."""

    t_ns: int
    rgb: torch.Tensor  # (h, w, 3) in [0, 1]
    depth: torch.Tensor | None  # (h, w) [m], 0 = unknown
    conf: torch.Tensor | None  # (h, w) in [0, 1]
    normals: tuple[torch.Tensor, torch.Tensor] | None  # (h, w, 3), (h, w) bool
    T_cam_world: torch.Tensor  # (4, 4)
    exposure: torch.Tensor = field(default_factory=lambda: torch.zeros(2, requires_grad=True))
    """(2,) log-gain a and bias b: the render is compared as e^a · colour + b (learnt when ``config.exposure``)."""
    exposure_opt: torch.optim.Optimizer | None = None


def _check_pose(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise MapperError(f"{what}: expected a (4, 4) pose, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise MapperError(f"{what}: pose has NaN/inf entries; the keyframe was not added to the map")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or abs(np.linalg.det(R) - 1) > 1e-4 or \
            not np.allclose(T[3], [0, 0, 0, 1]):
        raise MapperError(f"{what}: pose is not a rigid transform (rotation not orthonormal or bad last row)")
    return T


def to_rgb_float(image: np.ndarray) -> np.ndarray:
    """(H, W) mono8 or (H, W, 3) rgb8 uint8 (or float in [0, 1]) -> (H, W, 3) float32 in [0, 1]."""
    img = np.asarray(image)
    img = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return img


def fill_depth(depth: torch.Tensor, conf: torch.Tensor | None, max_px: int, fill_conf: float
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """depth (H, W) [m], 0 = unknown; conf (H, W) in [0, 1] or None (= 1 where depth is known). Unknown pixels
    within ``max_px`` (Euclidean, pixels) of a known one take the nearest known depth with confidence
    ``fill_conf``; the rest stay unknown. Returns (depth, conf)."""
    known = depth > 0
    c = known.to(depth.dtype) if conf is None else conf.clone()
    if bool(known.all()) or not bool(known.any()):
        return depth, c
    dist, labels = cv2.distanceTransformWithLabels((~known).numpy().astype(np.uint8), cv2.DIST_L2, 5,
                                                   labelType=cv2.DIST_LABEL_PIXEL)
    src = np.flatnonzero(known.numpy().ravel())  # label k (1-based) = the k-th zero pixel in row-major order
    nearest = src[labels.ravel() - 1].reshape(depth.shape)
    fill = torch.from_numpy((dist <= max_px) & ~known.numpy())
    d = depth.flatten()[torch.from_numpy(nearest).flatten()].view_as(depth)
    depth = torch.where(fill, d, depth)
    c = torch.where(fill, torch.full_like(c, fill_conf), c)
    return depth, c


class _RowAdam:
    """Adam on one per-Gaussian tensor (N,) the mapper holds beside the model (log σ_t): a row's moments and step
    count advance only on a step that gave it a non-zero gradient (the static Gaussians get none); ``append`` /
    ``keep`` follow the model's rows."""

    def __init__(self, lr: float) -> None:
        self.lr = lr
        self.m = torch.zeros(0)
        self.v = torch.zeros(0)
        self.steps = torch.zeros(0)

    def append(self, n: int) -> None:
        self.m, self.v, self.steps = (torch.cat([a, torch.zeros(n)]) for a in (self.m, self.v, self.steps))

    def keep(self, keep: torch.Tensor) -> None:
        self.m, self.v, self.steps = self.m[keep], self.v[keep], self.steps[keep]

    @torch.no_grad()
    def step(self, p: torch.Tensor) -> None:
        g = p.grad
        if g is None:
            return
        b1, b2 = 0.9, 0.999
        live = g != 0
        self.steps += live.float()
        self.m = torch.where(live, b1 * self.m + (1 - b1) * g, self.m)
        self.v = torch.where(live, b2 * self.v + (1 - b2) * g * g, self.v)
        n = self.steps.clamp_min(1)
        upd = self.lr * (self.m / (1 - b1 ** n)) / ((self.v / (1 - b2 ** n)).sqrt() + 1e-15)
        p -= torch.where(live, upd, torch.zeros_like(upd))
        p.grad = None


class _Adam:
    """Adam with per-row state, so that rows can be selected / appended when Gaussians are pruned / added."""

    def __init__(self, lrs: dict[str, float], betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-15) -> None:
        self.lrs, self.betas, self.eps = lrs, betas, eps
        self.m: dict[str, torch.Tensor] = {}
        self.v: dict[str, torch.Tensor] = {}
        self.steps = torch.zeros(0)

    def resize(self, model: GaussianModel, keep: torch.Tensor | None, n_new: int) -> None:
        for k, p in zip(PARAM_NAMES, model.params(), strict=True):
            for st in (self.m, self.v):
                old = st.get(k, torch.zeros((0, *p.shape[1:]), dtype=p.dtype))
                if keep is not None:
                    old = old[keep]
                st[k] = torch.cat([old, torch.zeros((n_new, *p.shape[1:]), dtype=p.dtype)])
        s = self.steps if keep is None else self.steps[keep]
        self.steps = torch.cat([s, torch.zeros(n_new)])

    @torch.no_grad()
    def step(self, model: GaussianModel) -> None:
        b1, b2 = self.betas
        touched = model.means.grad is not None
        if not touched:
            return
        self.steps += 1
        c1 = (1 - b1 ** self.steps)
        c2 = (1 - b2 ** self.steps)
        for k, p in zip(PARAM_NAMES, model.params(), strict=True):
            if p.grad is None:
                continue
            g = p.grad
            m = self.m[k].mul_(b1).add_(g, alpha=1 - b1)
            v = self.v[k].mul_(b2).addcmul_(g, g, value=1 - b2)
            shape = (-1,) + (1,) * (p.dim() - 1)
            p -= self.lrs[k] * (m / c1.view(shape).to(p.dtype)) / ((v / c2.view(shape).to(p.dtype)).sqrt() + self.eps)
            p.grad = None


class GaussianMapper:
    """Builds a :class:`GaussianModel` incrementally from posed keyframes.

    camera: the input camera (pinhole; undistort images and depth beforehand if it has distortion). Images given to
    :meth:`add_keyframe` must have the camera's size; they are downscaled by ``config.downscale`` internally."""

    def __init__(self, camera: CameraModel, config: MapperConfig | None = None) -> None:
        self.config = config or MapperConfig()
        c = self.config
        if c.downscale < 1 or c.iters_per_keyframe < 0 or c.seed_stride < 1 or c.window < 1 or \
                c.seed_visibility not in SEED_VISIBILITY:
            raise MapperError(f"invalid MapperConfig: {c}")
        if c.fill_depth_px < 0 or not 0.0 <= c.fill_confidence <= 1.0:
            raise MapperError(f"MapperConfig: fill_depth_px must be >= 0 and fill_confidence in [0, 1], got "
                              f"{c.fill_depth_px} and {c.fill_confidence}")
        if not (c.transient_sigma_s > 0 and c.lr_transient >= 0):
            raise MapperError(f"MapperConfig: transient_sigma_s must be > 0 and lr_transient >= 0, got "
                              f"{c.transient_sigma_s} and {c.lr_transient}")
        if not 0.0 < c.refine_final_lr_scale <= 1.0:  # checked here, not only when refine() runs after a sequence
            raise MapperError(f"MapperConfig.refine_final_lr_scale must be in (0, 1], got {c.refine_final_lr_scale}")
        self.camera = camera
        self.width = max(8, round(camera.width / c.downscale))
        self.height = max(8, round(camera.height / c.downscale))
        self.K = torch.as_tensor(camera.scaled_K(self.width, self.height), dtype=torch.float32)
        self.model = GaussianModel.empty()
        self.keyframes: list[MapKeyframe] = []
        self._rng = np.random.default_rng(c.seed)
        self._gen = torch.Generator().manual_seed(c.seed)
        self._opt: _Adam | None = None
        self._grad_acc = torch.zeros(0)
        self._grad_cnt = torch.zeros(0)
        # Per-Gaussian time attributes (``transient_front``): seed time [s after the first keyframe], whether the
        # Gaussian is transient, and log σ_t [log s] with its own Adam (rows follow the model's).
        self._t0_ns: int | None = None
        self._t_seed_s = torch.zeros(0)
        self._transient = torch.zeros(0, dtype=torch.bool)
        self._log_sigma_t = torch.zeros(0, requires_grad=True)
        self._sigma_opt = _RowAdam(c.lr_transient)
        self._steps = 0
        self.timings_s: list[float] = []
        self.history: list[dict] = []

    # ------------------------------------------------------------------ input
    def _prepare(self, t_ns: int, image: np.ndarray, T_world_cam: np.ndarray, depth_m: np.ndarray | None,
                 confidence: np.ndarray | None) -> MapKeyframe:
        T = _check_pose(T_world_cam, f"keyframe {t_ns}")
        img = np.asarray(image)
        if img.shape[:2] != (self.camera.height, self.camera.width):
            raise MapperError(f"keyframe {t_ns}: image is {img.shape[1]}x{img.shape[0]}, the camera is "
                              f"{self.camera.width}x{self.camera.height}")
        rgb = cv2.resize(to_rgb_float(img), (self.width, self.height), interpolation=cv2.INTER_AREA)
        depth_t = conf_t = normals = None
        if depth_m is not None:
            d = np.asarray(depth_m, dtype=np.float32)
            if d.shape[:2] != img.shape[:2]:
                # Dense-BA depth comes at a reduced resolution: accept any size with the camera's aspect ratio.
                if abs(d.shape[1] / d.shape[0] - img.shape[1] / img.shape[0]) > 0.05:
                    raise MapperError(f"keyframe {t_ns}: depth is {d.shape[1]}x{d.shape[0]}, not the image's "
                                      f"aspect ratio")
            d = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
            if not np.any(d > 0):
                raise MapperError(f"keyframe {t_ns}: depth map is empty (no finite positive value); "
                                  "the keyframe was not added to the map")
            d = resize_nearest(d, (self.width, self.height))
            depth_t = torch.from_numpy(d)
            normals = depth_to_normals(depth_t, self.K)
            if confidence is not None:
                cf = np.nan_to_num(np.asarray(confidence, dtype=np.float32), nan=0.0).clip(0, 1)
                conf_t = torch.from_numpy(resize_nearest(cf, (self.width, self.height)))
                depth_t = torch.where(conf_t > 0, depth_t, torch.zeros_like(depth_t))
            if self.config.fill_depth_px > 0:
                depth_t, conf_t = fill_depth(depth_t, conf_t, self.config.fill_depth_px, self.config.fill_confidence)
        T_cw = torch.from_numpy(np.linalg.inv(T)).float()
        return MapKeyframe(int(t_ns), torch.from_numpy(rgb), depth_t, conf_t, normals, T_cw)

    def exposure_at(self, t_ns: int) -> tuple[float, float]:
        """(log-gain a, bias b) of the camera's exposure at ``t_ns``: linear in time between the learnt exposures of
        the keyframes around it (the nearest one's outside their span); (0, 0) — the neutral exposure the colours
        are learnt in — when ``config.exposure`` is off or no keyframe is in. Auto-exposure drifts slowly, so a
        frame between two keyframes is rendered as the camera most likely exposed it (a held-out frame's own image
        is not used)."""
        if not self.config.exposure or not self.keyframes:
            return 0.0, 0.0
        t = np.array([k.t_ns for k in self.keyframes], dtype=np.float64)
        ex = np.stack([k.exposure.detach().numpy() for k in self.keyframes]).astype(np.float64)
        order = np.argsort(t, kind="stable")
        t, ex = t[order], ex[order]
        return float(np.interp(float(t_ns), t, ex[:, 0])), float(np.interp(float(t_ns), t, ex[:, 1]))

    def expose(self, color: torch.Tensor, t_ns: int) -> torch.Tensor:
        """A render's colour (..., 3) as the camera would record it at ``t_ns`` (``exposure_at``): e^a · colour + b;
        unchanged when ``config.exposure`` is off."""
        if not self.config.exposure:
            return color
        a, b = self.exposure_at(t_ns)
        return math.exp(a) * color + b

    def render(self, T_world_cam: np.ndarray, width: int | None = None, height: int | None = None,
               K: np.ndarray | None = None, t_ns: int | None = None, median_depth: bool = False) -> RenderOutput:
        """Render the map (no grad) from T_world_cam (4, 4), by default at the mapping resolution and intrinsics;
        at time ``t_ns`` the transient Gaussians show as they were then (``transient_front``), without a time
        only the static ones; median_depth: also the median depth (``RenderOutput.depth_median``)."""
        T = _check_pose(T_world_cam, "render")
        Kt = self.K if K is None else torch.as_tensor(K, dtype=torch.float32)
        with torch.no_grad():
            scale = self._opacity_scale(t_ns)
            return render(self.model, torch.from_numpy(np.linalg.inv(T)).float(), Kt, width or self.width,
                          height or self.height, self.config.raster, opacity_scale=scale, median_depth=median_depth)

    def _opacity_scale(self, t_ns: int | None) -> torch.Tensor | None:
        """(N,) visibility of each Gaussian at time t_ns (1 for static ones; without a time 0 for the transient ones),
        or None when no Gaussian is transient."""
        if not bool(self._transient.any()):
            return None
        if t_ns is None:
            return (~self._transient).to(self._t_seed_s.dtype)
        dt = ((t_ns - self._t0_ns) * 1e-9 - self._t_seed_s) * torch.exp(-self._log_sigma_t)
        return torch.where(self._transient, torch.exp(-0.5 * dt * dt), torch.ones_like(dt))

    @property
    def num_transient(self) -> int:
        """How many Gaussians are transient (``transient_front``)."""
        return int(self._transient.sum())

    def static_model(self) -> GaussianModel:
        """The map without its transient Gaussians (the model itself when there are none): what a static consumer
        (PLY, PointCloud2) should get."""
        if not bool(self._transient.any()):
            return self.model
        return GaussianModel(**self.model.select(~self._transient))

    # ------------------------------------------------------------------ seeding
    @torch.no_grad()
    def _centre_zbuffer(self, T_cam_world: torch.Tensor, t_ns: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(covered, depth [m]), both (h, w), of the ``seed_visibility="points"`` test (see ``MapperConfig``); depth
        is inf where no centre is near. Opacities are taken at time ``t_ns`` (``_opacity_scale``)."""
        c = self.config
        s = c.seed_stride
        hb, wb = -(-self.height // s), -(-self.width // s)
        T = T_cam_world.to(self.model.means.dtype)
        p = self.model.means.detach() @ T[:3, :3].T + T[:3, 3]
        z = p[:, 2]
        zs = torch.where(z > c.raster.near_m, z, torch.ones_like(z))
        K = self.K
        u = K[0, 0] * p[:, 0] / zs + K[0, 2]
        v = K[1, 1] * p[:, 1] / zs + K[1, 2]
        op = self.model.opacities.detach()
        scale = self._opacity_scale(t_ns)
        op = op if scale is None else op * scale.detach()
        ok = (z > c.raster.near_m) & (op >= 0.5 * c.seed_alpha_max) & \
            (u > -0.5) & (u < self.width - 0.5) & (v > -0.5) & (v < self.height - 0.5)
        cell = torch.div(v[ok] + 0.5, s, rounding_mode="floor").long() * wb + \
            torch.div(u[ok] + 0.5, s, rounding_mode="floor").long()
        zb = torch.full((hb * wb,), math.inf, dtype=z.dtype).scatter_reduce(0, cell, z[ok], "amin")
        zb = zb.view(hb, wb)
        near = -torch.nn.functional.max_pool2d(-zb[None, None], 3, stride=1, padding=1)[0, 0]
        up = lambda a: a.repeat_interleave(s, 0).repeat_interleave(s, 1)[:self.height, :self.width]  # noqa: E731
        occupied = torch.isfinite(zb).to(z.dtype)[None, None]
        # Counts of occupied cells in each 3 x 3 neighbourhood (zero padding: the border counts what is inside).
        count = torch.nn.functional.avg_pool2d(occupied, 3, stride=1, padding=1, count_include_pad=True)[0, 0] * 9
        cov = count > 1.5
        return up(cov), up(near)

    def _seed(self, kf: MapKeyframe) -> int:
        c = self.config
        if kf.depth is None:
            return 0
        need = kf.depth > 0
        front = torch.zeros_like(need)
        if len(self.model) > 0 and c.seed_visibility == "points":
            covered, depth = self._centre_zbuffer(kf.T_cam_world, kf.t_ns)
            front = covered & (kf.depth < c.seed_front_ratio * depth)
            need &= ~covered | front
        elif len(self.model) > 0:
            with torch.no_grad():
                r = render(self.model, kf.T_cam_world, self.K, self.width, self.height, c.raster,
                           opacity_scale=self._opacity_scale(kf.t_ns))
            hole = r.alpha < c.seed_alpha_max
            front = ~hole & (kf.depth < c.seed_front_ratio * r.depth)
            need &= hole | front
        s = c.seed_stride
        off = int(self._rng.integers(0, s))
        grid = torch.zeros_like(need)
        grid[off::s, off::s] = True
        vv, uu = torch.nonzero(need & grid, as_tuple=True)
        room = c.max_gaussians - len(self.model)
        if room <= 0 or vv.numel() == 0:
            return 0
        if vv.numel() > room:
            pick = torch.randperm(vv.numel(), generator=self._gen)[:room]
            vv, uu = vv[pick], uu[pick]
        z = kf.depth[vv, uu]
        K = self.K
        pc = torch.stack([(uu - K[0, 2]) / K[0, 0] * z, (vv - K[1, 2]) / K[1, 1] * z, z], 1)
        T_wc = torch.linalg.inv(kf.T_cam_world)
        pw = pc @ T_wc[:3, :3].T + T_wc[:3, 3]
        scale = c.seed_scale_factor * s * z / K[0, 0]
        new = GaussianModel.from_points(pw, kf.rgb[vv, uu], scale, c.seed_opacity)
        if self._lr_means is None:
            self._lr_means = c.lr_means_rel * float(z.median())
        n = int(vv.numel())
        transient = front[vv, uu] if c.transient_front else torch.zeros(n, dtype=torch.bool)
        self._add(new.detached(), torch.full((n,), (kf.t_ns - self._t0_ns) * 1e-9), transient,
                  torch.full((n,), math.log(c.transient_sigma_s)))
        return n

    _lr_means: float | None = None

    def _add(self, raw: dict[str, torch.Tensor], t_seed_s: torch.Tensor, transient: torch.Tensor,
             log_sigma_t: torch.Tensor) -> None:
        """Append Gaussians ``raw`` with their time attributes (n,) each."""
        n_new = raw["means"].shape[0]
        self.model.extend(raw)
        self._ensure_opt().resize(self.model, None, n_new)
        self._grad_acc = torch.cat([self._grad_acc, torch.zeros(n_new)])
        self._grad_cnt = torch.cat([self._grad_cnt, torch.zeros(n_new)])
        self._t_seed_s = torch.cat([self._t_seed_s, t_seed_s.float()])
        self._transient = torch.cat([self._transient, transient.bool()])
        self._log_sigma_t = torch.cat([self._log_sigma_t.detach(), log_sigma_t.float()]).requires_grad_(True)
        self._sigma_opt.append(n_new)

    def _keep(self, keep: torch.Tensor) -> None:
        self.model.replace(**self.model.select(keep))
        self._ensure_opt().resize(self.model, keep, 0)
        self._grad_acc, self._grad_cnt = self._grad_acc[keep], self._grad_cnt[keep]
        self._t_seed_s, self._transient = self._t_seed_s[keep], self._transient[keep]
        self._log_sigma_t = self._log_sigma_t.detach()[keep].requires_grad_(True)
        self._sigma_opt.keep(keep)

    def _ensure_opt(self) -> _Adam:
        c = self.config
        if self._opt is None:
            self._opt = _Adam({"means": self._lr_means or 1e-3, "quats_wxyz": c.lr_quats, "log_scales": c.lr_log_scales,
                               "opacity_logits": c.lr_opacity, "f_dc": c.lr_f_dc})
        return self._opt

    # ------------------------------------------------------------------ optimisation
    def _pick(self) -> MapKeyframe:
        c = self.config
        n = len(self.keyframes)
        if n > c.window and self._rng.random() < c.p_old:
            return self.keyframes[int(self._rng.integers(0, n - c.window))]
        lo = max(0, n - c.window)
        if self._rng.random() < 0.5:
            return self.keyframes[-1]
        return self.keyframes[int(self._rng.integers(lo, n))]

    def step(self, kf: MapKeyframe | None = None, densify: bool = True) -> dict:
        """One optimisation step on ``kf`` (default: sampled from the window), with the periodic densification
        unless ``densify`` is False. Returns the loss terms."""
        if len(self.model) == 0 or not self.keyframes:
            return {}
        kf = kf or self._pick()
        c = self.config
        r = render(self.model, kf.T_cam_world, self.K, self.width, self.height, c.raster,
                   opacity_scale=self._opacity_scale(kf.t_ns))
        color = r.color
        if c.exposure:
            if kf.exposure_opt is None:
                kf.exposure_opt = torch.optim.Adam([kf.exposure], lr=c.lr_exposure)
            color = torch.exp(kf.exposure[0]) * color + kf.exposure[1]
        loss, terms = mapping_loss(color, r.depth, r.alpha, r.normal, kf.rgb, kf.depth, self.K, c.loss,
                                   kf.conf, kf.normals)
        loss.backward()
        if c.exposure:
            kf.exposure_opt.step()
            kf.exposure_opt.zero_grad()
        with torch.no_grad():
            vis = r.radii > 0
            if r.means2d.grad is not None:
                self._grad_acc[vis] += r.means2d.grad[vis].norm(dim=1)
                self._grad_cnt[vis] += 1
        self._ensure_opt().step(self.model)
        self._sigma_opt.step(self._log_sigma_t)  # transient Gaussians' σ_t (the static ones get no gradient)
        self._steps += 1
        if densify and c.densify_every and self._steps % c.densify_every == 0:
            self.densify_and_prune()
        return terms

    @torch.no_grad()
    def densify_and_prune(self) -> dict:
        """Clone / split high-gradient Gaussians, then remove transparent and oversized ones."""
        c = self.config
        n0 = len(self.model)
        avg = self._grad_acc / self._grad_cnt.clamp_min(1)
        raw = self.model.detached()
        f = float(self.K[0, 0])
        # Screen size proxy: σ_max · f / (median keyframe depth), good enough to tell "large" from "small".
        depth_ref = (self._lr_means / c.lr_means_rel) if self._lr_means else 3.0
        size_px = torch.exp(raw["log_scales"]).amax(1) * f / depth_ref
        hot = avg > c.densify_grad_px
        room = max(0, c.max_gaussians - n0)
        hot_idx = torch.nonzero(hot).squeeze(1)[:room]
        split = hot_idx[size_px[hot_idx] > c.split_scale_px]
        clone = hot_idx[size_px[hot_idx] <= c.split_scale_px]
        new = {k: v[clone] for k, v in raw.items()}
        if split.numel():
            from genie4d_core.slam.gaussians.model import quat_wxyz_to_rotmat

            R = quat_wxyz_to_rotmat(raw["quats_wxyz"][split])
            s = torch.exp(raw["log_scales"][split])
            off = (R @ (torch.randn(split.numel(), 3, generator=self._gen) * s)[..., None])[..., 0]
            sp = {k: v[split] for k, v in raw.items()}
            sp["log_scales"] = sp["log_scales"] - math.log(1.6)
            raw["log_scales"][split] -= math.log(1.6)
            raw["means"][split] -= off
            sp["means"] = sp["means"] + off
            new = {k: torch.cat([new[k], sp[k]]) for k in PARAM_NAMES}
        self.model.replace(**raw)
        if new["means"].shape[0]:
            parents = torch.cat([clone, split])  # the new rows copy their parents' time attributes
            self._add(new, self._t_seed_s[parents], self._transient[parents], self._log_sigma_t.detach()[parents])
        self._grad_acc.zero_()
        self._grad_cnt.zero_()
        op = self.model.opacities.detach()
        big = self.model.scales.detach().amax(1) > c.prune_scale_m
        keep = (op >= c.prune_opacity) & ~big & torch.isfinite(self.model.means.detach()).all(1)
        if not bool(keep.all()):
            self._keep(keep)
        return {"cloned": int(clone.numel()), "split": int(split.numel()), "pruned": int((~keep).sum()),
                "gaussians": len(self.model)}

    # ------------------------------------------------------------------ public
    def add_keyframe(self, t_ns: int, image: np.ndarray, T_world_cam: np.ndarray, depth_m: np.ndarray | None = None,
                     confidence: np.ndarray | None = None, iters: int | None = None) -> dict:
        """Add one keyframe and run the windowed optimisation.

        image: (H, W) mono8 or (H, W, 3) rgb8 at the camera's size; T_world_cam: (4, 4) metric camera pose;
        depth_m: (h, w) z [m] (0 = unknown) at any resolution with the image's aspect ratio — required for the
        first keyframe (the map is seeded from it); confidence: (h, w) in [0, 1] (same size as depth).
        Raises MapperError (map unchanged) for a NaN / non-rigid pose or an empty depth map."""
        t0 = time.perf_counter()
        kf = self._prepare(t_ns, image, T_world_cam, depth_m, confidence)
        if self._t0_ns is None:
            self._t0_ns = int(t_ns)
        if kf.depth is None and len(self.model) == 0:
            raise MapperError(f"keyframe {t_ns}: the first keyframe needs a depth map to seed the map")
        self.keyframes.append(kf)
        seeded = self._seed(kf)
        last = {}
        n_it = self.config.iters_per_keyframe if iters is None else iters
        for i in range(n_it):
            last = self.step(kf if i == 0 else None)
        dt = time.perf_counter() - t0
        self.timings_s.append(dt)
        info = {"t_ns": int(t_ns), "seeded": seeded, "gaussians": len(self.model), "seconds": dt, **last}
        self.history.append(info)
        return info

    def refine(self, iters: int, final_lr_scale: float | None = None, densify: bool = True) -> None:
        """Extra optimisation steps over all keyframes (e.g. at the end of a sequence), each on a keyframe drawn
        uniformly. The learning rates fall log-linearly from their values to ``final_lr_scale`` (default
        ``config.refine_final_lr_scale``) times them over the ``iters`` steps (1 = constant) and are restored
        afterwards; ``densify`` False keeps the Gaussian set fixed."""
        if not self.keyframes or iters <= 0:
            return
        if final_lr_scale is None:
            final_lr_scale = self.config.refine_final_lr_scale
        if not 0.0 < final_lr_scale <= 1.0:
            raise MapperError(f"refine: final_lr_scale must be in (0, 1], got {final_lr_scale}")
        opt = self._ensure_opt()
        base = dict(opt.lrs)
        try:
            for i in range(iters):
                f = final_lr_scale ** (i / max(1, iters - 1))
                opt.lrs = {k: v * f for k, v in base.items()}
                self.step(self.keyframes[int(self._rng.integers(0, len(self.keyframes)))], densify=densify)
        finally:
            opt.lrs = base
