"""Online semantic-4D inference on keyframes (ROS-free; the ``semantic4d`` node wraps it).

:class:`Semantic4DRunner` keeps a **reference keyframe** and runs the shipped pairwise model once per new keyframe
on the pair (reference, new) — cost O(T) over a clip, as in training. Every ``reanchor_every`` keyframes the newest
keyframe becomes the reference. The reference's tokens (shared encoder + Semantic Injection Adapter) and its
labels are computed once per reference.

Per keyframe the runner returns :class:`Points4D`: the reference pixels' tracked positions at the new keyframe's time
(the tracking head ^iX^i_j), moved into the ODOM frame with the reference keyframe's pose ``T_odom_camera``, plus
the results of the previous ``clip_window - 1`` keyframes (so one output holds a short 4D clip; ``t_s`` <= 0 is the
point's time relative to the newest keyframe). ``track_id`` is stable per reference pixel (unique across
re-anchoring, never 0), so a consumer can follow a track across messages. With ``surface`` (the default) each output
also holds the newest keyframe's own pixels at its time (``track_id`` 0): the surface the camera sees now, labelled
on that keyframe, back-projected from its depth when it carries one. That is what the world model reads objects
from: the tracking head hardly moves with the movers.

Images are resized (area) to ``target_height`` rows (the model was trained at 160 x 120) and centre-cropped to
multiples of the patch size (width at most ``max_width``); intrinsics follow the same scale and crop (lens distortion
is ignored: the model is pinhole). Mono images are replicated to RGB.

**Metric scale.** The model was trained on metric synthetic data, but its output is only trusted up to scale. The
runner multiplies the model's points by ``scale``:

1. ``depth``: when the reference keyframe carries a depth image, the median of depth / predicted z over the
   reference's valid pixels (from the pair (reference, reference));
2. ``vio_baseline``: otherwise, for each pair whose VIO camera baseline is at least ``min_baseline_m``, the
   camera position of the new keyframe in the reference frame is recovered from the model's reconstruction
   (PnP-RANSAC on ^iX^j_j against the new keyframe's pixels) and scale = |VIO baseline| / |model baseline|;
   the median of these estimates within the current reference is used;
3. ``prior``: until either exists, the scale that puts the reference's median predicted depth at
   ``prior_depth_m`` (the model's raw output is normalised to a mean point norm of about 1: training is
   scale-invariant, DUSt3R-style).

Measured on held-out ``tum-dynamic`` seeds 1000/1001 (ground-truth poses standing in for the VIO, keyframes every
3rd frame, reference re-anchored every 12): the VIO-baseline scale at the end of each reference was 0.28-0.77 x the
depth-derived one in colour and 0.16-0.88 x in grey (medians 0.75 / 0.30 colour, 0.55 / 0.17 grey): it is biased
LOW and noisy, a rough fallback only. With depth, the reference's points lie a median 0.16 m from the true surface
(``tests/core/semantic4d/test_infer.py``). Publish depth in the keyframe where you have it.

``Points4D.scale_source`` says which one applied. Labels: :mod:`genie4d_core.semantic4d.labels` (probe on the
same frozen features the adapter reads); ``confidence`` is the label's probability, ``track_confidence`` the
tracking head's confidence mapped to 0..1 (1 - 1/c).

Optional diffusion refiner: ``refiner="auto"`` uses ``genie4d_core.semantic4d.refiner.load_refiner()`` when that module
exists (``Refiner.refine_outputs(out, fused_i, fused_j)``); otherwise the runner runs without it and says so in
``refiner_status``.
"""
from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from genie4d_core.config.runners import RunnerConfig
from genie4d_core.errors import ConfigError, Genie4DError
from genie4d_core.geometry import T_inverse
from genie4d_core.geometry.resample import resize_nearest
from genie4d_core.semantic4d.model import PairOutput
from genie4d_core.synth.scene import DYNAMIC_CLASS_IDS

