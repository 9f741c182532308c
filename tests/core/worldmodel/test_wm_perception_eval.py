"""The world model on perception output: the evaluation runs the semantic-4D runner and the world-model runner over a
rendered sequence; the ground-truth-points path must associate every inferred action with its own object."""
import numpy as np
import pytest

from genie4d_core.errors import ConfigError
from genie4d_core.worldmodel.model import WorldModel
from genie4d_core.worldmodel.perception_eval import PerceptionEvalConfig, _gt_observation, evaluate_on_perception
from genie4d_core.worldmodel.train import preset_config, save_checkpoint


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    cfg = preset_config("tiny")
    return save_checkpoint(tmp_path_factory.mktemp("wm") / "c.pt", WorldModel(cfg.model), cfg, {})


def test_both_paths_are_scored_and_the_true_points_associate_exactly(tiny_ckpt):
    res = evaluate_on_perception(str(tiny_ckpt), PerceptionEvalConfig(seeds=(1000,), duration_s=3.0,
                                                                       max_points=2000))
    gt, per = res["ground_truth_points"], res["perception"]
    assert res["steps"] == 16 and res["true_pure_pairs"] > 0  # 3 s at 0.2 s, steps 0..15
    # every true object in the scene is its own group (instance ids): all its pairs inferred, matched, scored
    assert gt["coverage"] == pytest.approx(1.0) and gt["matched_pairs"] == gt["inferred_pairs"]
    assert gt["median_match_distance_m"] < 1e-4 and gt["median_step_ratio"] == pytest.approx(1.0, abs=1e-4)
    assert 0.0 < gt["purity"] <= 1.0 and np.array(gt["confusion_codes_x_actions"]).sum() == gt["scored_pairs"]
    # the 1-step check: every object seen three times in a row (all but the first two steps of each object)
    assert 0 < gt["one_step_pairs"] <= gt["inferred_pairs"] and gt["copy_last_error_k1"] >= 0.0
    assert gt["one_step_improvement_vs_copy_last"] == pytest.approx(
        1.0 - gt["latent_error_k1"] / gt["copy_last_error_k1"]) and gt["hold_still_error_m"] > 0.0
    # perception: whatever it finds is counted; matched pairs never exceed inferred ones
    assert 0 <= per["matched_pairs"] <= per["inferred_pairs"] and 0.0 <= per["coverage"] <= 1.0


def test_gt_observation_layout_and_bad_config(tiny_ckpt):
    from genie4d_core.worldmodel.data import DataConfig, object_trajectories

    trajs = object_trajectories(3, DataConfig(seeds=(3,), duration_s=1.0, n_points=16))
    obs = _gt_observation(trajs, 2)
    assert len(obs) == 16 * len(trajs) and set(np.unique(obs["instance"])) == {o.instance_id for o in trajs}
    assert np.allclose(obs["x"][:16], trajs[0].points_m[2][:, 0])
    for bad in ({"seeds": ()}, {"duration_s": 0.0}, {"match_m": -1.0}):
        with pytest.raises(ConfigError, match="perception evaluation"):
            evaluate_on_perception(str(tiny_ckpt), PerceptionEvalConfig(**bad))


def test_observed_state_keeps_the_newest_finite_slice():
    from genie4d_core.worldmodel.observation import observed_state

    cloud = np.zeros(4, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<f4"), ("label", "u1")])
    cloud["x"] = [1.0, 2.0, np.nan, 4.0]
    cloud["t"] = [-0.2, 0.0, 0.0, 0.0]
    cloud["label"] = [3, 4, 5, 6]
    obs = observed_state(cloud)
    assert obs["x"].tolist() == [2.0, 4.0] and obs["label"].tolist() == [4, 6] and obs.dtype["label"] == np.uint32
    with pytest.raises(ValueError, match="lacks field"):
        observed_state(cloud[["x", "y", "t"]])


def test_observed_state_prefers_the_newest_keyframes_surface():
    from genie4d_core.semantic4d.infer import POINTS4D_DTYPE
    from genie4d_core.worldmodel.observation import observed_state

    cloud = np.zeros(5, POINTS4D_DTYPE)
    cloud["x"] = [1.0, 2.0, 3.0, 4.0, 5.0]
    cloud["t"] = [-0.2, 0.0, 0.0, 0.0, -0.2]
    cloud["track_id"] = [7, 7, 0, 0, 0]  # 0: the surface; an older slice's surface is not the newest
    assert observed_state(cloud)["x"].tolist() == [3.0, 4.0]
    cloud["track_id"] = [7, 7, 8, 9, 9]  # no surface: the newest tracked slice
    assert observed_state(cloud)["x"].tolist() == [2.0, 3.0, 4.0]


def test_eval_cli_on_perception_writes_its_json(tiny_ckpt, tmp_path, capsys):
    import argparse
    import json

    from genie4d_core.cli.world_model import register_eval

    parser = argparse.ArgumentParser()
    register_eval(parser.add_subparsers(dest="stage"))
    js = tmp_path / "p.json"
    args = parser.parse_args(["world-model", "--perception", "--seed", "1000", "--duration-s", "1.2", "--checkpoint",
                              str(tiny_ckpt), "--max-points", "1000", "--json", str(js)])
    assert args.func(args) == 0
    res = json.loads(js.read_text())
    for path in ("perception", "ground_truth_points"):
        assert {"purity", "nmi", "codes_used", "coverage", "scored_pairs", "latent_error_k1", "copy_last_error_k1",
                "one_step_improvement_vs_copy_last"} <= set(res[path])
    assert res["ground_truth_points"]["coverage"] == 1.0 and res["steps"] == 7
    assert "codes used" in (out := capsys.readouterr().out) and "copy-last" in out
    for bad, msg in ((["--seed", "5"], ">= 1000"), (["--source", "euroc"], "tum-dynamic"),
                     (["--stride", "3"], "--stride")):
        a = parser.parse_args(["world-model", "--perception", "--checkpoint", str(tiny_ckpt), *bad])
        with pytest.raises(ConfigError, match=msg):
            a.func(a)
