"""benchmarks/bench_map_node.py: seed lists, the summary and the tables on hand-made rows, and one real run of the
node's on-line map on a short sequence through the same ``genie4d map --node-settings`` that the benchmark runs."""
from __future__ import annotations

import json

from slam_helpers import load_benchmark


def _row(split: str, seed: int, psnr: float, keeps_up: bool = True) -> dict:
    return {"split": split, "seed": seed, "load_processes": 0, "psnr_db": psnr, "depth_abs_rel": 0.07,
            "seconds_per_keyframe": 0.2, "keyframe_interval_s": 0.5, "background_steps_per_keyframe": 10.0,
            "seconds_per_keyframe_background": 0.2, "num_gaussians": 1500, "keyframes_mapped": 50,
            "keeps_up": keeps_up}


def test_seeds_summary_and_tables(tmp_path) -> None:
    b = load_benchmark("bench_map_node")
    assert b.parse_seeds("0-2,7") == [0, 1, 2, 7] and b.parse_seeds("") == []
    rows = [_row("held-out", 100, 23.0), _row("held-out", 101, 21.0, keeps_up=False),
            {"split": "held-out", "seed": 102, "load_processes": 0, "error": "boom"}]
    s = b.summarise(rows)
    assert (s["runs"], s["errors"], s["psnr_db_mean"], s["psnr_db_min"], s["keeps_up_all"]) == (3, 1, 22.0, 21.0,
                                                                                                   False)
    assert b.summarise(rows[2:]) == {"runs": 1, "errors": 1}
    doc = {"command": "x", "machine": "m", "rows": rows, "summary": {"held-out/0": s},
           "targets_met": {"psnr": True, "keeps_up": False}}
    b.write_outputs(tmp_path, doc)
    md = (tmp_path / "map_node.md").read_text()
    assert "| held-out | 0 | 101 | 21.00 |" in md and "| held-out | 0 | 102 | error |" in md
    assert "| held-out | 0 | 22.00 (21.00) |" in md and "every run keeps up: no" in md
    assert json.loads((tmp_path / "map_node.json").read_text())["rows"][0]["seed"] == 100


def test_one_run_maps_with_the_node_settings(tmp_path, monkeypatch) -> None:
    b = load_benchmark("bench_map_node")
    monkeypatch.setattr(b, "DURATION_S", 6.0)
    row = b.one_run(3, 0, tmp_path)
    assert "error" not in row, row
    assert row["keyframes_mapped"] > 0 and row["num_gaussians"] > 100 and row["psnr_db"] > 10
    assert row["background_steps_per_keyframe"] > 0  # idle time before the next keyframe went to the map


def test_the_load_process_ends_with_its_parent() -> None:
    """A busy process of ``--loads`` must not outlive a benchmark that is killed (it would load every later run)."""
    import subprocess
    import sys
    import time

    b = load_benchmark("cpu_load")
    parent = subprocess.run([sys.executable, "-c", "import os, subprocess, sys; print(subprocess.Popen("
                             f"[sys.executable, '-c', {b.HOG!r}, str(os.getpid())], stdout=subprocess.DEVNULL).pid)"],
                            capture_output=True, text=True, timeout=30)
    pid = int(parent.stdout.strip())  # the parent has exited: the hog must follow within moments
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().split(") ")[-1].startswith("Z"):
                    break  # ended, not yet reaped
        except FileNotFoundError:
            break
        time.sleep(0.05)
    else:
        raise AssertionError(f"the load process {pid} outlived its parent")


def test_busy_processes_run_for_the_block_only() -> None:
    """``cpu_load.busy_processes(n)``: n live child processes inside the block, none left after it."""
    import os

    b = load_benchmark("cpu_load")

    def children() -> set[int]:
        out = set()
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    with open(f"/proc/{d}/stat") as f:
                        fields = f.read().rpartition(")")[2].split()
                except OSError:
                    continue
                if int(fields[1]) == os.getpid() and fields[0] != "Z":
                    out.add(int(d))
        return out

    before = children()
    with b.busy_processes(2):
        inside = children() - before
        assert len(inside) == 2
    assert not (children() & inside)
