"""`genie4d eval all`: report.html, results.json and `genie4d eval vio` agree on the same input; stages that have not
landed are reported as not available; a stage that lands is picked up from its module."""
from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
from html.parser import HTMLParser

from genie4d_core.benchmark.suite import STAGES, Stage, SuiteContext, resolve, run_suite
from genie4d_core.benchmark.table import Table, format_value

NUM = re.compile(r"(-?\d+\.\d+|-)")


class Cells(HTMLParser):
    """Rows of every <table data-table=KEY> and the text of <p class="na"> per section id."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: dict[str, list[list[str]]] = {}
        self.na: dict[str, str] = {}
        self.section = ""
        self._table: str | None = None
        self._cell: list[str] | None = None
        self._in_na = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "section":
            self.section = a.get("id", "")
        elif tag == "table":
            self._table = a.get("data-table")
            self.tables[self._table] = []
        elif tag == "tr" and self._table:
            self.tables[self._table].append([])
        elif tag == "td" and self._table:
            self._cell = []
        elif tag == "p" and a.get("class") == "na":
            self._in_na = True

    def handle_endtag(self, tag):
        if tag == "td" and self._cell is not None:
            self.tables[self._table][-1].append("".join(self._cell))
            self._cell = None
        elif tag == "table":
            self._table = None
        elif tag == "p":
            self._in_na = False

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)
        if self._in_na:
            self.na[self.section] = self.na.get(self.section, "") + data


def genie4d(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "genie4d_core.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def odometry_lines(stdout: str) -> dict[str, list[str]]:
    """method -> the printed numbers except the timing (realtime factor)."""
    out = {}
    for line in stdout.splitlines():
        for label in ("VIO", "IMU-only", "mono VO"):
            if line.startswith(f"{label} ") and "ATE se3" in line:
                line = re.sub(r"realtime x\S+", "", line)
                out[label] = NUM.findall(line.split("ATE", 1)[1])
    return out


def test_report_json_and_eval_vio_agree_on_a_short_sequence(tmp_path) -> None:
    args = ("--seed-list", "1000", "--duration", "3", "--out", str(tmp_path / "all"))
    p_all = genie4d("eval", "all", *args)
    p_vio = genie4d("eval", "vio", "--source", "euroc", "--seed", "1000", "--duration", "3", "--out",
                    str(tmp_path / "vio"))
    out_all, err_all = p_all.communicate(timeout=300)
    out_vio, err_vio = p_vio.communicate(timeout=300)
    assert p_all.returncode == 0, err_all
    assert p_vio.returncode == 0, err_vio

    # 1. stdout of eval all == stdout of eval vio for the same sequence (all numbers but the timing)
    printed_vio, printed_all = odometry_lines(out_vio), odometry_lines(out_all.split("== euroc seed 1000", 1)[1])
    assert set(printed_vio) == {"VIO", "IMU-only", "mono VO"} and printed_all == printed_vio

    # 2. results.json == eval vio's JSON, and the ATE table rows are those values
    results = json.loads((tmp_path / "all" / "results.json").read_text())
    vio_json = json.loads((tmp_path / "vio" / "vio.json").read_text())
    run = results["odometry_runs"]["euroc seed 1000"]
    for method in ("vio", "imu_only", "mono_vo"):
        for key in ("ate_rmse_se3_m", "ate_rmse_sim3_m", "sim3_scale", "rpe_trans_m_per_m", "poses"):
            assert run[method][key] == vio_json[method][key], (method, key)
    ate = results["tables"]["ate"]
    assert ate["status"] == "ok" and len(ate["rows"]) == 3
    by_method = {r[1]: r for r in ate["rows"]}
    assert by_method["VIO (visual-inertial)"][2] == vio_json["vio"]["ate_rmse_se3_m"]
    assert by_method["vision-only (mono VO)"][3] == vio_json["mono_vo"]["ate_rmse_sim3_m"]
    assert by_method["IMU-only"][4] == vio_json["imu_only"]["sim3_scale"]
    assert format_value(by_method["VIO (visual-inertial)"][2]) == printed_vio["VIO"][0]

    # 3. report.html cells == results.json values as formatted, table by table
    html = (tmp_path / "all" / "report.html").read_text()
    cells = Cells()
    cells.feed(html)
    for key, t in results["tables"].items():
        table = Table(**t)
        if t["status"] != "ok":
            continue
        assert len(cells.tables[key]) == len(t["rows"]) + 1  # + header row (no td)
        body = [r for r in cells.tables[key] if r]
        for row_html, row_json in zip(body, t["rows"], strict=True):
            assert row_html == [table.cell(c, v) for c, v in zip(t["columns"], row_json, strict=True)]
    assert results["tables"]["runtime"]["status"] == "ok"
    modules = [r[0] for r in results["tables"]["runtime"]["rows"]]
    assert any("front-end" in m for m in modules) and any("VIO total" in m for m in modules)
    assert all(r[2] > 0 for r in results["tables"]["runtime"]["rows"])

    # 4. every table says machine, data, alignment and command
    for key, t in results["tables"].items():
        for field in ("machine", "data", "alignment", "command"):
            assert t["meta"].get(field), (key, field)
    # every stage is installed: semantic 4D (apd, chamfer, ablation, latency), the refiner, the world model
    for key in ("apd", "apd_depth", "chamfer", "ablation", "latency", "refiner", "world_model"):
        assert results["tables"][key]["status"] == "ok", (key, results["tables"][key].get("reason"))
    assert not cells.na, f"tables not available: {cells.na}"
    assert "genie4d eval all --seed-list 1000 --duration 3" in html
    assert (tmp_path / "all" / "ate_euroc_1000.png").stat().st_size > 10_000


def test_a_stage_is_picked_up_when_its_module_lands(tmp_path, monkeypatch) -> None:
    pkg = tmp_path / "fake_stage_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "evaluate.py").write_text(textwrap.dedent("""
        from genie4d_core.benchmark.table import Table
        def evaluate_tracking(ctx):
            return Table("apd", "APD", ["method", "APD@0.3"], [["klt", 0.5 + len(ctx.seeds)]],
                         meta=ctx.meta("median scaling"))
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    landed = Stage("apd", "APD", "fake_stage_pkg.evaluate:evaluate_tracking")
    no_entry = Stage("chamfer", "CD", "fake_stage_pkg.evaluate:evaluate_reconstruction")
    missing = Stage("world_model", "WM", "no_such_genie4d_pkg.evaluate:evaluate")
    assert resolve(missing)[0] is None and "no_such_genie4d_pkg.evaluate is not installed" in resolve(missing)[1]
    assert resolve(no_entry)[0] is None and "has no evaluate_reconstruction" in resolve(no_entry)[1]
    monkeypatch.setattr("genie4d_core.benchmark.suite.STAGES", (landed, no_entry, missing))
    tables = run_suite(SuiteContext(out_dir=tmp_path / "o", seeds=(1000, 1001, 1002)))
    assert [t.status for t in tables] == ["ok", "not_available", "not_available"]
    assert tables[0].rows == [["klt", 3.5]] and tables[0].meta["alignment"] == "median scaling"
    assert {s.key for s in STAGES} >= {"apd", "chamfer", "ablation", "runtime", "latency", "ate", "world_model"}
