"""The semantic-4D evaluation run: model variants (and the classical baselines) on held-out synthetic clips, scored
with :mod:`~genie4d_core.semantic4d.metrics`; the shipped checkpoints; latency vs clip length.

Metrics: :mod:`genie4d_core.semantic4d.metrics`; baselines: :mod:`genie4d_core.semantic4d.baselines`; figures:
:mod:`genie4d_core.semantic4d.figures`; the ``genie4d eval all`` tables: :mod:`genie4d_core.benchmark.semantic4d`.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.semantic4d.baselines import klt_pixel_tracks, klt_tracks, klt_tracks_slam
from genie4d_core.semantic4d.data import SequenceFrames, clip_frames, collate
from genie4d_core.semantic4d.metrics import (
    apd_metrics,
    depth_breakdown,
    query_pixels,
    recon_chamfer,
    sample_at,
)


@dataclass
class ClipPrediction:
    track: np.ndarray
    """(T, 3, H, W) ^0X^0_j of every clip frame j."""
    recon: np.ndarray
    """(T, 3, H, W) ^0X^j_j."""
    latency_s: float
    """Mean wall time per frame (pair): semantic features (once per new frame, cached) + model forward (+ the
    refiner when one is used); the ground-truth rendering is not timed."""
    refiner_latency_s: float = 0.0
    """Of ``latency_s``: the refiner's share per frame (0 without a refiner)."""


class ModelRunner:
    """Pairwise inference of a trained model over a clip (reference = the clip's first frame): O(T).

    refiner: a ``refiner.Refiner`` applied to every pair's output (``refiner_steps`` = K, None = its default), or
    None for the coarse backbone output."""

    def __init__(self, model, cfg, refiner=None, refiner_steps: int | None = None, device: str = "cpu") -> None:
        from genie4d_core.compute.device import resolve_device
        from genie4d_core.semantic4d.encoders import FeatureCache, build_encoder

        self.device = resolve_device(device)
        self.model, self.cfg = model.eval().to(self.device), cfg
        self.feats = (FeatureCache(build_encoder(cfg.encoder).to(self.device)) if cfg.model.use_adapter else None)
        self.refiner_steps = refiner_steps
        self.refiner = refiner

    @property
    def refiner(self):
        """The refiner applied to every pair (its denoiser on this runner's device), or None."""
        return self._refiner

    @refiner.setter
    def refiner(self, ref) -> None:
        if ref is not None:
            ref.net.to(self.device)
        self._refiner = ref

    @classmethod
    def from_checkpoint(cls, path: str | Path, refiner: str | Path | None = None, no_refiner: bool = False,
                        refiner_steps: int | None = None, device: str = "cpu") -> ModelRunner:
        """Runner of a backbone checkpoint with the refiner ON when one is present: ``refiner`` None = the shipped
        ``checkpoints/refiner.pt`` if it exists and was trained on this backbone (else off); an explicit path must
        fit the backbone (ConfigError otherwise); ``no_refiner`` turns it off."""
        from genie4d_core.semantic4d.train import load_checkpoint

        model, mcfg, _ = load_checkpoint(path)
        ref = None if no_refiner else resolve_refiner(model, refiner)[0]
        return cls(model, mcfg, ref, refiner_steps, device)

    @torch.no_grad()
    def coarse(self, frames: SequenceFrames, clip: list[int]) -> tuple[list, float]:
        """(backbone PairOutputs of every (reference, j) pair of the clip, mean backbone seconds per frame); a
        SLAM-conditioned model reads the SLAM's inputs of the sequence (``frames.geometry``)."""
        from genie4d_core.semantic4d.train import SLAM_KEYS, slam_inputs

        ref = clip[0]
        outs = []
        busy = 0.0
        slam = self.cfg.model.slam_prior
        if slam and frames.geometry is None:
            raise ConfigError(f"a SLAM-conditioned model needs the SLAM geometry of sequence seed {frames.seed}")
        keys = ("img_i", "img_j", *(SLAM_KEYS if slam else ()))
        for j in clip:
            b = collate([frames.pair(ref, j)])
            b = {k: b[k].to(self.device) for k in keys}
            t0 = time.perf_counter()
            si = sj = None
            if self.feats is not None:
                si = self.feats.get((frames.seed, ref), b["img_i"][0])[None]
                sj = self.feats.get((frames.seed, j), b["img_j"][0])[None]
            outs.append(self.model(b["img_i"], b["img_j"], si, sj, **slam_inputs(b, self.cfg.model)))
            busy += time.perf_counter() - t0
        return outs, busy / len(clip)

    @torch.no_grad()
    def refine(self, outs: list, steps: int | None = None) -> tuple[list, float]:
        """(refined PairOutputs, mean refiner seconds per frame); the outputs unchanged without a refiner."""
        if self.refiner is None:
            return outs, 0.0
        k = self.refiner_steps if steps is None else steps
        t0 = time.perf_counter()
        res = [self.refiner.refine_outputs(o, steps=k) for o in outs]
        return res, (time.perf_counter() - t0) / max(len(outs), 1)

    @torch.no_grad()
    def predict(self, frames: SequenceFrames, clip: list[int]) -> ClipPrediction:
        outs, busy = self.coarse(frames, clip)
        outs, ref_s = self.refine(outs)
        return to_clip_prediction(outs, busy + ref_s, ref_s)


