"""VIO benchmark on synthetic EuRoC-preset sequences: VIO vs IMU-only dead reckoning vs monocular VO.

    .venv/bin/python benchmarks/bench_vio.py --seeds 0 1 2 --duration 60 --out benchmarks/results/vio

Prints and saves ``vio.json`` (per sequence and median: ate_rmse_se3_m, ate_rmse_sim3_m, sim3_scale,
rpe_trans_m_per_m, realtime_factor, frames, keyframes, lost_segments) and one trajectory PNG per sequence.
Rendering is done before timing: realtime_factor = sequence duration / wall time of the method alone.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from genie4d_core.eval.plot import plot_trajectories
from genie4d_core.eval.trajectory import ate, rpe
from genie4d_core.geometry.so3 import quat_wxyz_to_xyzw
from genie4d_core.slam.baselines import MonoVo, imu_dead_reckoning
from genie4d_core.slam.vio import VioConfig, VioPipeline, outputs_to_pose_samples
from genie4d_core.synth import generate
from genie4d_core.types import ImageFrame, ImuSample, PoseSample


def _metrics(est: list[PoseSample], gt: list[PoseSample], wall_s: float, duration_s: float, metric: bool) -> dict:
    if len(est) < 3:
        return {"ate_rmse_se3_m": None, "ate_rmse_sim3_m": None, "sim3_scale": None, "rpe_trans_m_per_m": None,
                "realtime_factor": duration_s / wall_s, "poses": len(est)}
    se3 = ate(est, gt, "se3")
    sim3 = ate(est, gt, "sim3")
    try:
        r = rpe(est, gt, delta=1.0, unit="m", alignment="none" if metric else "sim3")
        rpe_m = None if r.trans_m_per_m is None else float(r.trans_m_per_m)
    except ValueError:  # too short a path for 1 m pairs (the eval errors are ValueErrors)
        rpe_m = None
    return {"ate_rmse_se3_m": se3.rmse_m, "ate_rmse_sim3_m": sim3.rmse_m, "sim3_scale": sim3.scale,
            "rpe_trans_m_per_m": rpe_m, "realtime_factor": duration_s / wall_s, "poses": len(est),
            "_ate": se3 if metric else sim3}


def run_sequence(seed: int, duration_s: float, out_dir: Path) -> dict:
    t0 = time.time()
    seq = generate(preset="euroc", seed=seed, duration_s=duration_s)
    samples = [s for s in seq.iter_samples()
               if isinstance(s, ImuSample) or (isinstance(s, ImageFrame) and s.sensor == "cam0")]
    render_s = time.time() - t0
    gt = [PoseSample(g.t_ns, g.p_world_m, quat_wxyz_to_xyzw(g.quat_world_body_wxyz)) for g in seq.states()]

    vio = VioPipeline(seq.camera, seq.imu_noise, VioConfig())
    outs = []
    t0 = time.time()
    for s in samples:
        if isinstance(s, ImuSample):
            vio.add_imu(s)
        else:
            outs.append(vio.add_image(s))
    vio_wall = time.time() - t0
    est = outputs_to_pose_samples(outs)
    rep = vio.report()
    res = {"seed": seed, "duration_s": duration_s, "render_s": render_s}
    m = _metrics(est, gt, vio_wall, duration_s, metric=True)
    res["vio"] = {**{k: v for k, v in m.items() if not k.startswith("_")}, "frames": rep["counts"].get("frames", 0),
                  "keyframes": rep["estimator"]["keyframes"], "lost_segments": rep["counts"].get("lost_segments", 0),
                  "tracked_frames": rep["counts"].get("tracked_frames", 0), "segments": rep["segments"]}

    # IMU-only from the VIO's first tracked state.
    first = next(o for o in outs if o.T_world_body is not None)
    imu = [s for s in samples if isinstance(s, ImuSample)]
    t0 = time.time()
    dr = imu_dead_reckoning(imu, first.t_ns, first.T_world_body, first.v_world_mps, first.accel_bias_mps2,
                            first.gyro_bias_radps, [o.t_ns for o in outs if o.t_ns >= first.t_ns], seq.imu_noise)
    md = _metrics(dr, gt, time.time() - t0, duration_s, metric=True)
    res["imu_only"] = {k: v for k, v in md.items() if not k.startswith("_")}

    vo = MonoVo(seq.camera)
    t0 = time.time()
    for s in samples:
        if isinstance(s, ImageFrame):
            vo.add_image(s)
    mv = _metrics(vo.poses, gt, time.time() - t0, duration_s, metric=False)
    res["mono_vo"] = {**{k: v for k, v in mv.items() if not k.startswith("_")}, "lost_segments": vo.segments}

    if "_ate" in m:
        plot_trajectories(out_dir / f"vio_euroc_seed{seed}.png", gt, m["_ate"],
                          title=f"VIO synthetic euroc seed {seed} ({duration_s:.0f} s)")
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/vio"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for seed in args.seeds:
        r = run_sequence(seed, args.duration, args.out)
        results.append(r)
        v, d, o = r["vio"], r["imu_only"], r["mono_vo"]
        print(f"seed {seed}: VIO ATE se3 {v['ate_rmse_se3_m']:.4f} m, sim3 {v['ate_rmse_sim3_m']:.4f} m, "
              f"scale {v['sim3_scale']:.4f}, rpe {v['rpe_trans_m_per_m']}, rt x{v['realtime_factor']:.2f}, "
              f"frames {v['frames']}, kf {v['keyframes']}, lost {v['lost_segments']} | IMU-only ATE se3 "
              f"{d['ate_rmse_se3_m']:.3f} m | mono VO ATE sim3 {o['ate_rmse_sim3_m']} m (scale-free)", flush=True)

    def med(method: str, key: str) -> float | None:
        vals = [r[method][key] for r in results if r[method].get(key) is not None]
        return float(np.median(vals)) if vals else None

    summary = {m: {k: med(m, k) for k in ("ate_rmse_se3_m", "ate_rmse_sim3_m", "sim3_scale", "rpe_trans_m_per_m",
                                           "realtime_factor")} for m in ("vio", "imu_only", "mono_vo")}
    out = {"sequences": results, "median": summary,
           "targets": {"ate_rmse_se3_m": 0.03, "sim3_scale_error": 0.02, "realtime_factor": 3.0}}
    (args.out / "vio.json").write_text(json.dumps(out, indent=2, default=str))
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
