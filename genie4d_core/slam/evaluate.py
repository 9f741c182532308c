"""One evaluation of the odometry on one recording: the VIO, IMU-only dead reckoning and vision-only monocular VO
on the same samples, scored against the ground truth (ATE SE(3)/Sim(3), Sim(3) scale, RPE per metre, real-time
factor). Used by ``genie4d eval vio`` and ``benchmarks/bench_vio.py``.

Ground truth may be the body (IMU) pose (EuRoC, genie4d synthetic) or the camera pose (TUM's ``kinect``): the
estimates are expressed in the same frame before scoring (``T_world_cam = T_world_body @ T_body_cam``).
"""
from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from genie4d_core.config.loop_closure import LoopClosureConfig
from genie4d_core.eval.errors import EvalError
from genie4d_core.eval.plot import plot_trajectories
from genie4d_core.eval.trajectory import associate, ate, rpe
from genie4d_core.geometry import make_T, matrix_to_quat_xyzw, quat_xyzw_to_matrix
from genie4d_core.io.groundtruth import write_tum_trajectory
from genie4d_core.slam.baselines import MonoVo, imu_dead_reckoning
from genie4d_core.slam.loop.closure import LoopCloser
from genie4d_core.slam.vio import VioConfig, VioPipeline, outputs_to_pose_samples
from genie4d_core.types import CameraModel, ImageFrame, ImuNoise, ImuSample, PoseSample

FALSE_LOOP_M = 0.3
"""A loop whose relative pose is farther than this from the ground truth's is false [m]."""
FALSE_LOOP_DEG = 5.0
"""... or turned by more than this [deg]."""
CAMERA_GT_FRAMES = ("kinect", "camera", "camera_optical_frame", "cam0", "openni_rgb_optical_frame")


def to_camera_frame(poses: list[PoseSample], T_body_cam: np.ndarray) -> list[PoseSample]:
    """T_world_body poses -> T_world_cam poses."""
    out = []
    for p in poses:
        T = make_T(quat_xyzw_to_matrix(p.quat_xyzw), p.p_parent_m) @ T_body_cam
        out.append(PoseSample(p.t_ns, T[:3, 3], matrix_to_quat_xyzw(T[:3, :3]), p.parent_frame, "camera"))
    return out


def score(est: list[PoseSample], gt: list[PoseSample], wall_s: float, duration_s: float, metric: bool) -> dict:
    """Metrics of one estimate; ``metric`` says whether SE(3) alignment is meaningful (scale known)."""
    base = {"poses": len(est), "realtime_factor": duration_s / wall_s if wall_s > 0 else None}
    try:
        se3, sim3 = ate(est, gt, "se3"), ate(est, gt, "sim3")
    except EvalError as exc:
        return {**base, "ate_rmse_se3_m": None, "ate_rmse_sim3_m": None, "sim3_scale": None,
                "rpe_trans_m_per_m": None, "first_pose_error_m": None, "max_jump_m": None, "error": str(exc)}
    try:
        rpe_m = rpe(est, gt, delta=1.0, unit="m", alignment="none" if metric else "sim3").trans_m_per_m
    except EvalError:  # path shorter than 1 m
        rpe_m = None
    aligned = se3 if metric else sim3
    # The largest pose jump: the biggest disagreement between the estimate's and the truth's displacement from one
    # pose to the next (a re-initialisation or a diverging update shows up here, not in the RMSE).
    d_est = np.diff(aligned.p_est_aligned_m, axis=0)
    d_ref = np.diff(aligned.p_ref_m, axis=0)
    max_jump = float(np.linalg.norm(d_est - d_ref, axis=1).max()) if len(d_est) else 0.0
    return {**base, "ate_rmse_se3_m": se3.rmse_m, "ate_rmse_sim3_m": sim3.rmse_m, "sim3_scale": sim3.scale,
            "rpe_trans_m_per_m": rpe_m, "first_pose_error_m": float(aligned.errors_m[0]), "max_jump_m": max_jump,
            "_ate": aligned}