def to_clip_prediction(outs: list, latency_s: float, refiner_latency_s: float = 0.0) -> ClipPrediction:
    return ClipPrediction(np.stack([o.X_track[0].cpu().numpy() for o in outs]),
                          np.stack([o.X_recon[0].cpu().numpy() for o in outs]), latency_s, refiner_latency_s)


def resolve_refiner(backbone, refiner: str | Path | None = None):
    """(Refiner or None, note). refiner None: the shipped checkpoint when present AND trained on this backbone
    (``refiner.backbone_fingerprint``); otherwise None with the reason in the note. An explicit path that does not
    fit the backbone raises ConfigError."""
    from genie4d_core.semantic4d.refiner import DEFAULT_CHECKPOINT, load_refiner

    ref = load_refiner(refiner)
    if ref is None:
        return None, f"no refiner checkpoint at {DEFAULT_CHECKPOINT}"
    try:
        ref.check_backbone(backbone)
    except ConfigError as exc:
        if refiner is not None:
            raise
        return None, f"shipped refiner not used: {exc}"
    return ref, f"refiner {ref.path}"


def ground_truth_clip(frames: SequenceFrames, clip: list[int]) -> dict[str, np.ndarray]:
    """(T,3,H,W) track / recon ground truth, (T,H,W) valid of each frame j, (H,W) valid of the reference."""
    ps = [frames.pair(clip[0], j) for j in clip]
    return {"track": np.stack([p["X_track"].numpy() for p in ps]),
            "recon": np.stack([p["X_recon"].numpy() for p in ps]),
            "valid_j": np.stack([p["valid_j"].numpy() for p in ps]),
            "valid_ref": ps[0]["valid_i"].numpy()}


@dataclass(frozen=True)
class EvalConfig:
    """The held-out benchmark of ``evaluate_semantic4d``."""

    preset: str = "tum-dynamic"
    """Synthetic preset (dynamic scenes)."""
    seeds: tuple[int, ...] = (1000, 1001)
    """Held-out generator seeds (>= 1000, disjoint from training)."""
    duration_s: float = 5.0
    """Sequence length [s]; longer where the preset's frame rate needs it for the clips (:meth:`sequence_s`)."""
    resolution_scale: float = 0.25
    """Image scale (must match the checkpoints' training resolution)."""
    clip_len: int = 24
    """Frames per clip."""
    clips: tuple[tuple[int, int], ...] = ((0, 2), (40, 4), (100, 1))
    """(start frame, stride) of each evaluated clip per sequence."""
    query_step: int = 4
    """Query pixels on a grid with this step (valid in the reference frame)."""
    classical_slam: bool = True
    """With the classical rows: also ``classical_slam``, the KLT tracks lifted with the SLAM's own poses and depth
    (:mod:`~genie4d_core.semantic4d.slam_inputs`: the VIO and the dense BA run on each sequence first)."""
    slam_cache_dir: str | None = None
    """Where the SLAM geometry of each sequence is cached (None: computed every time)."""

    def sequence_s(self) -> float:
        """The evaluated sequences' length [s]: ``duration_s``, or as long as the last clip frame needs at the
        preset's frame rate (a 20 Hz preset needs 6.65 s for the default clips)."""
        from genie4d_core.synth.presets import get_preset

        last = max(start + (self.clip_len - 1) * stride for start, stride in self.clips)
        return max(self.duration_s, (last + 1) / get_preset(self.preset).frame_rate_hz)


