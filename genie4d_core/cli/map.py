"""``genie4d map --source PATH_OR_PRESET --out DIR``: build a Gaussian-splatting map from a sequence.

Runs the VIO (``genie4d_core.slam.vio``) for metric keyframe poses, the dense BA for per-keyframe depth + confidence
(or the recording's depth stream with ``--depth sensor``), and the incremental Gaussian mapper; writes ``map.ply``
(standard 3DGS layout), renders of held-out (non-keyframe) frames at their VIO pose beside the real image
(``renders/*.png``) and ``map.json`` with ``psnr_db`` (and ``psnr_exposure_aligned_db``: after the least-squares
gain + bias of each render, since a map cannot know a held-out frame's auto-exposure), ``depth_abs_rel`` (mean
|d − d*| / d* of the render's alpha-blended expected depth over the pixels with ground truth and alpha > 0.5, the
ground truth taken under each render pixel's centre (``genie4d_core.geometry.resample.resize_nearest``); null
without ground-truth depth; ``depth_abs_rel_median`` the same for the median depth — the camera z at which the
transmittance falls below 0.5, one surface even at a silhouette), ``num_gaussians``, ``seconds_per_keyframe`` and
the keyframe interval; with ``--depth dense_ba`` and a ground-truth depth stream also ``dense_ba_depth_abs_rel``
(per keyframe the median |d − d*| / d* over the pixels the BA returned, averaged over keyframes) and
``dense_ba_depth_coverage`` (share of ground-truth pixels it returned); beside them, with ground-truth depth,
``vio_landmark_depth_abs_rel`` (the same median for the VIO's sparse landmarks in view of each keyframe) and
``vio_landmarks_per_keyframe``. With instance labels (synthetic presets) ``psnr_static_db`` and
``depth_abs_rel_static`` (``depth_abs_rel_median_static``) score only the pixels on no moving object
(a static map cannot show those). ``--refine N`` runs N extra steps over all keyframes after the sequence (learning
rates falling to ``--refine-final-lr`` times their values); ``before_refine`` then holds the scores of the on-line
map and ``refine_seconds`` the extra time (not in ``seconds_per_keyframe``). With the per-keyframe exposure
(``--exposure``, the default) a held-out frame is rendered at the exposure interpolated in time between the keyframes
around it (``GaussianMapper.exposure_at``; its own image is not used) and ``psnr_neutral_exposure_db`` scores the
render at the neutral exposure the colours are learnt in. With ``--transient`` (the default) the Gaussians seeded in
front of what the map already holds fade in time around their keyframe (``MapperConfig.transient_front``), a
held-out frame is rendered at its time, and ``map.ply`` holds the static Gaussians (``num_transient_gaussians``
counts the others). The dense BA's flow is computed at full resolution by
default (``--ba-flow-downscale``) and sampled on its 1/8 depth grid. ``--profile realtime`` picks the settings whose
on-line part keeps up with the keyframe rate on a 2-core CPU (``PROFILES``).
Distorted (radtan) cameras are undistorted to a pinhole with the same K first.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from genie4d_core.config.mapping_profiles import MAPPING_PROFILES

PRESETS = ("euroc", "tum-dynamic", "phone")
SEED_VISIBILITY = ("render", "points")
"""``--seed-visibility`` choices (``genie4d_core.slam.gaussians.mapper.SEED_VISIBILITY``; not imported here so that
``--help`` does not load torch)."""
DIS_PRESETS = {"ultrafast": 0, "fast": 1, "medium": 2}
"""``--ba-dis-preset`` names -> ``cv2.DISOPTICAL_FLOW_PRESET_*`` values."""
PROFILE_OPTIONS = {"ba_flow_downscale": ("dense_ba", "flow_downscale"), "ba_iters": ("dense_ba", "iterations"),
                   "iters": ("mapper", "iters_per_keyframe"), "seed_visibility": ("mapper", "seed_visibility"),
                   "ba_dis_refine_iters": ("dense_ba", "dis_refine_iters"),
                   "ba_dis_grad_iters": ("dense_ba", "dis_grad_iters"),
                   "ba_covis_flow_downscale": ("dense_ba", "covis_flow_downscale")}
"""Option of ``genie4d map`` -> the (group, field) of :data:`genie4d_core.slam.mapping.MAPPING_PROFILES` it takes
when left unset."""
PROFILES: dict[str, dict] = {name: {opt: values[group][key] for opt, (group, key) in PROFILE_OPTIONS.items()}
                             for name, values in MAPPING_PROFILES.items()}
"""``--profile``: values of the options left unset, from the core presets (:data:`MAPPING_PROFILES`)."""
DEFAULT_FLOW_DOWNSCALE = PROFILES["quality"]["ba_flow_downscale"]
SETTINGS_OUTSIDE_PROFILES = ("ba_frame_gap", "ba_covisibility", "ba_dis_preset", "ba_dis_patch_stride",
                             "ba_flow_guided", "ba_min_views", "ba_edge_rel")
"""Dense-BA options with one default for both profiles, recorded in ``map.json``'s ``settings`` beside theirs."""


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--source", required=True, help="a recording genie4d reads, or a synthetic preset name")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of a synthetic preset")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of a synthetic preset")
    parser.add_argument("--depth", choices=("dense_ba", "sensor", "landmarks"), default="dense_ba",
                        help="depth used to seed / supervise the map (sensor: the recording's depth stream; "
                             "landmarks: the VIO's landmarks projected into each keyframe)")
    parser.add_argument("--node-settings", action="store_true",
                        help="map as the vigs_slam node does on-line with its default map.* settings (depth, "
                             "resolution, steps, keyframe stride, landmark minimum, landmark fallback; no final "
                             "refinement): the figures of the node's own map; other mapping options are ignored")
    parser.add_argument("--downscale", type=int, default=4, help="mapping resolution = image / downscale")
    parser.add_argument("--profile", choices=tuple(PROFILES), default="quality",
                        help="defaults of --ba-flow-downscale, --ba-iters, --iters, --seed-visibility, "
                             "--ba-dis-refine-iters, --ba-dis-grad-iters and --ba-covis-flow-downscale (quality: the "
                             "best map; realtime: the on-line part keeps up with the keyframe rate on a 2-core CPU); "
                             "an option given explicitly wins")
    parser.add_argument("--iters", type=int, default=None,
                        help="mapper optimisation steps per keyframe (on-line; the final --refine does the fitting; "
                             "quality 1, realtime 0)")
    parser.add_argument("--keyframe-stride", type=int, default=1,
                        help="map every N-th VIO keyframe (dense BA and mapper; 1 = all): a longer mapping-keyframe "
                             "interval for the same per-keyframe cost")
    parser.add_argument("--ba-window", type=int, default=6, help="dense-BA keyframe window (at least 2)")
    parser.add_argument("--ba-iters", type=int, default=None,
                        help="dense-BA Gauss-Newton iterations per keyframe (quality 3, realtime 1)")
    parser.add_argument("--ba-downscale", type=int, default=8, help="dense-BA depth grid = image / this")
    parser.add_argument("--ba-flow-downscale", type=int, default=None,
                        help="dense-BA optical flow at image / this (finer flow: more accurate, slower BA; "
                             "quality 1, realtime 1)")
    parser.add_argument("--ba-covis-flow-downscale", type=int, default=None,
                        help="the dense BA's flow from the older to the newer keyframe of a co-visibility pair "
                             "(more than --ba-frame-gap apart) at image / this (quality: --ba-flow-downscale, "
                             "realtime 2)")
    parser.add_argument("--ba-dis-preset", choices=tuple(DIS_PRESETS), default="medium",
                        help="OpenCV DIS optical-flow preset of the dense BA (fast: ~4x cheaper a call)")
    parser.add_argument("--ba-dis-refine-iters", type=int, default=None,
                        help="DIS variational-refinement iterations per scale (most of a call's time; quality: the "
                             "preset's, realtime 0)")
    parser.add_argument("--ba-dis-patch-stride", type=int, default=None,
                        help="DIS patch stride (the preset's: 3 for medium; 4 is ~30 %% cheaper a call)")
    parser.add_argument("--ba-dis-grad-iters", type=int, default=None,
                        help="DIS gradient-descent iterations per patch (quality: the preset's, 25 for medium; "
                             "realtime 12)")
    parser.add_argument("--ba-flow-guided", action=argparse.BooleanOptionalAction, default=True,
                        help="start each dense-BA DIS flow from the flow the current depth and poses predict (on by "
                             "default; --no-ba-flow-guided: from zero)")
    parser.add_argument("--ba-frame-gap", type=int, default=2,
                        help="dense-BA edges between all keyframes this close in keyframe order")
    parser.add_argument("--ba-covisibility", action=argparse.BooleanOptionalAction, default=True,
                        help="dense-BA edges also between farther keyframes that see each other (co-visibility "
                             "graph; on by default; off saves DIS calls, but the map's depth was worse)")
    parser.add_argument("--ba-min-views", type=int, default=2,
                        help="dense-BA multi-view consistency: other keyframes a depth pixel must agree with")
    parser.add_argument("--ba-edge-rel", type=float, default=0.0,
                        help="dense-BA depth-discontinuity filter: drop depth pixels next to a relative depth jump "
                             "above this (0 = off)")
    parser.add_argument("--exposure", action=argparse.BooleanOptionalAction, default=True,
                        help="learn a per-keyframe affine exposure (gain, bias) with the map (MonoGS-style; on by "
                             "default, --no-exposure: off); "
                             "held-out frames are then rendered at the exposure interpolated in time between the "
                             "keyframes around them (psnr_neutral_exposure_db: without it)")
    parser.add_argument("--fill-depth-px", type=int, default=0,
                        help="fill depth holes within this many mapping pixels of a measured depth (nearest value, "
                             "low confidence; 0 = off)")
    parser.add_argument("--seed-visibility", choices=SEED_VISIBILITY, default=None,
                        help="how the mapper finds the pixels its map already covers before seeding a keyframe "
                             "(points: a z-buffer of the Gaussian centres, ~20x cheaper than a render; quality "
                             "render, realtime points)")
    parser.add_argument("--transient", action=argparse.BooleanOptionalAction, default=True,
                        help="Gaussians seeded in front of what the map holds (moving objects, depth outliers) fade "
                             "in time around their keyframe's time, with a learnt temporal extent (on by default; "
                             "--no-transient: a static map); held-out frames are rendered at their time; map.ply "
                             "holds the static Gaussians only")
    parser.add_argument("--refine", type=int, default=1200,
                        help="extra steps over all keyframes at the end (0 = the on-line map only)")
    parser.add_argument("--refine-final-lr", type=float, default=0.1,
                        help="the refinement's learning rates fall log-linearly to this fraction (0 < x <= 1)")
    parser.add_argument("--eval-downscale", type=int, default=0,
                        help="score held-out frames at image / this (0 = the mapping resolution); set it to compare "
                             "runs mapped at different resolutions")
    parser.add_argument("--holdout-every", type=int, default=20, help="evaluate every N-th non-keyframe frame")
    parser.add_argument("--max-keyframes", type=int, default=0, help="stop after this many keyframes (0 = all)")
    parser.set_defaults(func=run_map)