def _pose_T(p: PoseSample) -> np.ndarray:
    return make_T(quat_xyzw_to_matrix(p.quat_xyzw), p.p_parent_m)


def _pose_sample(T: np.ndarray, t_ns: int, parent: str, child: str) -> PoseSample:
    return PoseSample(t_ns, T[:3, 3].copy(), matrix_to_quat_xyzw(T[:3, :3]), parent, child)


def false_loops(events: list, gt_body: list[PoseSample], max_m: float = FALSE_LOOP_M,
                max_deg: float = FALSE_LOOP_DEG) -> int:
    """Accepted loops whose measured relative pose (``T_match_query``) disagrees with the ground truth's by more
    than ``max_m`` or ``max_deg``."""
    if not events:
        return 0
    t = np.array([p.t_ns for p in gt_body], np.int64)

    def at(t_ns: int) -> np.ndarray:
        return _pose_T(gt_body[int(np.argmin(np.abs(t - t_ns)))])

    bad = 0
    for e in events:
        T_true = np.linalg.inv(at(e.match_t_ns)) @ at(e.t_ns)
        D = np.linalg.inv(T_true) @ e.T_match_query
        ang = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
        bad += int(np.linalg.norm(D[:3, 3]) > max_m or ang > max_deg)
    return bad


def _live_map_poses(odom: list[PoseSample], closer: LoopCloser) -> list[PoseSample]:
    """Each odometry pose moved by the ``T_map_odom`` the loop closer had at that time (what a live consumer got)."""
    stamps = np.array([t for t, _ in closer.causal], np.int64)
    out = []
    for p in odom:
        i = int(np.searchsorted(stamps, p.t_ns, side="right")) - 1
        M = closer.causal[i][1] if i >= 0 else np.eye(4)
        out.append(_pose_sample(M @ _pose_T(p), p.t_ns, "map", p.child_frame))
    return out