def _std(ms: list[dict[str, float]]) -> dict[str, float]:
    """Sample standard deviation over scenes of every key, ignoring NaN (NaN with fewer than two values)."""
    out = {}
    for k in ms[0]:
        v = np.array([m[k] for m in ms], float)
        v = v[~np.isnan(v)]
        out[k] = float(v.std(ddof=1)) if v.size > 1 else float("nan")
    return out


def _merge(ms: list[dict[str, float]]) -> dict[str, float]:
    """Mean over clips of every key, ignoring NaN (a clip without dynamic tracks or without points in a depth bin);
    NaN where every clip is NaN."""
    out = {}
    for k in ms[0]:
        v = np.array([m[k] for m in ms], float)
        v = v[~np.isnan(v)]
        out[k] = float(v.mean()) if v.size else float("nan")
    return out


REFINER_STEPS = (1, 2, 5, 10)


FULL_BASE = "adapter_semloss"


def evaluate_semantic4d(checkpoints: dict[str, str | Path], cfg: EvalConfig | None = None,
                        with_classical: bool = True, *, no_refiner: bool = False,
                        refiner: str | Path | None = None, refiner_steps: tuple[int, ...] = REFINER_STEPS,
                        full_base: str = FULL_BASE, device: str = "cpu") -> dict:
    """Evaluate every variant checkpoint (``{"baseline": path, "adapter": path, "adapter_semloss": path}``, any
    subset) and the classical KLT baselines on the held-out clips. Returns
    ``{"variants": {name: M}, "per_scene": {name: {seed: M}}, "variants_std": {name: S}, "runtime": {...},
    "benchmark": {...}, "refiner": {...}}`` with M holding apd_0.1, apd_0.3, apd_0.5, apd_1, apd_mean, epe_m,
    apd_0.3_dynamic, epe_m_dynamic, chamfer_cm (model variants), ``coverage`` (``classical_slam``: the share of
    points the SLAM could lift), averaged over clips (``variants``: over every clip of every scene; ``per_scene``:
    over one scene's clips) and S the standard deviation of the per-scene values over the scenes; ``"steps"``
    holds each module's step paired per scene (:func:`module_steps`). ``device``: where the networks run (``cpu`` /
    ``cuda`` / ``auto``).

    Diffusion refiner (issue #8): unless ``no_refiner``, the refiner (``refiner`` path, None = the shipped one if it
    fits the ``full_base`` backbone) refines the ``full_base`` variant's backbone outputs (the same forward pass,
    not a second one) into the variant ``"full"`` at its default K, and ``result["refiner"]["curve"]`` holds the
    accuracy and the refiner's latency per frame at each K of ``refiner_steps``."""
    from genie4d_core.semantic4d.refiner import check_steps
    from genie4d_core.semantic4d.train import load_checkpoint

    cfg = cfg or EvalConfig()
    runners = {}
    params = {}
    for name, path in checkpoints.items():
        model, mcfg, _ = load_checkpoint(path)
        runners[name] = ModelRunner(model, mcfg, device=device)
        params[name] = model.parameter_counts()
    ref, note = (None, "disabled (no_refiner)") if no_refiner else (None, f"no {full_base} variant to refine")
    if not no_refiner and full_base in runners:
        ref, note = resolve_refiner(runners[full_base].model, refiner)
        runners[full_base].refiner = ref
    ks = sorted({check_steps(k) for k in refiner_steps} | ({ref.cfg.sample_steps} if ref is not None else set()))
    classical = (["classical", *(["classical_slam"] if cfg.classical_slam else []),
                  *(["classical_model_depth"] if full_base in runners else [])] if with_classical else [])
    per: dict[str, list[dict]] = {n: [] for n in [*classical, *runners]}
    scene_of: dict[str, list[int]] = {}  # the seed of every entry of per[name]

    def add(name: str, m: dict[str, float]) -> None:
        per[name].append(m)
        scene_of.setdefault(name, []).append(seed)

    lat: dict[str, list[float]] = {n: [] for n in runners}
    curve: dict[int, list[dict]] = {k: [] for k in ks} if ref is not None else {}
    curve_lat: dict[int, list[float]] = {k: [] for k in curve}
    if ref is not None:
        per["full"], lat["full"], params["full"] = [], [], dict(params[full_base], refiner=ref.parameter_count())
    base_lat: list[float] = []

    def metrics(pr: ClipPrediction, gt: dict, uv: np.ndarray, g: np.ndarray) -> dict[str, float]:
        m = apd_metrics(sample_at(pr.track, uv), g, depth_m=g[0, :, 2])
        ch = recon_chamfer(pr.recon, gt["recon"], gt["valid_j"])
        m["chamfer_cm"] = 100.0 * ch["chamfer_m"]
        m["chamfer_accuracy_cm"] = 100.0 * ch["accuracy_m"]
        m["chamfer_completion_cm"] = 100.0 * ch["completion_m"]
        return m

    needs_slam = (with_classical and cfg.classical_slam) or any(r.cfg.model.slam_prior for r in runners.values())
    for seed in cfg.seeds:
        geometry = None
        if needs_slam:
            from genie4d_core.semantic4d.slam_inputs import slam_geometry

            geometry = slam_geometry(cfg.preset, seed, cfg.sequence_s(), cfg.slam_cache_dir)
        frames = SequenceFrames(cfg.preset, seed, cfg.sequence_s(), cfg.resolution_scale, geometry=geometry)
        for start, stride in cfg.clips:
            clip = clip_frames(frames.n_frames, start, stride, cfg.clip_len)
            gt = ground_truth_clip(frames, clip)
            uv = query_pixels(gt["valid_ref"], cfg.query_step)
            g = sample_at(gt["track"], uv)
            px = klt_pixel_tracks(frames, clip, uv) if with_classical else None
            if with_classical:
                add("classical", apd_metrics(klt_tracks(frames, clip, uv, pixel_tracks=px), g, depth_m=g[0, :, 2]))
            if with_classical and cfg.classical_slam:
                tracks, coverage = klt_tracks_slam(frames, clip, uv, geometry, pixel_tracks=px)
                add("classical_slam", {**apd_metrics(tracks, g, depth_m=g[0, :, 2]), "coverage": 100.0 * coverage})
            model_recon = None  # the full model's reconstruction head (refined when the refiner is used)
            for name, r in runners.items():
                outs, busy = r.coarse(frames, clip)
                pr = to_clip_prediction(outs, busy)
                add(name, metrics(pr, gt, uv, g))
                lat[name].append(busy)
                if name == full_base:
                    model_recon = pr.recon
                if name != full_base or r.refiner is None:
                    continue
                base_lat.append(busy)
                for k in ks:
                    refined, ref_s = r.refine(outs, steps=k)
                    pr = to_clip_prediction(refined, busy + ref_s, ref_s)
                    m = metrics(pr, gt, uv, g)
                    curve[k].append(m)
                    curve_lat[k].append(ref_s)
                    if k == ref.cfg.sample_steps:
                        add("full", m)
                        lat["full"].append(busy + ref_s)
                        model_recon = pr.recon
            if with_classical and model_recon is not None:
                add("classical_model_depth", apd_metrics(klt_tracks(frames, clip, uv, recon=model_recon,
                                                                    pixel_tracks=px), g, depth_m=g[0, :, 2]))
    variants = {n: _merge(ms) for n, ms in per.items() if ms}
    per_scene = {n: {str(sd): _merge([m for m, s_ in zip(ms, scene_of[n], strict=True) if s_ == sd])
                     for sd in cfg.seeds} for n, ms in per.items() if ms}
    variants_std = {n: _std(list(sc.values())) for n, sc in per_scene.items()}
    steps = module_steps(per_scene)
    runtime = {n: {"ms_per_frame": 1000.0 * float(np.mean(v)), "parameters": params[n]} for n, v in lat.items() if v}
    refiner_info: dict = {"used": ref is not None, "note": note}
    if ref is not None:
        backbone_ms = 1000.0 * float(np.mean(base_lat))
        pts = []
        for k in ks:
            mk = _merge(curve[k])
            ms = 1000.0 * float(np.mean(curve_lat[k]))
            pts.append({"K": k, "refiner_ms_per_frame": ms, "ratio_to_backbone": ms / backbone_ms,
                        **{f: mk[f] for f in ("chamfer_cm", "chamfer_accuracy_cm", "chamfer_completion_cm",
                                              "apd_0.1", "apd_0.3", "apd_0.5", "apd_mean", "epe_m",
                                              "apd_0.3_dynamic")}})
        K0 = ref.cfg.sample_steps
        runtime["full"]["refiner_ms_per_frame"] = next(p["refiner_ms_per_frame"] for p in pts if p["K"] == K0)
        w, f = variants[full_base], variants["full"]
        refiner_info.update({
            "checkpoint": str(ref.path), "base_variant": full_base, "default_steps": K0,
            "eta": ref.cfg.eta, "parameters": ref.parameter_count(), "backbone_ms_per_frame": backbone_ms,
            "curve": pts,
            "chamfer_cm": {"w/o Diffusion": w["chamfer_cm"], "Full": f["chamfer_cm"],
                           "change_percent": 100.0 * (f["chamfer_cm"] / w["chamfer_cm"] - 1.0)},
            "apd_0.3": {"w/o Diffusion": w["apd_0.3"], "Full": f["apd_0.3"]},
            "apd_mean": {"w/o Diffusion": w["apd_mean"], "Full": f["apd_mean"]}})
    bench = {"preset": cfg.preset, "seeds": list(cfg.seeds), "duration_s": cfg.sequence_s(),
             "clips": [list(c) for c in cfg.clips],
             "clip_len": cfg.clip_len, "query_step": cfg.query_step, "resolution_scale": cfg.resolution_scale,
             "alignment": "Sim(3) Umeyama over all T*N", "apd_unit": "percent",
             "classical": "KLT (OpenCV pyramidal LK, chained) lifted with ground-truth depth and poses",
             "classical_slam": "the same KLT tracks lifted with the SLAM's own geometry: the VIO's keyframe poses "
                               "and the dense BA's depth (the node's mapping profile), landmark depth where nothing "
                               "denser exists; coverage = percent of points lifted",
             "classical_model_depth": f"the same KLT tracks lifted with the reconstruction head of "
                                      f"{'full' if ref is not None else full_base} (the model's depth and camera "
                                      f"motion)",
             "depth_breakdown": "static query tracks binned by their ground-truth depth in the reference frame"}
    result = {"variants": variants, "per_scene": per_scene, "variants_std": variants_std, "steps": steps,
              "runtime": runtime, "refiner": refiner_info, "benchmark": bench}
    result["depth_breakdown"] = depth_breakdown(result)
    return result


