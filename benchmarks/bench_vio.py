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

from genie4d_core.geometry.so3 import quat_wxyz_to_xyzw
from genie4d_core.slam.evaluate import evaluate_odometry
from genie4d_core.synth import generate
from genie4d_core.types import ImageFrame, ImuSample, PoseSample


def run_sequence(seed: int, duration_s: float, out_dir: Path) -> dict:
    t0 = time.time()
    seq = generate(preset="euroc", seed=seed, duration_s=duration_s)
    samples = [s for s in seq.iter_samples(["imu", "cam0"])
               if isinstance(s, ImuSample) or (isinstance(s, ImageFrame) and s.sensor == "cam0")]
    render_s = time.time() - t0
    gt = [PoseSample(g.t_ns, g.p_world_m, quat_wxyz_to_xyzw(g.quat_world_body_wxyz)) for g in seq.states()]
    res = evaluate_odometry(lambda: samples, seq.camera, seq.imu_noise, gt, duration_s,
                            out_png=out_dir / f"vio_euroc_seed{seed}.png",
                            title=f"VIO synthetic euroc seed {seed} ({duration_s:.0f} s)")
    return {"seed": seed, "duration_s": duration_s, "render_s": render_s, **res}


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