def _errors_under(est: list[PoseSample], gt: list[PoseSample], R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Position errors [m] of ``est`` moved by a given rigid alignment (``R @ p + t``) against the ground-truth pose
    associated with each (nearest stamp, within 20 ms)."""
    if not est or not gt:
        return np.zeros(0)
    i, j = associate([p.t_ns for p in est], [g.t_ns for g in gt], max_diff_ns=20_000_000)
    pe = np.array([est[k].p_parent_m for k in i], float).reshape(-1, 3)
    pg = np.array([gt[k].p_parent_m for k in j], float).reshape(-1, 3)
    return np.linalg.norm(pe @ np.asarray(R, float).T + np.asarray(t, float) - pg, axis=1)


def _stats(e: np.ndarray) -> dict | None:
    if not len(e):
        return None
    return {"median": float(np.median(e)), "p95": float(np.percentile(e, 95)), "max": float(e.max()), "poses": len(e)}


def _blackout_report(closer: LoopCloser, live: list[PoseSample], gt: list[PoseSample], t_first: int, end_ns: int,
                     blackout_s: tuple[float, float], dropped: int) -> dict:
    joins = [j for j in closer.joins if j.t_ns >= end_ns]
    before = [p for p in live if p.t_ns < t_first + round(blackout_s[0] * 1e9)]
    after = [p for p in live if p.t_ns >= (joins[0].t_ns if joins else end_ns)]
    err = None
    if len(before) >= 3:
        try:
            a = ate(before, gt, "se3")
            err = _stats(_errors_under(after, gt, np.asarray(a.R_ref_est), np.asarray(a.t_ref_est_m)))
        except EvalError:
            err = None
    return {"start_s": blackout_s[0], "length_s": blackout_s[1], "images_dropped": dropped,
            "segments_after": closer.segments - 1, "rejoined": bool(joins),
            "rejoined_after_s": (joins[0].t_ns - end_ns) * 1e-9 if joins else None,
            "frames": closer.frames, "error_after_m": err,
            "error_after_from": "the re-join" if joins else "the images' return"}


def _localisation_report(closer: LoopCloser, live: list[PoseSample], gt: list[PoseSample], t_start: int,
                         meta: dict | None, folder: Path) -> dict:
    joins = [j for j in closer.joins if j.into_frame == 0]
    align = (meta or {}).get("groundtruth_alignment")
    err = None
    if joins and align:
        after = [p for p in live if p.t_ns >= joins[0].t_ns]
        err = _stats(_errors_under(after, gt, np.asarray(align["R_gt_map"], float),
                                   np.asarray(align["t_gt_map_m"], float)))
    return {"map": str(folder), "map_keyframes": closer.report()["map_keyframes"], "localised": bool(joins),
            "localised_after_s": (joins[0].t_ns - t_start) * 1e-9 if joins else None, "error_m": err,
            "error_alignment": "the map's groundtruth_alignment" if align else None}


def evaluate_odometry(samples: Callable[[], Iterable[ImuSample | ImageFrame]], camera: CameraModel,
                      imu_noise: ImuNoise, gt: list[PoseSample], duration_s: float, out_png: Path | None = None,
                      title: str = "", config: VioConfig | None = None, baselines: bool = True,
                      out_trajectories: Path | None = None, loop_closure: LoopClosureConfig | None = None,
                      blackout_s: tuple[float, float] | None = None, save_map: Path | None = None,
                      load_map: Path | None = None) -> dict:
    """Run the VIO (and the baselines) over ``samples()`` (called once per method, so a bag streams each time).

    Returns a JSON-ready dict: ``vio``, ``imu_only``, ``mono_vo`` metrics (see :func:`score`) plus frames,
    keyframes, lost_segments, optimiser_failures and ``first_metric_pose_s`` (from the first image to the first
    published metric pose); writes a trajectory-vs-ground-truth PNG when ``out_png`` is given, and with
    ``out_trajectories`` (a folder) the scored estimate ``vio_estimate_tum.txt`` and the ground truth it was scored
    against ``vio_groundtruth_tum.txt`` (TUM format, both in the frame named by ``estimate_frame``: the body, or the
    camera when the ground truth is a camera's), so evo or any other tool can rescore it.

    With ``loop_closure`` (a :class:`LoopClosureConfig`) a :class:`LoopCloser` takes every keyframe; the scored
    trajectory is then the optimised one (each pose moved by its keyframe's final ``T_map_odom``), the odometry's
    figures move to ``ate_rmse_se3_m_odometry``/``ate_rmse_sim3_m_odometry``, and ``loop_closures``,
    ``false_loops`` (relative pose off the ground truth's by > 0.3 m or 5 deg), ``loop_ms_per_keyframe`` and the
    loops join ``vio``; its estimate file is the optimised trajectory, ``vio_odometry_tum.txt`` the odometry. The
    real-time factor counts the odometry alone.

    ``blackout_s`` (start, length) after the first sample: the camera's images in that window are dropped (the IMU
    goes on; the VIO bridges a short pause, a longer one ends its segment). ``vio.blackout`` gives the images dropped
    and the segments after the first (``segments_after``); with loop closure also when a lost segment re-joined
    the map (``rejoined_after_s``, from the images' return), ``frames`` at the end (1: one frame) and the error of
    the poses published live after the blackout (``error_after_m``: each pose moved by the ``T_map_odom`` known at
    that time, under the alignment of the poses before the blackout). ``save_map`` (a folder, with loop closure):
    the place map of the run, with the SE(3) alignment of its map frame to the ground truth's world
    (``groundtruth_alignment``).
    ``load_map``: localise in such a map; ``vio.localisation`` says when (``localised_after_s``) and how well: the
    live poses under the map's stored alignment, no new alignment (``error_m``)."""
    if len(gt) < 3:
        raise EvalError("the recording has no ground truth (at least 3 poses are needed to score the odometry)")
    camera_gt = gt[0].child_frame in CAMERA_GT_FRAMES
    T_body_cam = np.asarray(camera.T_body_cam, float)
    express = (lambda poses: to_camera_frame(poses, T_body_cam)) if camera_gt else (lambda poses: poses)

    vio = VioPipeline(camera, imu_noise, config or VioConfig())
    if (save_map is not None or load_map is not None) and loop_closure is None:
        raise EvalError("saving or loading a place map needs loop closure")
    closer = LoopCloser(camera, loop_closure) if loop_closure is not None else None
    map_meta = None
    if load_map is not None:
        from genie4d_core.slam.loop.place_map import read_place_map

        map_meta = read_place_map(load_map).meta
        closer.load_map(load_map)
    outs, imu = [], []
    t_first, dropped = None, 0
    t0 = time.perf_counter()
    for s in samples():
        t_first = s.t_ns if t_first is None else t_first
        if isinstance(s, ImuSample):
            vio.add_imu(s)
            if baselines:
                imu.append(s)
        elif s.sensor == "cam0":
            if blackout_s is not None and 0.0 <= (s.t_ns - t_first) * 1e-9 - blackout_s[0] < blackout_s[1]:
                dropped += 1
                continue
            out = vio.add_image(s)
            if out is not None:
                outs.append(out)
                if closer is not None and out.is_keyframe and out.T_world_body is not None:
                    lm_px, lm_world, lm_ids = vio.keyframe_landmarks()
                    closer.add_keyframe(out.t_ns, s.image, out.T_world_body, lm_px, lm_world,
                                        track_px=vio.last_features.px if vio.last_features is not None else None,
                                        segment=out.segment, lm_ids=lm_ids, window=vio.window_estimate())
    # The odometry's own time (loop closure runs beside it, off the odometry path, in the node).
    wall = time.perf_counter() - t0 - (closer.stats.seconds_total if closer is not None else 0.0)
    est = express(outputs_to_pose_samples(outs))
    odometry_est = est
    rep = vio.report()
    m = score(est, gt, wall, duration_s, metric=True)
    loop = None
    if closer is not None:
        # The optimised trajectory: every pose moved by the correction of its keyframe after the last optimisation.
        odom = outputs_to_pose_samples(outs)
        corr = closer.map_from_odom_at(np.array([p.t_ns for p in odom], np.int64))
        est = express([_pose_sample(C @ _pose_T(p), p.t_ns, "map", p.child_frame)
                       for p, C in zip(odom, corr, strict=True)])
        T_cam_body = np.linalg.inv(T_body_cam)
        gt_body = gt if not camera_gt else [_pose_sample(_pose_T(p) @ T_cam_body, p.t_ns, p.parent_frame, "body")
                                            for p in gt]
        lr = closer.report()
        loop = {"ate_rmse_se3_m_odometry": m.get("ate_rmse_se3_m"),
                "ate_rmse_sim3_m_odometry": m.get("ate_rmse_sim3_m"),
                "loop_closures": lr["loop_closures"],
                "false_loops": false_loops([e for e in closer.events if e.match >= lr["map_keyframes"]], gt_body),
                "loop_ms_per_keyframe": lr["ms_per_keyframe"], "loop_report": lr,
                "loops": [{"t_s": (e.t_ns - outs[0].t_ns) * 1e-9, "match_t_s": (e.match_t_ns - outs[0].t_ns) * 1e-9,
                           "inliers": e.inliers, "correction_m": e.correction_m, "correction_deg": e.correction_deg}
                          for e in closer.events]}
        m = score(est, gt, wall, duration_s, metric=True)
        live = express(_live_map_poses(odom, closer))
        if blackout_s is not None:
            end_ns = t_first + round((blackout_s[0] + blackout_s[1]) * 1e9)
            loop["blackout"] = _blackout_report(closer, live, gt, t_first, end_ns, blackout_s, dropped)
        if load_map is not None:
            loop["localisation"] = _localisation_report(closer, live, gt, outs[0].t_ns if outs else 0, map_meta,
                                                        load_map)
        if save_map is not None:  # with the map frame's alignment to the ground truth when the run could be scored
            a = m.get("_ate")
            meta = {"source": title}
            if a is not None:
                meta["groundtruth_alignment"] = {"R_gt_map": np.asarray(a.R_ref_est).tolist(),
                                                 "t_gt_map_m": np.asarray(a.t_ref_est_m).tolist(),
                                                 "ate_rmse_se3_m": a.rmse_m}
            n = closer.save_map(save_map, meta)
            loop["saved_map"] = {"folder": str(save_map), "keyframes": n, "aligned": a is not None}
    elif blackout_s is not None:
        loop = {"blackout": {"start_s": blackout_s[0], "length_s": blackout_s[1], "images_dropped": dropped,
                             "segments_after": rep["counts"].get("lost_segments", 0)}}
    counts = rep["counts"]
    first = next((o for o in outs if o.T_world_body is not None), None)
    result = {"vio": {**{k: v for k, v in m.items() if not k.startswith("_")},
                      "frames": counts.get("frames", 0), "tracked_frames": counts.get("tracked_frames", 0),
                      "keyframes": rep["estimator"].get("keyframes", 0),
                      "lost_segments": counts.get("lost_segments", 0),
                      "optimiser_failures": rep["estimator"].get("optimiser_failures", 0),
                      "smoother_restarts": rep["estimator"].get("smoother_restarts", 0),
                      "first_metric_pose_s": (first.t_ns - outs[0].t_ns) * 1e-9 if first is not None else None,
                      "segments": rep["segments"], "counts": counts, **(loop or {})},
              "camera_frame_ground_truth": camera_gt, "estimate_frame": "camera" if camera_gt else "body"}
    if out_trajectories is not None:
        out_trajectories = Path(out_trajectories)
        write_tum_trajectory(out_trajectories / "vio_estimate_tum.txt", est)
        if closer is not None:  # the scored estimate is the optimised one; the odometry beside it
            write_tum_trajectory(out_trajectories / "vio_odometry_tum.txt", odometry_est)
            result["odometry_tum"] = str(out_trajectories / "vio_odometry_tum.txt")
        write_tum_trajectory(out_trajectories / "vio_groundtruth_tum.txt", gt)
        result["estimate_tum"] = str(out_trajectories / "vio_estimate_tum.txt")
        result["groundtruth_tum"] = str(out_trajectories / "vio_groundtruth_tum.txt")
    if baselines:
        if first is not None:
            t0 = time.perf_counter()
            dr = imu_dead_reckoning(imu, first.t_ns, first.T_world_body, first.v_world_mps, first.accel_bias_mps2,
                                    first.gyro_bias_radps, [o.t_ns for o in outs if o.t_ns >= first.t_ns], imu_noise)
            md = score(express(dr), gt, time.perf_counter() - t0, duration_s, metric=True)
            result["imu_only"] = {k: v for k, v in md.items() if not k.startswith("_")}
        vo = MonoVo(camera)
        t0 = time.perf_counter()
        for s in samples():
            if isinstance(s, ImageFrame) and s.sensor == "cam0":
                vo.add_image(s)
        mv = score(express(vo.poses), gt, time.perf_counter() - t0, duration_s, metric=False)
        result["mono_vo"] = {**{k: v for k, v in mv.items() if not k.startswith("_")}, "lost_segments": vo.segments}
    if out_png is not None and "_ate" in m:
        plot_trajectories(out_png, gt, m["_ate"], title=title)
        result["plot"] = str(out_png)
    return result