MODULE_STEPS = (("baseline", "adapter"), ("adapter", "adapter_semloss"), ("adapter_semloss", "full"),
                ("adapter_semloss", "slam"))
"""(without, with) pairs of the ablation: the adapter, the semantic loss, the refiner, the SLAM conditioning."""
STEP_METRICS = ("apd_0.1", "apd_0.3", "apd_0.3_dynamic", "chamfer_cm")


def module_steps(per_scene: dict[str, dict[str, dict[str, float]]]) -> dict[str, dict]:
    """Each module's step paired per scene (:data:`MODULE_STEPS` whose two variants were evaluated):
    ``{"<without>-><with>": {metric: {"per_scene": {seed: with - without}, "mean": m, "std": s, "better": n}}}``,
    ``better`` the number of scenes where the step helps (lower Chamfer, higher APD); NaN-free scenes only."""
    out: dict[str, dict] = {}
    for a, b in MODULE_STEPS:
        if a not in per_scene or b not in per_scene:
            continue
        entry = {}
        for k in STEP_METRICS:
            d = {sd: per_scene[b][sd][k] - per_scene[a][sd][k] for sd in per_scene[a]
                 if k in per_scene[a][sd] and k in per_scene[b][sd]}
            v = np.array([x for x in d.values() if np.isfinite(x)])
            if not v.size:
                continue
            entry[k] = {"per_scene": d, "mean": float(v.mean()),
                        "std": float(v.std(ddof=1)) if v.size > 1 else float("nan"),
                        "better": int(np.sum(v < 0 if k == "chamfer_cm" else v > 0)), "scenes": int(v.size)}
        out[f"{a}->{b}"] = entry
    return out