log = logging.getLogger("genie4d.semantic4d")
DYNAMIC_LABELS = np.array(DYNAMIC_CLASS_IDS, np.uint8)
"""Class ids of the dynamic classes: every pixel with one of them goes into the keyframe surface."""

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
DEFAULT_CHECKPOINT = CHECKPOINT_DIR / "adapter_semloss.pt"

POINTS4D_DTYPE = np.dtype({
    "names": ["x", "y", "z", "t", "track_id", "label", "confidence", "rgb"],
    "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "u1", "<f4", "<f4"],
    "offsets": [0, 4, 8, 12, 16, 20, 24, 28], "itemsize": 32})
"""Layout of one 4D point (32 bytes): x y z [m, odom frame] float32; t [s relative to the header stamp] float32;
track_id uint32; label uint8 (class id) + 3 padding bytes; confidence (label probability, 0..1) float32; rgb float32
holding the packed 0x00RRGGBB bytes (the PCL / RViz convention)."""


class KeyframeError(Genie4DError):
    """A keyframe the runner cannot use (wrong image shape, bad intrinsics, non-finite pose)."""


@dataclass(frozen=True)
class KeyframeInput:
    """One keyframe as the runner needs it."""

    t_ns: int
    """Stamp [ns]."""
    keyframe_id: int
    image: np.ndarray
    """(H, W) mono8 or (H, W, 3) RGB uint8."""
    K: np.ndarray
    """(3, 3) pinhole intrinsics of ``image`` [px]."""
    T_odom_camera: np.ndarray
    """(4, 4) pose of the camera optical frame in odom."""
    depth_m: np.ndarray | None = None
    """(H, W) depth [m] (0 / non-finite = invalid), or None."""


@dataclass(frozen=True)
class Points4D:
    """One output: N points (arrays of length N). Frames: positions in odom; times relative to ``t_ns``."""

    t_ns: int
    """Stamp of the newest keyframe (the header stamp)."""
    keyframe_id: int
    reference_id: int
    """keyframe_id of the current reference."""
    xyz_odom_m: np.ndarray
    """(N, 3) float32 positions [m] in the odom frame."""
    t_s: np.ndarray
    """(N,) float32 time of each point relative to t_ns [s] (<= 0)."""
    track_id: np.ndarray
    """(N,) uint32 stable id of the reference pixel the point belongs to; 0 = the newest keyframe's own surface (no
    track, ``RunnerConfig.surface``)."""
    label: np.ndarray
    """(N,) uint8 class id (``label_names``)."""
    confidence: np.ndarray
    """(N,) float32 probability of ``label`` (0..1)."""
    track_confidence: np.ndarray
    """(N,) float32 tracking-head confidence mapped to 0..1."""
    rgb: np.ndarray
    """(N, 3) uint8 colour of the reference pixel."""
    scale: float
    """Factor applied to the model's points."""
    scale_source: str
    """``depth``, ``vio_baseline`` or ``prior`` (see the module docstring)."""
    infer_ms: float = 0.0
    """Wall time of this keyframe's inference [ms]."""

    def __len__(self) -> int:
        return len(self.t_s)

    def to_structured(self) -> np.ndarray:
        """(N,) array of ``POINTS4D_DTYPE``."""
        out = np.zeros(len(self), POINTS4D_DTYPE)
        out["x"], out["y"], out["z"] = self.xyz_odom_m.T
        out["t"], out["track_id"], out["label"], out["confidence"] = (self.t_s, self.track_id, self.label,
                                                                       self.confidence)
        out["rgb"] = pack_rgb(self.rgb)
        return out


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 -> (N,) float32 whose bytes are 0x00RRGGBB."""
    rgb = np.asarray(rgb, np.uint32)
    return ((rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]).astype(np.uint32).view(np.float32)


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_rgb`: (N,) float32 -> (N, 3) uint8."""
    u = np.ascontiguousarray(packed, np.float32).view(np.uint32)
    return np.stack([(u >> 16) & 255, (u >> 8) & 255, u & 255], axis=1).astype(np.uint8)


