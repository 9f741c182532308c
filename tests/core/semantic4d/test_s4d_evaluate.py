"""APD / EPE / Chamfer on hand-made cases with known answers; the KLT baseline on a real clip."""
import numpy as np
import pytest

from genie4d_core.errors import ConfigError
from genie4d_core.geometry import so3_exp
from genie4d_core.semantic4d.baselines import klt_pixel_tracks, klt_tracks
from genie4d_core.semantic4d.data import SequenceFrames, clip_frames
from genie4d_core.semantic4d.evaluate import ground_truth_clip
from genie4d_core.semantic4d.metrics import (
    apd_metrics,
    chamfer,
    depth_bin_labels,
    query_pixels,
    sample_at,
    static_error_decomposition,
    static_hold_apd,
)


def test_apd_known_fractions_without_alignment():
    gt = np.zeros((2, 4, 3))
    gt[:, :, 0] = np.arange(4)
    pred = gt.copy()
    pred[0, 0, 1] += 0.05  # within 0.1
    pred[0, 1, 1] += 0.2  # within 0.3
    pred[1, 2, 1] += 0.4  # within 0.5
    pred[1, 3, 1] += 2.0  # beyond 1.0
    m = apd_metrics(pred, gt, align="none")
    # 8 points: errors 0.05, 0.2, 0, 0, 0, 0, 0.4, 2.0
    assert m["apd_0.1"] == pytest.approx(100 * 5 / 8)
    assert m["apd_0.3"] == pytest.approx(100 * 6 / 8)
    assert m["apd_0.5"] == pytest.approx(100 * 7 / 8)
    assert m["apd_1.0"] == pytest.approx(100 * 7 / 8)
    assert m["apd_mean"] == pytest.approx(100 * (5 + 6 + 7 + 7) / 32)
    assert m["epe_m"] == pytest.approx((0.05 + 0.2 + 0.4 + 2.0) / 8)
    assert m["n_dynamic_tracks"] == 0


def test_apd_sim3_alignment_removes_a_similarity_and_dynamic_subset():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(5, 30, 3)) * 3
    gt[:, :10] = gt[0, :10]  # tracks 10.. move, 0..9 are static
    R = so3_exp(np.array([0.3, -0.2, 0.5]))
    pred = 0.37 * gt @ R.T + np.array([1.0, -2.0, 0.5])
    m = apd_metrics(pred, gt)
    assert m["apd_0.1"] == pytest.approx(100.0) and m["epe_m"] < 1e-9
    assert m["scale"] == pytest.approx(1 / 0.37)
    assert m["n_dynamic_tracks"] == 20 and m["apd_0.3_dynamic"] == pytest.approx(100.0)
    assert apd_metrics(pred, gt, align="none")["apd_1.0"] < 50
    with pytest.raises(ConfigError):
        apd_metrics(pred[:, :, :2], gt)


def test_static_error_decomposition_known_answer():
    # 3 static tracks on the optical axis / off it, 4 frames, no alignment
    gt = np.zeros((4, 3, 3))
    gt[:, 0] = [0.0, 0.0, 5.0]
    gt[:, 1] = [3.0, 0.0, 4.0]  # ray (0.6, 0, 0.8)
    gt[:, 2] = [0.0, 2.0, 0.0]  # ray (0, 1, 0)
    pred = gt.copy()
    pred[:, 0, 2] += 0.4  # a constant error along the ray (depth bias)
    pred[:, 1] += 0.5 * np.array([0.8, 0.0, -0.6])  # a constant error across the ray
    pred[:, 2, 0] += np.array([0.1, -0.1, 0.1, -0.1])  # zero-mean, pair-to-pair error across the ray
    d = static_error_decomposition(pred, gt, np.ones(3, bool))
    assert d["static_error_m"] == pytest.approx((0.4 + 0.5 + 0.1) / 3)
    assert d["static_bias_m"] == pytest.approx((0.4 + 0.5 + 0.0) / 3)
    assert d["static_spread_m"] == pytest.approx(0.1 / 3)
    assert d["static_along_ray_m"] == pytest.approx(0.4 / 3)
    assert d["static_across_ray_m"] == pytest.approx((0.5 + 0.1) / 3)
    only_first = static_error_decomposition(pred, gt, np.array([True, False, False]))
    assert only_first["static_bias_m"] == pytest.approx(0.4) and only_first["static_spread_m"] == pytest.approx(0.0)
    assert all(np.isnan(v) for v in static_error_decomposition(pred, gt, np.zeros(3, bool)).values())
    m = apd_metrics(pred, gt, align="none")  # apd_metrics carries the same keys for its static tracks
    assert m["static_bias_m"] == pytest.approx(d["static_bias_m"])