def apply_profile(args: argparse.Namespace) -> argparse.Namespace:
    """Fill the options left unset (None) from ``PROFILES[args.profile]``; explicit values are kept."""
    for key, value in PROFILES[getattr(args, "profile", "quality")].items():
        if getattr(args, key, None) is None:
            setattr(args, key, value)
    return args


class IdleTime:
    """The node's idle time, replayed off-line: the mapping process runs background steps
    (:meth:`KeyframeMapping.background`) from the end of one keyframe's work until the next keyframe arrives, so
    before each keyframe the steps get what is left of the sensor-time interval since the previous one after that
    one's own mapping time (the mapping process has a core of its own); after the last, one mean interval."""

    def __init__(self, mapping) -> None:
        self.mapping = mapping
        self._t_prev_ns: int | None = None
        self._t_first_ns: int | None = None
        self._busy_s = 0.0
        self._t_start = 0.0
        self._count = 0

    def before(self, t_ns: int) -> None:
        if self._t_prev_ns is not None:
            self.mapping.background((t_ns - self._t_prev_ns) * 1e-9 - self._busy_s)
        self._t_start = time.perf_counter()

    def after(self, t_ns: int) -> None:
        self._busy_s = time.perf_counter() - self._t_start
        self._t_first_ns = t_ns if self._t_first_ns is None else self._t_first_ns
        self._t_prev_ns = t_ns
        self._count += 1

    def end(self) -> None:
        if self._count > 1:
            interval_s = (self._t_prev_ns - self._t_first_ns) * 1e-9 / (self._count - 1)
            self.mapping.background(interval_s - self._busy_s)


