"""`genie4d synth` writes every format with its ground truth beside it, deterministically."""
from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from genie4d_core.io import open_source
from genie4d_core.io.groundtruth import read_tum_trajectory, write_tum_trajectory
from genie4d_core.types import ImageFrame, ImuSample, PoseSample

SMALL = ["--seed", "3", "--duration", "1.0", "--resolution-scale", "0.25", "--quiet"]


def synth(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "genie4d_core.cli", "synth", *args], capture_output=True, text=True,
                          timeout=300)


def digest(path: Path) -> str:
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    h = hashlib.sha256()
    for f in files:
        h.update(str(f.relative_to(path) if path.is_dir() else "").encode())
        h.update(f.read_bytes())
    return h.hexdigest()


@pytest.mark.parametrize("fmt,name,preset", [("mcap", "e.mcap", "euroc"), ("ros1", "t.bag", "tum-dynamic"),
                                             ("asl", "asl", "euroc"), ("tum", "tum", "tum-dynamic")])
def test_synth_every_format(tmp_path, fmt, name, preset) -> None:
    out = tmp_path / name
    proc = synth("--preset", preset, "--format", fmt, "--out", str(out), *SMALL)
    assert proc.returncode == 0, proc.stderr
    gt = (out if fmt in ("asl", "tum") else tmp_path / Path(name).stem) / "gt"
    for f in ("state_groundtruth.csv", "groundtruth_body_tum.txt", "groundtruth_camera_tum.txt", "actions.csv",
              "scene.json", "tracks.npz", "README.md"):
        assert (gt / f).is_file(), f
    assert len(list((gt / "frames").glob("*.npz"))) > 0
    with open_source(out) as src:
        samples = list(src)
        assert not src.skips
    imu = [s for s in samples if isinstance(s, ImuSample)]
    cam = [s for s in samples if isinstance(s, ImageFrame) and s.sensor == "cam0"]
    rate = 30 if preset == "tum-dynamic" else 20
    assert len(imu) >= 200 and abs(len(cam) - rate) <= 1
    assert src.cameras["cam0"].width == cam[0].width
    assert any(isinstance(s, PoseSample) for s in samples), "ground truth travels in the recording too"
    if preset == "tum-dynamic" and fmt in ("ros1", "tum"):
        assert any(isinstance(s, ImageFrame) and s.sensor == "depth" for s in samples)


def test_synth_is_deterministic(tmp_path) -> None:
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for out in (a, b):
        assert synth("--preset", "euroc", "--format", "mcap", "--out", str(out), *SMALL).returncode == 0
    assert digest(a) == digest(b) and digest(tmp_path / "a") == digest(tmp_path / "b")
    c = tmp_path / "c.mcap"
    assert synth("--preset", "euroc", "--format", "mcap", "--out", str(c), *SMALL[:1], "4", *SMALL[2:]).returncode == 0
    assert digest(a) != digest(c)


def test_synth_along_a_given_trajectory(tmp_path) -> None:
    t = np.arange(0, 3.0, 0.01)
    poses = [PoseSample(int(1e18) + int(x * 1e9), np.array([np.cos(x), np.sin(x), 1.5 + 0.1 * x]),
                        np.array([0, 0, np.sin(x / 2), np.cos(x / 2)])) for x in t]
    write_tum_trajectory(tmp_path / "traj.txt", poses)
    out = tmp_path / "along.mcap"
    proc = synth("--preset", "euroc", "--format", "mcap", "--out", str(out), "--trajectory", str(tmp_path / "traj.txt"),
                 "--no-gt-frames", *SMALL)
    assert proc.returncode == 0, proc.stderr
    # a TUM file holds camera poses (as TUM RGB-D ground truth does): the rendered camera takes them
    cams = read_tum_trajectory(tmp_path / "along" / "gt" / "groundtruth_camera_tum.txt")
    by_t = {p.t_ns: p for p in poses}
    hits = [b for b in cams if b.t_ns in by_t]
    assert hits, "ground truth shares stamps with the given trajectory"
    # The recorded motion is low-passed (motion-capture jitter is not motion); on this smooth motion that moves it
    # by well under a millimetre, away from the first and last 0.1 s (where the filter holds the end values).
    t0, t1 = poses[0].t_ns + 100_000_000, poses[-1].t_ns - 100_000_000
    inner = [b for b in hits if t0 <= b.t_ns <= t1]
    assert len(inner) > 0.8 * len(hits)
    assert max(np.linalg.norm(b.p_parent_m - by_t[b.t_ns].p_parent_m) for b in inner) < 1e-3
    assert min(abs(float(np.dot(b.quat_xyzw, by_t[b.t_ns].quat_xyzw))) for b in inner) > 1 - 1e-5


def test_synth_refuses_bad_requests(tmp_path) -> None:
    proc = synth("--preset", "euroc", "--format", "mcap", "--out", str(tmp_path / "x.bag"), *SMALL)
    assert proc.returncode == 2 and "must end in .mcap" in proc.stderr
    (tmp_path / "bad.txt").write_text("1.0 0 0 0 0 0 0 1\n")
    proc = synth("--preset", "euroc", "--format", "mcap", "--out", str(tmp_path / "y.mcap"), "--trajectory",
                 str(tmp_path / "bad.txt"), *SMALL)
    assert proc.returncode == 2 and "--trajectory" in proc.stderr
    proc = synth("--preset", "euroc", "--format", "mcap", "--out", str(tmp_path / "z.mcap"), "--trajectory",
                 str(tmp_path / "missing.txt"), *SMALL)
    assert proc.returncode == 2 and "no such file" in proc.stderr and "Traceback" not in proc.stderr


def test_place_in_scene_keeps_the_motion() -> None:
    from genie4d_core.geometry import quat_xyzw_to_matrix
    from genie4d_core.synth import get_preset
    from genie4d_core.synth.placement import place_in_scene

    rng = np.random.default_rng(0)
    p = np.cumsum(rng.normal(0, 0.05, (200, 3)), axis=0) + np.array([10.0, -4.0, 1.0])
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    preset = get_preset("euroc")
    p2, q2, T = place_in_scene(p, q, preset)
    assert np.allclose(p2.mean(axis=0), preset.traj_center_m)
    assert np.allclose(T[:3, :3] @ [0, 0, 1], [0, 0, 1]), "a yaw only: gravity (and so the IMU) is unchanged"
    assert np.allclose(np.linalg.norm(np.diff(p2, axis=0), axis=1), np.linalg.norm(np.diff(p, axis=0), axis=1))
    R1, R2 = quat_xyzw_to_matrix(q), quat_xyzw_to_matrix(q2)
    rel1 = np.einsum("nji,njk->nik", R1[:-1], R1[1:])
    rel2 = np.einsum("nji,njk->nik", R2[:-1], R2[1:])
    assert np.allclose(rel1, rel2, atol=1e-9), "body-frame rotations between poses are unchanged"