def test_static_hold_apd_tells_a_parallax_free_prediction_apart():
    rng = np.random.default_rng(1)
    gt = np.repeat(rng.uniform(-3.0, 3.0, size=(1, 50, 3)) + np.array([0.0, 0.0, 8.0]), 6, axis=0)  # static scene
    static = np.ones(50, bool)
    pred = gt.copy()
    pred[0] += rng.normal(scale=0.5, size=(50, 3))  # the reference pair is bad, the pairs (0, j > 0) are exact
    c = static_hold_apd(pred, gt, static, align="none")
    assert c["static_apd_0.3"] > 80.0 and c["static_hold_apd_0.3"] < 50.0
    same = np.repeat(pred[:1], 6, axis=0)  # every pair says what the reference pair says
    c = static_hold_apd(same, gt, static, align="none")
    assert c["static_apd_0.3"] == pytest.approx(c["static_hold_apd_0.3"])
    assert np.isnan(static_hold_apd(pred, gt, np.zeros(50, bool))["static_apd_0.3"])

def test_apd_by_reference_depth_known_answer():
    # 5 tracks at reference depths 1, 3, 5, 15 m (static) and 2 m (moving); no track between 8 and 12 m
    z = np.array([1.0, 3.0, 5.0, 15.0, 2.0])
    gt = np.zeros((2, 5, 3))
    gt[:, :, 2] = z
    gt[1, 4, 0] = 1.0  # the 2 m track moves
    pred = gt.copy()
    pred[0, 0, 0] += 0.05
    pred[1, 0, 0] += 0.2
    pred[:, 2, 0] += 0.5
    pred[:, 3, 0] += 0.2
    pred[:, 4, 0] += 3.0
    m = apd_metrics(pred, gt, align="none", depth_m=z)
    assert depth_bin_labels() == ["0-4m", "4-8m", "8-12m", "12m+"]
    assert [m[f"share_{b}"] for b in depth_bin_labels()] == pytest.approx([40.0, 20.0, 0.0, 20.0])
    assert m["apd_0.1_0-4m"] == pytest.approx(75.0) and m["apd_0.3_0-4m"] == pytest.approx(100.0)
    assert m["epe_m_0-4m"] == pytest.approx(0.25 / 4)  # the moving 2 m track is not in the bin
    assert m["apd_0.3_4-8m"] == 0.0 and m["epe_m_4-8m"] == pytest.approx(0.5)
    assert np.isnan(m["apd_0.3_8-12m"]) and np.isnan(m["epe_m_8-12m"])
    assert m["apd_0.1_12m+"] == 0.0 and m["apd_0.3_12m+"] == pytest.approx(100.0)
    assert "share_0-4m" not in apd_metrics(pred, gt, align="none")
    with pytest.raises(ConfigError):
        apd_metrics(pred, gt, depth_m=z[:4])
    with pytest.raises(ConfigError):
        depth_bin_labels((0.0, 4.0, 4.0))


def test_chamfer_known_answer_with_clip():
    gt = np.array([[0.0, 0, 0], [1, 0, 0]])
    pred = np.array([[0.0, 0, 0.1], [1, 0, 0], [5, 0, 0]])
    c = chamfer(pred, gt)
    assert c["accuracy_m"] == pytest.approx((0.1 + 0 + 0.5) / 3)  # the 4 m outlier is clipped at 0.5
    assert c["completion_m"] == pytest.approx(0.05)
    assert c["chamfer_m"] == pytest.approx(0.5 * ((0.6 / 3) + 0.05))
    assert chamfer(gt, gt)["chamfer_m"] == 0.0


def test_klt_baseline_tracks_a_short_clip():
    frames = SequenceFrames("tum-dynamic", 1000, 1.0, resolution_scale=0.25)
    clip = clip_frames(frames.n_frames, 0, 2, 8)
    gt = ground_truth_clip(frames, clip)
    uv = query_pixels(gt["valid_ref"], 8)
    g = sample_at(gt["track"], uv)
    assert g.shape == (8, len(uv), 3)
    m = apd_metrics(klt_tracks(frames, clip, uv), g)
    assert m["apd_0.5"] > 70.0  # ground-truth depth and poses: mostly right over a short clip
    np.testing.assert_allclose(klt_tracks(frames, clip[:1], uv)[0], g[0], atol=1e-4)
    # lifted with a reconstruction map instead: the ground-truth ^0X^j_j maps give the same tracks as depth + poses
    px = klt_pixel_tracks(frames, clip, uv)
    assert px[0].shape == (8, len(uv), 2) and px[1].shape == (8, len(uv)) and px[1][0].all()
    by_map = klt_tracks(frames, clip, uv, recon=gt["recon"], pixel_tracks=px)
    np.testing.assert_allclose(by_map[0], g[0], atol=1e-4)
    assert apd_metrics(by_map, g)["apd_0.5"] == pytest.approx(m["apd_0.5"], abs=3.0)
    # a wrong map gives wrong tracks (the lifting really reads the map)
    flipped = gt["recon"][:, :, ::-1].copy()
    assert apd_metrics(klt_tracks(frames, clip, uv, recon=flipped, pixel_tracks=px), g)["apd_0.5"] < 50.0