def build_map(samples, camera, imu_noise, args, image_sensor: str = "cam0") -> dict:
    """Run VIO → dense BA → mapper over ``samples`` (an iterable of ImuSample / ImageFrame)."""
    import cv2

    apply_profile(args)

    from genie4d_core.blas import single_threaded_blas
    from genie4d_core.errors import Genie4DError
    from genie4d_core.geometry.resample import resize_nearest
    from genie4d_core.slam.dense_ba import DenseBAConfig
    from genie4d_core.slam.gaussians import MapperConfig, psnr
    from genie4d_core.slam.gaussians.mapper import to_rgb_float
    from genie4d_core.slam.mapping import KeyframeMapping, MappingConfig
    from genie4d_core.slam.vio import VioPipeline
    from genie4d_core.types import ImageFrame, ImuSample

    vio = VioPipeline(camera, imu_noise)
    ba_cfg = DenseBAConfig(window=args.ba_window, iterations=args.ba_iters, downscale=args.ba_downscale,
                           flow_downscale=args.ba_flow_downscale, dis_preset=DIS_PRESETS[args.ba_dis_preset],
                           dis_refine_iters=args.ba_dis_refine_iters, frame_gap=args.ba_frame_gap,
                           dis_patch_stride=args.ba_dis_patch_stride, dis_grad_iters=args.ba_dis_grad_iters,
                           flow_guided=args.ba_flow_guided, covis_flow_downscale=args.ba_covis_flow_downscale,
                           min_overlap=DenseBAConfig.min_overlap if args.ba_covisibility else math.inf,
                           consistency_min_views=args.ba_min_views, edge_rel=args.ba_edge_rel)
    mapper_cfg = MapperConfig(downscale=args.downscale, iters_per_keyframe=args.iters, exposure=args.exposure,
                              refine_final_lr_scale=args.refine_final_lr, fill_depth_px=args.fill_depth_px,
                              seed_visibility=args.seed_visibility, transient_front=args.transient)
    mapping_cfg = MappingConfig(depth=args.depth, dense_ba=ba_cfg, mapper=mapper_cfg)
    min_landmarks = 0
    if getattr(args, "node_settings", False):  # the node's own map: one definition, genie4d_core.config.MapSettings
        from genie4d_core.config import MapSettings
        from genie4d_core.slam.mapping import online_mapping_config

        ms = MapSettings()
        mapping_cfg = online_mapping_config(ms)
        args.depth, args.keyframe_stride, args.refine = ms.depth, ms.keyframe_stride, 0
        args.exposure, min_landmarks = mapping_cfg.mapper.exposure, ms.min_landmarks
        import torch

        torch.set_num_threads(ms.threads)  # the mapping process's threads (torch and the dense BA's OpenCV)
        cv2.setNumThreads(ms.threads)
    mapping = KeyframeMapping(camera, mapping_cfg)
    idle = IdleTime(mapping) if mapping_cfg.background_iters_per_keyframe else None
    pin, undistort, mapper = mapping.camera, mapping.undistort, mapping.mapper
    T_bc = np.asarray(camera.T_body_cam, float)
    depth_by_t: dict[int, np.ndarray] = {}
    waiting_depth: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    holdout: list[tuple[int, np.ndarray, np.ndarray]] = []
    n_kf = n_frames = n_map_kf = skipped_few_landmarks = 0
    first_t = last_t = None
    count = 0

    ba_rel: list[float] = []
    static_by_t: dict[int, np.ndarray] = {}  # held-out frame -> pixels on no moving object (instance id 0)
    lm_by_t: dict[int, np.ndarray] = {}
    ba_cov: list[float] = []

    def gt_depth(t_ns, size=None):
        """The recording's depth at ``t_ns``, undistorted, resized (nearest) to size = (w, h); None if it has none."""
        if t_ns not in depth_by_t:
            return None
        d = undistort(depth_by_t[t_ns], nearest=True)
        return d if size is None else resize_nearest(d, size)

    def score_ba_depth(t_ns, depth):
        """Median AbsRel and coverage of one dense-BA depth map against the ground-truth depth (when there is one)."""
        gd = gt_depth(t_ns, (depth.shape[1], depth.shape[0]))
        if gd is None:
            return
        ok = (depth > 0) & (gd > 0)
        ba_cov.append(float(ok.sum() / max(1, (gd > 0).sum())))
        if ok.any():
            ba_rel.append(float(np.median(np.abs(depth[ok] - gd[ok]) / gd[ok])))

    def mapped(done) -> None:
        for kf in done:
            if kf.source == "dense_ba":
                score_ba_depth(kf.t_ns, kf.depth_m)
            if kf.error:
                print(f"keyframe {kf.t_ns} skipped: {kf.error}", file=sys.stderr)

    # The on-line part with one BLAS thread: OpenBLAS threads left spinning after a product take the cores from
    # OpenCV's DIS and slow the mapper (genie4d_core.blas; on-line time 0.302 -> 0.275 s per keyframe).
    with single_threaded_blas():
        for s in samples:
            if isinstance(s, ImuSample):
                vio.add_imu(s)
                continue
            if not isinstance(s, ImageFrame):
                continue
            if s.sensor == "instances":
                if holdout and holdout[-1][0] == s.t_ns:  # only the held-out frames' masks are kept
                    static_by_t[s.t_ns] = undistort(s.image, nearest=True) == 0
                continue
            if s.sensor == "depth":
                depth_by_t[s.t_ns] = s.image
                if s.t_ns in waiting_depth:  # a keyframe whose depth image comes after it in the stream
                    img_k, T_k = waiting_depth.pop(s.t_ns)
                    mapped(mapping.add_keyframe(s.t_ns, img_k, T_k, undistort(s.image, nearest=True)))
                continue
            if s.sensor != image_sensor:
                continue
            out = vio.add_image(ImageFrame(s.t_ns, s.image, s.encoding, "cam0", s.frame_id))
            n_frames += 1
            if out is None or out.T_world_body is None:
                continue
            first_t = first_t if first_t is not None else s.t_ns
            last_t = s.t_ns
            T_wc = out.T_world_body @ T_bc
            img = undistort(s.image)
            if not out.is_keyframe:
                count += 1
                if count % args.holdout_every == 0:
                    holdout.append((s.t_ns, img, T_wc))
                continue
            n_kf += 1
            lm_w = vio.estimator.landmarks_world
            T_cw = np.linalg.inv(T_wc)
            p_c = lm_w @ T_cw[:3, :3].T + T_cw[:3, 3] if len(lm_w) else np.zeros((0, 3))
            if len(p_c):  # the VIO's own sparse depth at this keyframe, scored against ground truth at the end
                lm_by_t[s.t_ns] = p_c[p_c[:, 2] > 0.05]
            if (n_kf - 1) % args.keyframe_stride:
                continue  # not a mapping keyframe (--keyframe-stride)
            if int(np.sum(p_c[:, 2] > 0.1)) < min_landmarks:
                skipped_few_landmarks += 1  # as the node does (map.min_landmarks)
                continue
            n_map_kf += 1
            if idle is not None:  # the node's idle time before this keyframe arrives: background steps
                idle.before(s.t_ns)
            if args.depth == "sensor":
                d = depth_by_t.get(s.t_ns)
                if d is None:
                    waiting_depth[s.t_ns] = (img, T_wc)  # fed when the depth image with this stamp arrives
                else:
                    mapped(mapping.add_keyframe(s.t_ns, img, T_wc, undistort(d, nearest=True)))
            else:
                mapped(mapping.add_keyframe(s.t_ns, img, T_wc, landmarks_cam_m=p_c))
            if idle is not None:
                idle.after(s.t_ns)
            if args.max_keyframes and n_kf >= args.max_keyframes:
                break
        mapped(mapping.finish())
        if idle is not None:
            idle.end()
    if args.depth == "sensor" and waiting_depth and not mapper.keyframes:
        raise Genie4DError("--depth sensor: the recording has no 'depth' stream at the keyframe stamps")
    if len(mapper.model) == 0:
        raise Genie4DError("no keyframe could be mapped (VIO never tracked, or every depth map was empty)")
    # Held-out evaluation at the VIO pose of each non-keyframe frame, at the mapping or the --eval-downscale resolution.
    ev_w, ev_h = mapper.width, mapper.height
    ev_K = None
    if args.eval_downscale:
        ev_w, ev_h = max(8, round(pin.width / args.eval_downscale)), max(8, round(pin.height / args.eval_downscale))
        ev_K = pin.scaled_K(ev_w, ev_h)

    def evaluate_holdout() -> dict:
        psnrs, psnrs_exp, psnrs_static, rels, rels_static, renders = [], [], [], [], [], []
        rels_med, rels_med_static = [], []  # the median depth's
        psnrs_neutral: list[float] = []
        for t_ns, img, T_wc in holdout:
            r = mapper.render(T_wc, ev_w, ev_h, ev_K, t_ns=t_ns, median_depth=True)
            tgt = cv2.resize(to_rgb_float(img), (ev_w, ev_h), interpolation=cv2.INTER_AREA)
            if args.exposure:  # the colours are learnt at a neutral exposure: also score that render
                psnrs_neutral.append(psnr(r.color.clamp(0, 1).numpy(), tgt))
            pred = mapper.expose(r.color, t_ns).clamp(0, 1).numpy()
            psnrs.append(psnr(pred, tgt))
            # The map cannot know a held-out frame's auto-exposure: also score after the best gain + bias (2 numbers).
            A = np.c_[pred.ravel(), np.ones(pred.size)]
            gain, bias = np.linalg.lstsq(A, tgt.ravel(), rcond=None)[0]
            psnrs_exp.append(psnr(np.clip(pred * gain + bias, 0, 1), tgt))
            st = None
            if t_ns in static_by_t:  # a static map cannot show the moving objects: also score the rest
                st = resize_nearest(static_by_t[t_ns], (ev_w, ev_h))
                if st.any():
                    psnrs_static.append(psnr(pred, tgt, st))
            gd = gt_depth(t_ns, (ev_w, ev_h))
            if gd is not None:
                ok = (gd > 0) & (r.alpha.numpy() > 0.5)  # alpha > 0.5: the median depth is defined
                for d_m, out_all, out_static in ((r.depth, rels, rels_static),
                                                 (r.depth_median, rels_med, rels_med_static)):
                    rel = np.abs(d_m.numpy() - gd) / np.where(gd > 0, gd, 1.0)
                    if ok.any():
                        out_all.append(float(np.mean(rel[ok])))
                    if st is not None and (ok & st).any():
                        out_static.append(float(np.mean(rel[ok & st])))
            renders.append((t_ns, pred, tgt))
        mean = lambda v: float(np.mean(v)) if v else None  # noqa: E731
        return {"psnr_db": mean(psnrs), "psnr_exposure_aligned_db": mean(psnrs_exp),
                "psnr_neutral_exposure_db": mean(psnrs_neutral),
                "psnr_static_db": mean(psnrs_static), "depth_abs_rel": mean(rels),
                "depth_abs_rel_static": mean(rels_static), "depth_abs_rel_median": mean(rels_med),
                "depth_abs_rel_median_static": mean(rels_med_static), "renders": renders}

    before = evaluate_holdout() if args.refine else None
    t0 = time.perf_counter()
    mapper.refine(args.refine)
    t_refine = time.perf_counter() - t0
    scores = evaluate_holdout()
    lm_rel, lm_count = [], []
    Kp = pin.K
    for t_ns, p_c in lm_by_t.items():
        gd = gt_depth(t_ns)
        if gd is None:
            continue
        u = np.rint(Kp[0, 0] * p_c[:, 0] / p_c[:, 2] + Kp[0, 2]).astype(int)
        v = np.rint(Kp[1, 1] * p_c[:, 1] / p_c[:, 2] + Kp[1, 2]).astype(int)
        ok = (u >= 0) & (u < gd.shape[1]) & (v >= 0) & (v < gd.shape[0])
        g = gd[v[ok], u[ok]]
        z = p_c[ok, 2][g > 0]
        g = g[g > 0]
        if len(g):
            lm_rel.append(float(np.median(np.abs(z - g) / g)))
            lm_count.append(len(g))
    duration = (last_t - first_t) * 1e-9 if first_t is not None else 0.0
    return {"mapper": mapper, **scores,
            "before_refine": None if before is None else {k: v for k, v in before.items() if k != "renders"},
            "dense_ba_depth_abs_rel": float(np.mean(ba_rel)) if ba_rel else None,
            "dense_ba_depth_coverage": float(np.mean(ba_cov)) if ba_cov else None,
            "vio_landmark_depth_abs_rel": float(np.mean(lm_rel)) if lm_rel else None,
            "vio_landmarks_per_keyframe": float(np.mean(lm_count)) if lm_count else None,
            "num_gaussians": len(mapper.model),
            "num_transient_gaussians": mapper.num_transient,
            "keyframes": n_kf, "map_keyframes": n_map_kf, "keyframe_stride": args.keyframe_stride,
            "keyframes_mapped": len(mapper.keyframes), "keyframes_rejected": mapping.rejected,
            "frames": n_frames, "holdout_frames": len(holdout),
            "seconds_per_keyframe": (mapping.seconds_dense_ba + mapping.seconds_mapper) / max(1, n_map_kf),
            "seconds_per_keyframe_dense_ba": mapping.seconds_dense_ba / max(1, n_map_kf),
            "seconds_per_keyframe_mapper": mapping.seconds_mapper / max(1, len(mapper.keyframes)),
            "background_steps_per_keyframe": mapping.background_steps / max(1, n_map_kf),
            "seconds_per_keyframe_background": mapping.seconds_background / max(1, n_map_kf),
            "keyframe_interval_s": duration / max(1, n_map_kf), "refine_steps": args.refine, "refine_seconds": t_refine,
            "map_resolution": [mapper.width, mapper.height], "eval_resolution": [ev_w, ev_h],
            "depth_source": args.depth, "node_settings": bool(getattr(args, "node_settings", False)),
            "keyframes_skipped_few_landmarks": skipped_few_landmarks}


