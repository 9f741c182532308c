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