def test_evaluate_semantic4d_json_layout_and_command(tmp_path):
    import argparse
    import json

    from genie4d_core.cli.eval_semantic4d import register
    from genie4d_core.semantic4d.evaluate import EvalConfig, evaluate_semantic4d, measure_scaling
    from genie4d_core.semantic4d.train import preset_config, train

    ck = {v: train(preset_config("tiny", v, steps=1), tmp_path / v, progress=False).checkpoint
          for v in ("baseline", "adapter_semloss")}
    cfg = EvalConfig(seeds=(1000, 1001), duration_s=1.0, resolution_scale=0.1, clip_len=4, clips=((0, 2),),
                     query_step=8)
    res = evaluate_semantic4d(ck, cfg)
    # absent variants are absent; the KLT tracks lifted with the full model's geometry and with the SLAM's are there
    assert set(res["variants"]) == {"classical", "classical_slam", "classical_model_depth", "baseline",
                                    "adapter_semloss"}
    assert "classical_model_depth" in res["benchmark"] and "classical_slam" in res["benchmark"]
    # per scene: one clip each here, so the means are the means of the scenes, the spread their sample std
    assert set(res["per_scene"]) == set(res["variants"]) and list(res["per_scene"]["baseline"]) == ["1000", "1001"]
    scenes = [res["per_scene"]["classical"][s]["apd_0.3"] for s in ("1000", "1001")]
    assert res["variants"]["classical"]["apd_0.3"] == pytest.approx(np.mean(scenes))
    assert res["variants_std"]["classical"]["apd_0.3"] == pytest.approx(np.std(scenes, ddof=1))
    assert res["steps"] == {}  # baseline and adapter_semloss only: no module step between two evaluated rows
    # 1 s is too short for the VIO to give a pose: the SLAM row lifts nothing itself, and says so
    assert res["variants"]["classical_slam"]["coverage"] == 0.0
    for m in res["variants"].values():
        for k in ("apd_0.1", "apd_0.3", "apd_0.5", "apd_mean", "epe_m", "apd_0.3_dynamic"):
            assert k in m
    assert "chamfer_cm" in res["variants"]["baseline"] and "chamfer_cm" not in res["variants"]["classical"]
    assert res["runtime"]["adapter_semloss"]["parameters"]["adapter"] > 0
    bd = res["depth_breakdown"]
    assert bd["bins"] == depth_bin_labels() and set(bd["variants"]) == set(res["variants"])
    for v in bd["variants"].values():
        assert len(v["apd_0.3"]) == len(bd["bins"]) and 0.0 < sum(v["share"]) <= 100.0 + 1e-9
    assert bd["variants"]["classical"]["share"] == bd["variants"]["baseline"]["share"]  # the same query tracks
    from genie4d_core.semantic4d.figures import depth_breakdown_figure

    assert depth_breakdown_figure(res, tmp_path / "depth.png").stat().st_size > 10_000
    with pytest.raises(ConfigError):
        depth_breakdown_figure(res, tmp_path / "x.png", field="share")
    json.dumps(res)
    p = argparse.ArgumentParser()
    register(p)
    a = p.parse_args(["--seed", "1000", "--checkpoint", f"baseline={ck['baseline']}", "--json", "x.json",
                      "--depth-png", "d.png", "--slam-cache", "cache"])
    assert a.seed == [1000] and a.func and a.depth_png == "d.png" and a.slam_cache == "cache"
    s = measure_scaling(lengths=(2, 4), global_lengths=(2,), hw=(48, 64))
    assert set(s["pairwise_ms_per_frame"]) == {"2", "4"} and "2" in s["global_ms_per_frame"]


def test_shipped_checkpoints_and_suite_tables(tmp_path):
    from genie4d_core.benchmark import semantic4d as stages
    from genie4d_core.benchmark.suite import SuiteContext
    from genie4d_core.benchmark.table import Table
    from genie4d_core.semantic4d import evaluate as ev

    ck = ev.shipped_checkpoints()
    assert set(ck) == {"baseline", "adapter", "adapter_semloss"}
    assert sum(p.stat().st_size for p in ck.values()) < 5e6
    cfg = ev.EvalConfig(seeds=(1000,), clip_len=4, clips=((0, 3),), query_step=16)
    ctx = SuiteContext(out_dir=tmp_path)
    ctx.cache["semantic4d_eval"] = ev.evaluate_semantic4d(ck, cfg)
    for fn in (stages.evaluate_tracking, stages.evaluate_tracking_by_depth, stages.evaluate_reconstruction,
               stages.evaluate_ablation):
        t = fn(ctx)
        assert isinstance(t, Table) and t.status == "ok" and t.rows
        assert all(len(r) == len(t.columns) for r in t.rows)
    t = stages.evaluate_tracking_by_depth(ctx)
    assert t.figures == ["apd_by_depth.png"] and (tmp_path / "apd_by_depth.png").stat().st_size > 10_000
    assert "share of all query tracks per bin" in t.meta["notes"]
    assert [r[0] for r in t.rows][:1] == ["classical: KLT + ground-truth depth and poses"]
    m = ctx.cache["semantic4d_eval"]["variants"]["adapter_semloss"]
    assert 0.0 <= m["apd_0.3"] <= 100.0 and m["chamfer_cm"] > 0