def run_map(args: argparse.Namespace) -> int:
    import cv2

    from genie4d_core.errors import ConfigError
    from genie4d_core.slam.gaussians import write_ply
    from genie4d_core.types import ImageFrame, ImuNoise, ImuSample

    apply_profile(args)
    if args.eval_downscale < 0:
        raise ConfigError(f"--eval-downscale must be >= 0 (0 = the mapping resolution), got {args.eval_downscale}")
    if args.refine < 0 or not 0.0 < args.refine_final_lr <= 1.0:
        raise ConfigError(f"--refine must be >= 0 and --refine-final-lr in (0, 1] (got {args.refine}, "
                          f"{args.refine_final_lr})")
    if args.fill_depth_px < 0:
        raise ConfigError(f"--fill-depth-px must be >= 0 (0 = off), got {args.fill_depth_px}")
    if args.keyframe_stride < 1:
        raise ConfigError(f"--keyframe-stride must be >= 1 (1 = every VIO keyframe), got {args.keyframe_stride}")
    if args.ba_window < 2 or args.ba_iters < 0 or args.ba_downscale < 1 or args.ba_flow_downscale < 1:
        raise ConfigError(f"--ba-window must be >= 2, --ba-iters >= 0, --ba-downscale and --ba-flow-downscale >= 1 "
                          f"(got {args.ba_window}, {args.ba_iters}, {args.ba_downscale}, {args.ba_flow_downscale})")
    if any(v is not None and v < 1 for v in (args.ba_dis_patch_stride, args.ba_dis_grad_iters,
                                             args.ba_covis_flow_downscale)):
        raise ConfigError(f"--ba-dis-patch-stride, --ba-dis-grad-iters and --ba-covis-flow-downscale must be >= 1 "
                          f"(got {args.ba_dis_patch_stride}, {args.ba_dis_grad_iters}, "
                          f"{args.ba_covis_flow_downscale})")
    if not args.ba_edge_rel >= 0:  # also refuses NaN
        raise ConfigError(f"--ba-edge-rel must be >= 0 (0 = off), got {args.ba_edge_rel}")
    if args.iters < 0 or (args.ba_dis_refine_iters is not None and args.ba_dis_refine_iters < 0) or \
            args.ba_min_views < 1 or args.ba_frame_gap < 1:
        raise ConfigError(f"--iters and --ba-dis-refine-iters must be >= 0, --ba-min-views and --ba-frame-gap >= 1 "
                          f"(got {args.iters}, {args.ba_dis_refine_iters}, {args.ba_min_views}, {args.ba_frame_gap})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.source in PRESETS:
        from genie4d_core.synth import generate

        seq = generate(args.source, args.seed, args.duration)
        camera, noise, sensor = seq.camera, seq.imu_noise, seq.preset.image_sensor
        samples = seq.iter_samples(["imu", sensor, "depth", "instances"])
    else:
        from genie4d_core.io import open_source

        path = Path(args.source)
        src = open_source(path)
        camera, noise, sensor = src.cameras.get("cam0"), src.imu_noise, "cam0"
        if camera is None:
            raise ConfigError(f"{path} has no camera calibration for cam0")
        samples = (x for x in src if isinstance(x, ImuSample | ImageFrame))
    t0 = time.perf_counter()
    res = build_map(samples, camera, noise or ImuNoise(), args, image_sensor=sensor)
    wall = time.perf_counter() - t0
    write_ply(res.pop("mapper").static_model(), out / "map.ply")
    (out / "renders").mkdir(exist_ok=True)
    for t_ns, pred, tgt in res.pop("renders"):
        both = (np.concatenate([tgt, pred], 1) * 255).astype(np.uint8)
        cv2.imwrite(str(out / "renders" / f"{t_ns}.png"), cv2.cvtColor(both, cv2.COLOR_RGB2BGR))
    res.update({"source": args.source, "wall_s": wall, "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                "dense_ba": {"window": args.ba_window, "iterations": args.ba_iters, "downscale": args.ba_downscale,
                             "flow_downscale": args.ba_flow_downscale},
                "profile": args.profile, "transient": args.transient,
                "settings": {k: getattr(args, k) for k in (*PROFILES[args.profile], *SETTINGS_OUTSIDE_PROFILES)},
                "command": "genie4d map " + " ".join(sys.argv[2:])})
    if args.node_settings:  # the options above were not used: record what was
        from genie4d_core.config import MapSettings

        res["settings"] = dataclasses.asdict(MapSettings())
        res.pop("dense_ba")
    (out / "map.json").write_text(json.dumps(res, indent=2))
    fmt = lambda x, s: "-" if x is None else format(x, s)  # noqa: E731
    print(f"map: {res['num_gaussians']} Gaussians from {res['keyframes_mapped']}/{res['keyframes']} keyframes; "
          f"held-out PSNR {fmt(res['psnr_db'], '.2f')} dB (static pixels {fmt(res['psnr_static_db'], '.2f')}), "
          f"depth AbsRel {fmt(res['depth_abs_rel'], '.3f')}"
          + (f" (before {args.refine} refinement steps: {fmt(res['before_refine']['psnr_db'], '.2f')} dB, "
             f"{res['refine_seconds']:.0f} s)" if res["before_refine"] else "") + "; "
          f"{res['seconds_per_keyframe']:.2f} s/keyframe vs interval {res['keyframe_interval_s']:.2f} s -> {out}")
    return 0