@dataclass(frozen=True)
class PreparedImage:
    """The model-resolution version of a keyframe."""

    image: torch.Tensor
    """[1, 3, h, w] float 0..1."""
    rgb: np.ndarray
    """(h, w, 3) uint8."""
    K: np.ndarray
    """(3, 3) intrinsics of the resized, cropped image."""
    depth_m: np.ndarray | None
    """(h, w) depth [m] (nearest-neighbour resized) or None."""


def prepare_image(image: np.ndarray, K: np.ndarray, depth_m: np.ndarray | None, target_height: int,
                  max_width: int, multiple: int) -> PreparedImage:
    """Resize to ``target_height`` rows (INTER_AREA), centre-crop to multiples of ``multiple`` (width <= max_width),
    mono -> RGB; K scaled and shifted consistently (pixel centres at integer coordinates)."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (1, 3))):
        raise KeyframeError(f"keyframe image must be (H, W) or (H, W, 3) uint8, got {img.shape} {img.dtype}")
    H, W = img.shape[:2]
    if H < 8 or W < 8:
        raise KeyframeError(f"keyframe image {W}x{H} is too small")
    K = np.asarray(K, float)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise KeyframeError(f"keyframe intrinsics are not a valid pinhole K: {K.tolist()}")
    if depth_m is not None and np.asarray(depth_m).shape != (H, W):
        raise KeyframeError(f"keyframe depth {np.asarray(depth_m).shape} does not match the image {H}x{W}")
    s = target_height / H
    w_s = max(multiple, round(W * s))
    h_s = int(target_height)
    resized = cv2.resize(img, (w_s, h_s), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    if resized.ndim == 2:
        resized = np.repeat(resized[..., None], 3, axis=2)
    elif resized.shape[2] == 1:
        resized = np.repeat(resized, 3, axis=2)
    w_c = min(w_s - w_s % multiple, max_width - max_width % multiple)
    h_c = h_s - h_s % multiple
    x0, y0 = (w_s - w_c) // 2, (h_s - h_c) // 2
    rgb = np.ascontiguousarray(resized[y0:y0 + h_c, x0:x0 + w_c])
    sx, sy = w_s / W, h_s / H
    K2 = np.array([[K[0, 0] * sx, 0.0, (K[0, 2] + 0.5) * sx - 0.5 - x0],
                   [0.0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5 - y0], [0.0, 0.0, 1.0]])
    depth = None
    if depth_m is not None:
        d = resize_nearest(np.nan_to_num(np.asarray(depth_m, np.float32), nan=0.0, posinf=0.0, neginf=0.0),
                           (w_s, h_s))
        depth = d[y0:y0 + h_c, x0:x0 + w_c]
    tensor = torch.from_numpy(rgb.transpose(2, 0, 1).copy()).float().div_(255.0)[None]
    return PreparedImage(tensor, rgb, K2, depth)


def synthetic_keyframes(n: int, seed: int = 1001, stride: int = 3, preset: str = "tum-dynamic",
                        resolution_scale: float = 0.25) -> list[KeyframeInput]:
    """``n`` keyframes (every ``stride``-th frame, ground-truth poses, no depth) of a synthetic sequence: inputs for
    comparisons and tests of the runner (seeds >= 1000 are held out from training)."""
    from genie4d_core.synth import generate
    from genie4d_core.synth.presets import get_preset

    rate_hz = get_preset(preset).frame_rate_hz
    seq = generate(preset, seed, (n * stride + 1) / rate_hz + 0.5, resolution_scale=resolution_scale, distort=False)
    out = []
    for k in range(n):
        f = seq.render_frame(stride * k)
        out.append(KeyframeInput(t_ns=int(f.t_ns), keyframe_id=k, image=f.image, K=seq.camera.K,
                                 T_odom_camera=np.asarray(f.T_world_cam)))
    return out


def load_refiner_auto(spec: str) -> tuple[object | None, str]:
    """(refiner or None, human-readable status) for ``RunnerConfig.refiner``."""
    if spec == "none":
        return None, "refiner disabled (refiner=none)"
    try:
        from genie4d_core.semantic4d.refiner import load_refiner
    except ImportError as exc:
        if spec != "auto":
            raise ConfigError(f"refiner {spec!r} requested but genie4d_core.semantic4d.refiner is missing: "
                              f"{exc}") from None
        return None, "refiner module not available (genie4d_core.semantic4d.refiner): running without it"
    ref = load_refiner(None if spec == "auto" else spec)
    if ref is None:
        return None, "refiner module present but no refiner checkpoint: running without it"
    return ref, f"refiner loaded ({type(ref).__name__})"


@dataclass
class _Reference:
    keyframe_id: int
    t_ns: int
    epoch: int
    prep: PreparedImage
    T_odom_camera: np.ndarray
    sem: torch.Tensor | None
    tokens: torch.Tensor  # [1, N, D] fused tokens of the reference
    grid_h: int
    grid_w: int
    sample: np.ndarray  # (M,) flat pixel indices emitted for this reference
    label: np.ndarray  # (M,) uint8
    label_conf: np.ndarray  # (M,) float32
    label_map: np.ndarray  # (h·w,) uint8 label of every pixel
    conf_map: np.ndarray  # (h·w,) float32 its probability
    self_pair: PairOutput | None = None  # the pair (reference, reference)
    scale: float = 1.0
    scale_source: str = "prior"
    scale_estimates: list = field(default_factory=list)


@dataclass(frozen=True)
class _Slice:
    t_ns: int
    xyz: np.ndarray
    track_id: np.ndarray
    label: np.ndarray
    conf: np.ndarray
    track_conf: np.ndarray
    rgb: np.ndarray


class Semantic4DRunner:
    """Keyframes in, :class:`Points4D` out (see the module docstring). Not thread-safe: one caller at a time."""

    def __init__(self, cfg: RunnerConfig | None = None) -> None:
        from genie4d_core.compute.device import resolve_device
        from genie4d_core.semantic4d.encoders import build_encoder
        from genie4d_core.semantic4d.labels import DEFAULT_CHECKPOINT as LABELS_CHECKPOINT
        from genie4d_core.semantic4d.labels import class_names, load_probe
        from genie4d_core.semantic4d.train import load_checkpoint

        self.cfg = (cfg or RunnerConfig()).validate()
        torch.set_num_threads(self.cfg.threads)
        self.device = resolve_device(self.cfg.device)
        self.checkpoint = str(self.cfg.checkpoint or DEFAULT_CHECKPOINT)
        self.model, self.train_cfg, _ = load_checkpoint(self.checkpoint)
        if self.model.cfg.slam_prior:
            raise ConfigError(f"{self.checkpoint}: a SLAM-conditioned model (variant slam); the keyframe runner does "
                              "not feed it the SLAM's depth priors yet, so it can be evaluated "
                              "(genie4d eval semantic4d) but not run on keyframes")
        self.patch = self.model.cfg.patch_size
        needs_sem = self.model.cfg.use_adapter
        self.probe = None
        self.label_names = class_names()
        self.labels_path: str | None = None
        if self.cfg.labels_checkpoint != "none":
            self.probe, self.label_names, _ = load_probe(self.cfg.labels_checkpoint)
            self.labels_path = str(self.cfg.labels_checkpoint or LABELS_CHECKPOINT)
            needs_sem = True
        self.encoder = None
        if needs_sem:
            enc_cfg = self.train_cfg.encoder if self.model.cfg.use_adapter else self.probe.cfg.encoder
            if self.probe is not None and self.probe.cfg.encoder != enc_cfg:
                raise ConfigError(f"label probe reads encoder {self.probe.cfg.encoder} but the model uses {enc_cfg}")
            self.encoder = build_encoder(enc_cfg)
        self.refiner, self.refiner_status = load_refiner_auto(self.cfg.refiner)
        if self.refiner is not None:
            try:
                self.refiner.check_backbone(self.model)  # a refiner only fits the backbone it was trained on
            except ConfigError as exc:
                if self.cfg.refiner != "auto":
                    raise
                self.refiner, self.refiner_status = None, f"refiner not used: {exc}"
        log.info(self.refiner_status)
        for net in (self.model, self.encoder, self.probe, self.refiner.net if self.refiner is not None else None):
            if net is not None:
                net.to(self.device)
        self._onnx: dict[tuple[int, int], tuple[object, object]] = {}
        """backend onnxruntime: image (H, W) -> (Semantic4DOnnx, refiner running its graphs or None)."""
        self.reference: _Reference | None = None
        self.since_anchor = 0
        self.epoch = -1
        self.window: deque[_Slice] = deque(maxlen=self.cfg.clip_window)
        self.counts = {"keyframes": 0, "references": 0, "points": 0, "scale_estimates": 0, "pnp_failures": 0}

    # --- model pieces --------------------------------------------------------------------------------------------
    def sources(self) -> dict[str, str]:
        """Checkpoint role -> path of what this runner loaded (recorded in, and checked against, an export)."""
        src = {"semantic4d": self.checkpoint}
        if self.probe is not None and self.labels_path is not None:
            src["labels"] = self.labels_path
        if self.refiner is not None and self.refiner.path is not None:
            src["refiner"] = str(self.refiner.path)
        return src

    def _onnx_for(self, hw: tuple[int, int]) -> tuple[object, object]:
        """(Semantic4DOnnx, refiner on its graphs or None) for images of size hw (backend onnxruntime)."""
        if hw in self._onnx:
            return self._onnx[hw]
        import copy

        from genie4d_core.export.bundle import OrtDenoiser, Semantic4DOnnx, cache_dir, export_for_runner, load_bundle

        src = self.sources()
        folder = Path(self.cfg.onnx_dir) if self.cfg.onnx_dir else cache_dir(src, hw)
        if not self.cfg.onnx_dir and not (folder / "manifest.json").is_file():
            log.info("exporting the loaded checkpoints to ONNX for %dx%d images: %s", hw[1], hw[0], folder)
            export_for_runner(self.model, self.encoder, self.probe, self.refiner, hw, folder, src)
        own = {k: v for k, v in src.items() if k != "refiner"}
        graphs = load_bundle(folder, "semantic4d", own, hw, self.cfg.threads)
        need = {"frame_tokens", "pair_decoder"} | ({"semantic_encoder"} if self.encoder is not None else set()) | (
            {"label_probe"} if self.probe is not None else set())
        if need - set(graphs):
            raise ConfigError(f"onnx_dir {folder}: no {', '.join(sorted(need - set(graphs)))} graph for what this "
                              "runner loaded (export it with the same --labels, or set labels_checkpoint:=none)")
        nets = Semantic4DOnnx(graphs)
        refiner = None
        if self.refiner is not None:
            rdir = folder / "refiner"
            if not (rdir / "manifest.json").is_file():
                raise ConfigError(f"onnx_dir {folder}: the refiner runs but {rdir} holds no export of it (genie4d "
                                  f"export --model refiner --out {rdir}), or set refiner:=none")
            rsrc = {k: v for k, v in src.items() if k in ("refiner", "semantic4d")}
            refiner = copy.copy(self.refiner)
            refiner.net = OrtDenoiser(self.refiner.net, load_bundle(rdir, "refiner", rsrc, hw, self.cfg.threads))
        self._onnx[hw] = (nets, refiner)
        return nets, refiner

    @torch.no_grad()
    def _tokens(self, prep: PreparedImage) -> tuple[torch.Tensor, torch.Tensor | None, int, int]:
        image = prep.image.to(self.device)
        p = self.patch
        h, w = image.shape[-2] // p, image.shape[-1] // p
        if self.cfg.backend == "onnxruntime":
            nets, _ = self._onnx_for(tuple(image.shape[-2:]))
            sem = nets.features(image) if self.encoder is not None else None
            return nets.tokens(image, sem if self.model.cfg.use_adapter else None), sem, h, w
        sem = self.encoder.encode(image) if self.encoder is not None else None
        tok, h, w = self.model.encode_frame(image)
        if self.model.cfg.use_adapter:
            tok = self.model.inject(tok, sem)
        return tok, sem, h, w

    @torch.no_grad()
    def _labels(self, sem: torch.Tensor, prep: PreparedImage) -> tuple[torch.Tensor, torch.Tensor]:
        """(label, probability) [1, H, W] of the reference's pixels, on the CPU."""
        from genie4d_core.semantic4d.labels import labels_from_logits

        image = prep.image.to(self.device)
        if self.cfg.backend == "onnxruntime":
            nets, _ = self._onnx_for(tuple(image.shape[-2:]))
            return labels_from_logits(nets.probe_logits(sem, image))
        lab, conf = self.probe.predict(sem, image)
        return lab.cpu(), conf.cpu()

    def _label_maps(self, sem: torch.Tensor | None, prep: PreparedImage) -> tuple[np.ndarray, np.ndarray]:
        """(label uint8, probability float32) of every pixel, flat (h·w,); zeros without a probe."""
        n = prep.rgb.shape[0] * prep.rgb.shape[1]
        if self.probe is None:
            return np.zeros(n, np.uint8), np.zeros(n, np.float32)
        lab, conf = self._labels(sem, prep)
        return lab[0].numpy().ravel().astype(np.uint8), conf[0].numpy().ravel().astype(np.float32)

    @torch.no_grad()
    def _pair(self, ti: torch.Tensor, tj: torch.Tensor, h: int, w: int, img_i: torch.Tensor,
              img_j: torch.Tensor) -> PairOutput:
        """Both heads for (reference, target), refined when a refiner runs; the head tensors on the CPU."""
        img_i, img_j = img_i.to(self.device), img_j.to(self.device)
        refiner = self.refiner
        if self.cfg.backend == "onnxruntime":
            nets, refiner = self._onnx_for(tuple(img_i.shape[-2:]))
            out = nets.decode(ti, tj, img_i, img_j)
        else:
            out = self.model.decode(ti, tj, h, w, img_i, img_j)
        if refiner is not None:
            out = refiner.refine_outputs(out, ti, tj)
        return replace(out, X_track=out.X_track.cpu(), conf_track=out.conf_track.cpu(), X_recon=out.X_recon.cpu(),
                       conf_recon=out.conf_recon.cpu())

    def _anchor(self, kf: KeyframeInput, prep: PreparedImage) -> _Reference:
        tok, sem, gh, gw = self._tokens(prep)
        h, w = prep.rgb.shape[:2]
        per_slice = max(1, self.cfg.max_points // (self.cfg.clip_window + int(self.cfg.surface)))
        stride = max(1, int(np.ceil(np.sqrt(h * w / per_slice))))
        vv, uu = np.mgrid[stride // 2:h:stride, stride // 2:w:stride]
        sample = (vv * w + uu).ravel()[:per_slice]
        label_map, conf_map = self._label_maps(sem, prep)
        self.epoch += 1
        self.counts["references"] += 1
        ref = _Reference(kf.keyframe_id, kf.t_ns, self.epoch, prep, np.asarray(kf.T_odom_camera, float), sem, tok,
                         gh, gw, sample, label_map[sample], conf_map[sample], label_map, conf_map)
        ref.self_pair = out = self._pair(tok, tok, gh, gw, prep.image, prep.image)
        z = out.X_track[0, 2].numpy().ravel()
        zpos = z[z > 1e-3]
        ref.scale = self.cfg.prior_depth_m / float(np.median(zpos)) if zpos.size else 1.0
        if prep.depth_m is not None:
            d = prep.depth_m.ravel()
            ok = (d > 0) & np.isfinite(d) & (z > 1e-3)
            if ok.sum() >= 20:
                ref.scale, ref.scale_source = float(np.median(d[ok] / z[ok])), "depth"
        return ref

    def _vio_scale(self, ref: _Reference, kf: KeyframeInput, prep: PreparedImage, out: PairOutput) -> None:
        """Add one scale estimate from the VIO baseline between the reference and this keyframe (PnP on X_recon)."""
        T_ref_j = T_inverse(ref.T_odom_camera) @ np.asarray(kf.T_odom_camera, float)
        baseline_vio = float(np.linalg.norm(T_ref_j[:3, 3]))
        if baseline_vio < self.cfg.min_baseline_m:
            return
        X = out.X_recon[0].numpy().reshape(3, -1).T.astype(np.float64)  # frame j's pixels, in the reference frame
        c = out.conf_recon[0].numpy().ravel()
        h, w = prep.rgb.shape[:2]
        vv, uu = np.mgrid[0:h, 0:w]
        px = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64)
        keep = np.argsort(-c)[: max(50, len(c) // 4)][:: max(1, len(c) // 4 // 400)]
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(X[keep], px[keep], prep.K, None, iterationsCount=100,
                                                     reprojectionError=2.0, flags=cv2.SOLVEPNP_EPNP)
        if not ok or inliers is None or len(inliers) < 20:
            self.counts["pnp_failures"] += 1
            return
        R, _ = cv2.Rodrigues(rvec)
        baseline_model = float(np.linalg.norm(-R.T @ tvec.ravel()))  # camera j's centre in the reference frame
        if baseline_model < 1e-6:
            self.counts["pnp_failures"] += 1
            return
        ref.scale_estimates.append(baseline_vio / baseline_model)
        self.counts["scale_estimates"] += 1
        ref.scale, ref.scale_source = float(np.median(ref.scale_estimates)), "vio_baseline"

    def _surface(self, kf: KeyframeInput, prep: PreparedImage, ref: _Reference, out: PairOutput,
                 sem_new: torch.Tensor | None) -> _Slice:
        """The new keyframe's own pixels at its time, in odom, labelled on the new keyframe: the reference's sampling
        grid plus every pixel labelled a dynamic class (the objects the world model and planners look for, at full
        resolution). Back-projected from the keyframe's depth where it has one, else the reconstruction head's
        points (frame j's pixels in the reference camera) at the reference's scale. track_id 0: no track."""
        w = prep.rgb.shape[1]
        if sem_new is None:  # the reference itself
            label_map, conf_map = ref.label_map, ref.conf_map
        else:
            label_map, conf_map = self._label_maps(sem_new, prep)
        sample = np.union1d(ref.sample, np.flatnonzero(np.isin(label_map, DYNAMIC_LABELS)))
        label, conf = label_map[sample], conf_map[sample]
        T = np.asarray(kf.T_odom_camera, float)
        if prep.depth_m is not None:
            d = prep.depth_m.ravel()[sample].astype(np.float64)
            ray = np.linalg.inv(prep.K) @ np.stack([sample % w, sample // w, np.ones(len(sample))]).astype(float)
            xyz = (ray * d).T @ T[:3, :3].T + T[:3, 3]
            keep = (d > 0) & np.isfinite(d)
        else:
            X = out.X_recon[0].numpy().reshape(3, -1).T[sample].astype(np.float64) * ref.scale
            xyz = X @ ref.T_odom_camera[:3, :3].T + ref.T_odom_camera[:3, 3]
            keep = np.isfinite(xyz).all(1)
        ct = 1.0 - 1.0 / out.conf_recon[0].numpy().ravel()[sample]
        return _Slice(kf.t_ns, xyz[keep].astype(np.float32), np.zeros(int(keep.sum()), np.uint32), label[keep],
                      conf[keep], ct[keep].astype(np.float32), prep.rgb.reshape(-1, 3)[sample][keep])

    # --- public --------------------------------------------------------------------------------------------------
    def process(self, kf: KeyframeInput) -> Points4D:
        """Run one keyframe; raises KeyframeError for an unusable keyframe (the runner state is unchanged)."""
        import time

        t0 = time.perf_counter()
        T = np.asarray(kf.T_odom_camera, float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise KeyframeError(f"keyframe {kf.keyframe_id}: T_odom_camera must be a finite 4x4 matrix")
        prep = prepare_image(kf.image, kf.K, kf.depth_m, self.cfg.target_height, self.cfg.max_width, self.patch)
        ref = self.reference
        if ref is not None and ref.prep.rgb.shape != prep.rgb.shape:
            ref = None  # the camera changed: start over
        if ref is None or self.since_anchor >= self.cfg.reanchor_every:
            ref = self.reference = self._anchor(kf, prep)
            self.since_anchor = 0
        self.since_anchor += 1
        sem_new = None
        if kf.keyframe_id == ref.keyframe_id and kf.t_ns == ref.t_ns and ref.self_pair is not None:
            out = ref.self_pair
        else:
            tok_new, sem_new, _, _ = self._tokens(prep)
            out = self._pair(ref.tokens, tok_new, ref.grid_h, ref.grid_w, ref.prep.image, prep.image)
            if ref.scale_source != "depth":
                self._vio_scale(ref, kf, prep, out)
        X = out.X_track[0].numpy().reshape(3, -1).T[ref.sample].astype(np.float64) * ref.scale
        xyz = X @ ref.T_odom_camera[:3, :3].T + ref.T_odom_camera[:3, 3]
        ct = 1.0 - 1.0 / out.conf_track[0].numpy().ravel()[ref.sample]
        keep = np.isfinite(xyz).all(1) & (ct >= self.cfg.min_track_confidence)
        n_px = ref.prep.rgb.shape[0] * ref.prep.rgb.shape[1]
        track = ((ref.epoch * n_px + ref.sample) % (2**32 - 1) + 1).astype(np.uint32)  # 0: the surface
        self.window.append(_Slice(kf.t_ns, xyz[keep].astype(np.float32), track[keep], ref.label[keep],
                                  ref.label_conf[keep], ct[keep].astype(np.float32),
                                  ref.prep.rgb.reshape(-1, 3)[ref.sample][keep]))
        self.counts["keyframes"] += 1
        sl = list(self.window)
        if self.cfg.surface:
            sl.append(self._surface(kf, prep, ref, out, sem_new))
        res = Points4D(
            kf.t_ns, kf.keyframe_id, ref.keyframe_id, np.concatenate([s.xyz for s in sl]),
            np.concatenate([np.full(len(s.xyz), (s.t_ns - kf.t_ns) * 1e-9, np.float32) for s in sl]),
            np.concatenate([s.track_id for s in sl]), np.concatenate([s.label for s in sl]),
            np.concatenate([s.conf for s in sl]), np.concatenate([s.track_conf for s in sl]),
            np.concatenate([s.rgb for s in sl]), ref.scale, ref.scale_source,
            (time.perf_counter() - t0) * 1e3)
        self.counts["points"] += len(res)
        return res

    def reset(self) -> None:
        """Forget the reference and the window (e.g. after the odometry was reset)."""
        self.reference, self.since_anchor = None, 0
        self.window.clear()