def test_eval_semantic4d_command_end_to_end(tmp_path, capsys):
    """The CLI on one shipped checkpoint and one held-out sequence: tables printed, JSON and depth PNG written."""
    import argparse
    import json

    from genie4d_core.cli.eval_semantic4d import register
    from genie4d_core.semantic4d.evaluate import shipped_checkpoints

    p = argparse.ArgumentParser()
    register(p)
    a = p.parse_args(["--seed", "1000", "--seed", "1001", "--only-given", "--no-classical", "--no-refiner",
                      "--checkpoint", f"baseline={shipped_checkpoints()['baseline']}",
                      "--json", str(tmp_path / "r.json"), "--depth-png", str(tmp_path / "d.png")])
    assert a.func(a) == 0
    out = capsys.readouterr().out
    assert "static tracks by reference depth" in out and "bias" in out and "held" in out
    assert "APD@0.3 % per scene" in out  # two scenes: a row per variant with both and their mean +- std
    res = json.loads((tmp_path / "r.json").read_text())
    assert set(res["per_scene"]["baseline"]) == {"1000", "1001"} and res["variants_std"]["baseline"]["apd_0.3"] >= 0
    m = res["variants"]["baseline"]
    assert set(res["variants"]) == {"baseline"}
    assert 0.0 < m["static_bias_m"] <= m["static_error_m"] and m["static_spread_m"] > 0.0
    assert 0.0 <= m["static_hold_apd_0.3"] <= 100.0
    assert (tmp_path / "d.png").stat().st_size > 10_000
    # an unwritable figure path is refused clearly, and the JSON of the evaluation is written before it
    (tmp_path / "r.json").unlink()
    a = p.parse_args(["--seed", "1000", "--only-given", "--no-classical", "--no-refiner",
                      "--checkpoint", f"baseline={shipped_checkpoints()['baseline']}",
                      "--json", str(tmp_path / "r.json"), "--depth-png", str(tmp_path / "r.json" / "d.png")])
    with pytest.raises(ConfigError, match=r"--depth-png .* can not write the figure"):
        a.func(a)
    again = json.loads((tmp_path / "r.json").read_text())["variants"]["baseline"]
    first = res["per_scene"]["baseline"]["1000"]  # the same scene as before
    assert again["apd_0.3"] == first["apd_0.3"] and again["static_bias_m"] == first["static_bias_m"]


def test_module_steps_are_paired_per_scene():
    from genie4d_core.semantic4d.evaluate import module_steps

    per_scene = {"baseline": {"1": {"apd_0.3": 50.0, "chamfer_cm": 10.0}, "2": {"apd_0.3": 70.0, "chamfer_cm": 8.0}},
                 "adapter": {"1": {"apd_0.3": 51.0, "chamfer_cm": 9.0}, "2": {"apd_0.3": 69.0, "chamfer_cm": 8.5}},
                 "classical": {"1": {"apd_0.3": 80.0}, "2": {"apd_0.3": 80.0}}}
    steps = module_steps(per_scene)
    assert list(steps) == ["baseline->adapter"]  # only pairs whose two variants were evaluated
    a = steps["baseline->adapter"]["apd_0.3"]
    assert a["per_scene"] == {"1": 1.0, "2": -1.0} and a["mean"] == 0.0 and a["better"] == 1 and a["scenes"] == 2
    assert a["std"] == pytest.approx(np.std([1.0, -1.0], ddof=1))
    c = steps["baseline->adapter"]["chamfer_cm"]
    assert c["mean"] == pytest.approx(-0.25) and c["better"] == 1  # lower Chamfer is better


def test_sequences_are_long_enough_for_the_clips_at_the_presets_frame_rate():
    from genie4d_core.semantic4d.evaluate import EvalConfig

    assert EvalConfig().sequence_s() == 5.0  # 30 Hz: the default clips end at frame 132, within 5 s
    assert EvalConfig(preset="euroc").sequence_s() == pytest.approx(133 / 20.0)  # 20 Hz: longer