def write_json(result: dict, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(result, indent=1))
    return p


CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"


VARIANT_ROWS = (("classical", "classical: KLT + ground-truth depth and poses"),
                ("classical_slam", "classical: KLT + the SLAM's poses and dense-BA depth"),
                ("classical_model_depth", "classical: KLT + the model's depth (reconstruction head)"),
                ("baseline", "baseline (St4RTrack-style pairwise, no adapter)"),
                ("adapter", "+ Semantic Injection Adapter (EfficientNet-Lite0 features)"),
                ("adapter_semloss", "+ semantic-consistency loss"),
                ("full", "+ Diffusion refine (Full)"),
                ("slam", "+ SLAM depth priors and poses as inputs"))
CHECKPOINT_VARIANTS = ("baseline", "adapter", "adapter_semloss", "slam")
"""Variants with their own backbone checkpoint (``full`` = adapter_semloss + ``checkpoints/refiner.pt``)."""


def shipped_checkpoints(directory: str | Path = CHECKPOINT_DIR) -> dict[str, Path]:
    """The variant checkpoints present in ``directory`` (``<variant>.pt``); absent variants are left out."""
    d = Path(directory)
    return {v: d / f"{v}.pt" for v in CHECKPOINT_VARIANTS if (d / f"{v}.pt").is_file()}


