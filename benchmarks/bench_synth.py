"""Synthesis speed of ``genie4d_core.synth`` in frames/s, broken down into render / distortion+realism / IMU.

    .venv/bin/python benchmarks/bench_synth.py [--preset euroc] [--frames 60] [--out out/bench_synth]

Prints a table and saves ``bench_synth.json`` and ``bench_synth.png`` (matplotlib when installed, else an OpenCV
drawing). Stages per frame: ``raycast`` (primitives -> depth / ids / surface coords), ``shade`` (textures, light,
sky), ``labels`` (id lookups), ``realism`` (motion blur, exposure, noise, quantisation), ``imu`` (IMU synthesis for the
frame's share of samples + ImuSample objects). Distortion with the default ``rays`` method costs nothing per frame
(the per-pixel ray table is built once: ``ray_table_build_ms``); the ``remap`` method is timed separately.
``end_to_end`` is ``iter_samples()`` over the whole sequence with every stream (after the one-off setup: scene,
textures, ray table, reported as ``setup_seconds_once_per_sequence``). Not a test: nothing is asserted.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import cv2
import numpy as np

from genie4d_core.synth import generate
from genie4d_core.synth.camera import camera_rays
from genie4d_core.synth.export import write_frame_npz
from genie4d_core.synth.realism import apply_realism
from genie4d_core.synth.render import Renderer, cast_rays, transform_quads


def _ms(samples: list[float]) -> float:
    return 1e3 * float(np.median(samples))


def bench(preset: str, frames: int, seed: int, out: Path) -> dict:
    fps_cam = 20.0 if preset == "euroc" else 30.0
    seq = generate(preset, seed, frames / fps_cam)
    cam = seq.camera
    t = time.perf_counter()
    camera_rays(cam)
    ray_build_ms = 1e3 * (time.perf_counter() - t)
    r = seq.renderer
    t_ns = seq.frame_times_ns()
    stages: dict[str, list[float]] = {k: [] for k in ("raycast", "shade", "labels", "realism", "gt_frame_write")}
    for k in range(-2, len(t_ns)):  # two warm-up frames
        kk = max(k, 0)
        ts = float(seq.t_s(int(t_ns[kk])))
        T_wc = seq.T_world_cam(int(t_ns[kk]))[0]
        t0 = time.perf_counter()
        quads = r.scene.quads_at(ts)
        T_cw = np.linalg.inv(T_wc)
        gb = cast_rays(transform_quads(quads, T_cw), r.rays, r.near_m)
        t1 = time.perf_counter()
        img = r.shade(gb, quads, T_wc[:3, :3])
        t2 = time.perf_counter()
        p1 = gb.prim_id + 1
        labels = np.concatenate([[0], quads.class_id]).astype(np.uint8).take(p1)
        inst = np.concatenate([[0], quads.instance_id]).astype(np.uint16).take(p1)
        t3 = time.perf_counter()
        out_r = r.render(ts, T_wc, with_image=False)
        t4 = time.perf_counter()
        motion = seq._motion_px(ts, out_r)
        apply_realism(img, frame_index=kk, t_s=ts, motion_px=motion, options=seq.realism)
        t5 = time.perf_counter()
        write_frame_npz(out / "frames_tmp", int(t_ns[kk]), gb.depth_m, labels, inst)
        t6 = time.perf_counter()
        if k >= 0:
            for name, dt in (("raycast", t1 - t0), ("shade", t2 - t1), ("labels", t3 - t2), ("realism", t5 - t4),
                             ("gt_frame_write", t6 - t5)):
                stages[name].append(dt)
    for p in (out / "frames_tmp").glob("*.npz"):
        p.unlink()
    (out / "frames_tmp").rmdir()

    # IMU: synthesis of the whole sequence + ImuSample objects, divided by the number of frames.
    t0 = time.perf_counter()
    seq._imu = None
    imu = seq.imu()
    n_imu = sum(1 for _ in imu.samples())
    imu_ms = 1e3 * (time.perf_counter() - t0) / len(t_ns)

    # Remap distortion for comparison (renders a wider pinhole canvas, then cv2.remap).
    remap = {}
    if cam.distortion_model == "radtan":
        rr = Renderer(seq.scene, cam, mono=seq.mono, distortion_method="remap", near_m=seq.preset.near_m)
        ts_r, ts_m = [], []
        for k in range(-1, min(len(t_ns), 30)):
            kk = max(k, 0)
            ts = float(seq.t_s(int(t_ns[kk])))
            T_wc = seq.T_world_cam(int(t_ns[kk]))[0]
            t0 = time.perf_counter()
            quads = rr.scene.quads_at(ts)
            gb = cast_rays(transform_quads(quads, np.linalg.inv(T_wc)), rr.rays, rr.near_m)
            img = rr.shade(gb, quads, T_wc[:3, :3])
            t1 = time.perf_counter()
            rr.remap.apply(gb.depth_m, gb.prim_id, img)  # type: ignore[union-attr]
            t2 = time.perf_counter()
            if k >= 0:
                ts_r.append(t1 - t0)
                ts_m.append(t2 - t1)
        remap = {"canvas_size": list(rr.remap.canvas_size), "render_canvas_ms": _ms(ts_r),  # type: ignore[union-attr]
                 "remap_ms": _ms(ts_m), "fps_render_plus_remap": 1e3 / (_ms(ts_r) + _ms(ts_m))}

    # End to end: every stream, as a recorder would consume it.
    t0 = time.perf_counter()
    seq2 = generate(preset, seed, frames / fps_cam)
    _ = seq2.renderer  # scene, textures and the per-pixel ray table: built once per sequence
    setup_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    n_samples = sum(1 for _ in seq2.iter_samples())
    e2e_s = time.perf_counter() - t0

    ms = {k: _ms(v) for k, v in stages.items()}
    render_ms = ms["raycast"] + ms["shade"] + ms["labels"]
    result = {
        "preset": preset, "frames": len(t_ns), "image_size": [cam.width, cam.height],
        "distortion": f"{cam.distortion_model} ({seq.preset.distortion_method})",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "numpy": np.__version__, "opencv": cv2.__version__, "cv2_threads": cv2.getNumThreads()},
        "ms_per_frame": {**ms, "render": render_ms, "distortion_plus_realism": ms["realism"], "imu": imu_ms},
        "ray_table_build_ms": ray_build_ms,
        "fps": {"render": 1e3 / render_ms, "render_plus_realism": 1e3 / (render_ms + ms["realism"]),
                "render_realism_imu": 1e3 / (render_ms + ms["realism"] + imu_ms),
                "end_to_end_iter_samples": len(t_ns) / e2e_s},
        "end_to_end": {"seconds": e2e_s, "samples": n_samples, "imu_samples": n_imu,
                       "setup_seconds_once_per_sequence": setup_s},
        "remap_distortion": remap,
        "target_fps": 10.0,
    }
    return result


def _plot(result: dict, path: Path) -> str:
    ms = result["ms_per_frame"]
    names = ["raycast", "shade", "labels", "realism", "imu", "gt_frame_write"]  # the write runs on worker threads
    vals = [ms[n] for n in names]
    title = (f"genie4d synth {result['preset']} {result['image_size'][0]}x{result['image_size'][1]}: "
             f"{result['fps']['end_to_end_iter_samples']:.1f} frames/s end to end")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        w, h, bar_w = 900, 420, 110
        img = np.full((h, w, 3), 255, np.uint8)
        top = max(vals) * 1.2
        for i, (n, v) in enumerate(zip(names, vals, strict=True)):
            x0 = 60 + i * (bar_w + 25)
            y0 = int(h - 60 - (h - 120) * v / top)
            cv2.rectangle(img, (x0, y0), (x0 + bar_w, h - 60), (180, 110, 40), -1)
            cv2.putText(img, f"{v:.1f} ms", (x0, y0 - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
            cv2.putText(img, n, (x0, h - 35), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, title, (20, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.imwrite(str(path), img)
        return "opencv"
    fig, ax = plt.subplots(figsize=(8, 4.2))
    bars = ax.bar(names, vals, color=["#2b6cb0", "#3182ce", "#63b3ed", "#dd6b20", "#38a169", "#718096"])
    ax.bar_label(bars, labels=[f"{v:.1f}" for v in vals])
    ax.axhline(100.0, color="red", linestyle="--", linewidth=1, label="10 frames/s budget (100 ms)")
    ax.set_ylabel("ms per frame (median)")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return "matplotlib"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="euroc")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/bench_synth")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = bench(args.preset, args.frames, args.seed, out)
    result["plot"] = _plot(result, out / "bench_synth.png")
    (out / "bench_synth.json").write_text(json.dumps(result, indent=2) + "\n")
    ms, fps = result["ms_per_frame"], result["fps"]
    print(f"synth {result['preset']} {result['image_size'][0]}x{result['image_size'][1]}, {result['distortion']}, "
          f"{result['frames']} frames, {result['machine']['cpus']} CPUs")
    for k in ("raycast", "shade", "labels", "render", "distortion_plus_realism", "imu", "gt_frame_write"):
        print(f"  {k:<24} {ms[k]:7.2f} ms/frame")
    for k, v in fps.items():
        print(f"  fps {k:<20} {v:7.1f}")
    if result["remap_distortion"]:
        r = result["remap_distortion"]
        print(f"  remap distortion: canvas {r['canvas_size']}, render {r['render_canvas_ms']:.1f} ms + remap "
              f"{r['remap_ms']:.1f} ms -> {r['fps_render_plus_remap']:.1f} fps")
    setup = result["end_to_end"]["setup_seconds_once_per_sequence"]
    print(f"  one-off setup (scene, textures, ray table): {setup:.2f} s")
    print(f"saved {out / 'bench_synth.json'} and {out / 'bench_synth.png'} ({result['plot']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