@torch.no_grad()
def measure_scaling(model_cfg=None, lengths: tuple[int, ...] = (24, 96, 384),
                    global_lengths: tuple[int, ...] = (24, 96), hw: tuple[int, int] = (120, 160),
                    max_pairs: int | None = None) -> dict:
    """Per-frame latency [ms] vs clip length T: pairwise inference (every frame j paired with the reference: O(T))
    against a global-attention variant (one self-attention block over the tokens of ALL T frames after the shared
    encoder: O(T^2) attention). Random images; ``max_pairs`` caps the pairwise frames timed per T (None = all T).
    Lengths for the global variant are kept small: at T = 384 (115 k tokens) one block takes minutes on a CPU."""
    from genie4d_core.semantic4d.model import ModelConfig, PairwiseModel, SelfBlock

    cfg = model_cfg or ModelConfig(use_adapter=False)
    model = PairwiseModel(cfg).eval()
    H, W = hw
    ref = torch.rand(1, 3, H, W)
    out: dict = {"pairwise_ms_per_frame": {}, "global_ms_per_frame": {}, "image_hw": [H, W],
                 "tokens_per_frame": (H // cfg.patch_size) * (W // cfg.patch_size)}
    model(ref, ref)  # warm-up
    for T in lengths:
        n = T if max_pairs is None else min(T, max_pairs)
        t0 = time.perf_counter()
        for _ in range(n):
            model(ref, torch.rand(1, 3, H, W))
        out["pairwise_ms_per_frame"][str(T)] = 1000.0 * (time.perf_counter() - t0) / n
    blk = SelfBlock(cfg.dim, cfg.heads, cfg.mlp_ratio).eval()
    for T in global_lengths:
        t0 = time.perf_counter()
        toks = torch.cat([model.encode_frame(torch.rand(1, 3, H, W))[0] for _ in range(T)], dim=1)
        blk(toks)
        out["global_ms_per_frame"][str(T)] = 1000.0 * (time.perf_counter() - t0) / T
    return out
