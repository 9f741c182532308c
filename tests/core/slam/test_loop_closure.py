"""Loop closure: the vocabulary and the keyframe database, the 4-DoF pose graph on an injected drift, and the loop
closer on rendered keyframes of a revisiting motion (true loops accepted with the ground truth's relative pose) and on
the same images placed where the odometry says they are elsewhere (look-alike places: refused)."""
from __future__ import annotations

import numpy as np
import pytest

from genie4d_core.config.loop_closure import LoopClosureConfig
from genie4d_core.geometry import make_T, quat_xyzw_to_matrix
from genie4d_core.slam.loop import (
    DEFAULT_VOCABULARY,
    LoopCloser,
    PlaceDatabase,
    PoseGraph4Dof,
    Vocabulary,
    bow_score,
    relative_4dof,
    train_vocabulary,
    yaw_of,
)
from genie4d_core.slam.loop.pose_graph import EdgeNoise, rot_z


def test_vocabulary_training_bags_and_file_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(0)
    centres = rng.integers(0, 256, (16, 32), dtype=np.uint8)
    images = []
    for _i in range(40):  # each image: noisy copies of a few centres (flip ~8 of 256 bits)
        picks = centres[rng.integers(0, 16, 50)]
        flips = np.packbits(rng.random((50, 256)) < 0.03, axis=1)
        images.append(np.bitwise_xor(picks, flips))
    vocab = train_vocabulary(images, n_words=16, iterations=6, seed=0)
    assert vocab.size == 16 and np.all(vocab.idf > 0)
    ids, w = vocab.bow(images[0])
    assert np.all(np.diff(ids) > 0) and w.sum() == pytest.approx(1.0)
    assert bow_score((ids, w), (ids, w)) == pytest.approx(1.0)
    assert bow_score((ids, w), vocab.bow(images[1])) < 1.0
    vocab.save(tmp_path / "v.npz")
    again = Vocabulary.load(tmp_path / "v.npz")
    assert np.array_equal(again.words, vocab.words) and np.allclose(again.idf, vocab.idf)
    (tmp_path / "bad.npz").write_bytes(b"not a vocabulary")
    with pytest.raises(ValueError, match="not a genie4d place vocabulary"):
        Vocabulary.load(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="cannot make"):
        train_vocabulary(images[:1], n_words=1000)


def test_shipped_vocabulary_loads() -> None:
    v = Vocabulary.load(DEFAULT_VOCABULARY)
    assert v.size == 1024 and v.words.dtype == np.uint8


def test_database_ranks_the_same_place_first_and_respects_max_key() -> None:
    rng = np.random.default_rng(1)
    db = PlaceDatabase(64)
    bags = []
    for k in range(200):
        ids = np.unique(rng.integers(0, 64, 20))
        w = rng.random(len(ids))
        bags.append((ids, w / w.sum()))
        db.add(k, bags[-1])
    best = db.query(bags[150], top=3)
    assert best[0][0] == 150 and best[0][1] == pytest.approx(1.0) and len(best) == 3
    assert all(k <= 100 for k, _ in db.query(bags[150], max_key=100, top=5))
    assert db.query((np.zeros(0, np.int64), np.zeros(0))) == []
    with pytest.raises(ValueError, match="keys must increase"):
        db.add(5, bags[0])


def test_yaw_and_relative_4dof() -> None:
    R = rot_z(0.7) @ make_T(np.eye(3), np.zeros(3))[:3, :3]
    assert yaw_of(R) == pytest.approx(0.7)
    tilt = quat_xyzw_to_matrix(np.array([0.05, -0.03, 0.0, 1.0]) / np.linalg.norm([0.05, -0.03, 0.0, 1.0]))
    Ta, Tb = make_T(rot_z(0.3) @ tilt, np.array([1.0, 2.0, 0.5])), make_T(rot_z(0.5), np.array([2.0, 2.0, 0.7]))
    rel = relative_4dof(Ta, Tb)
    assert rel[3] == pytest.approx(0.2, abs=1e-3)
    assert np.allclose(rot_z(yaw_of(Ta[:3, :3])) @ rel[:3], Tb[:3, 3] - Ta[:3, 3])


def test_shift_4dof_carries_one_pose_onto_another() -> None:
    from genie4d_core.slam.loop.pose_graph import shift_4dof

    T_from = make_T(quat_xyzw_to_matrix(np.array([0.1, -0.05, 0.3, 0.95]) / np.linalg.norm([0.1, -0.05, 0.3, 0.95])),
                    np.array([1.0, 2.0, 0.5]))
    G_true = make_T(rot_z(np.radians(40.0)), np.array([-3.0, 0.5, 0.2]))
    G = shift_4dof(G_true @ T_from, T_from)
    assert np.allclose(G, G_true, atol=1e-9)
    assert np.allclose(G @ T_from, G_true @ T_from, atol=1e-9)


def test_pose_graph_removes_an_injected_drift() -> None:
    """A 20 m square driven twice around; the odometry drifts in yaw (0.5 deg/m) and in height; one loop edge at the
    return to the start pulls the end back."""
    truth, odom = [], []
    yaw_err = z_err = 0.0
    p_odom, _yaw_odom = np.zeros(3), 0.0
    corners = [(5.0, 0.0), (5.0, 5.0), (0.0, 5.0), (0.0, 0.0)]
    pos = np.zeros(3)
    yaw = 0.0
    steps = []
    for cx, cy in corners:
        while np.linalg.norm(pos[:2] - (cx, cy)) > 1e-6:
            d = np.array([cx, cy]) - pos[:2]
            step = d / np.linalg.norm(d) * min(0.5, np.linalg.norm(d))
            steps.append((step, np.arctan2(step[1], step[0])))
            pos = pos + np.array([step[0], step[1], 0.0])
    pos = np.zeros(3)
    for step, heading in steps:
        pos = pos + np.array([step[0], step[1], 0.0])
        truth.append(make_T(rot_z(heading), pos.copy()))
        # odometry: the same step seen through a yaw that drifts by 0.5 deg per metre, and a height drift
        prev_heading = yaw
        yaw = heading
        yaw_err += np.radians(0.5) * np.linalg.norm(step)
        z_err += 0.002
        p_odom = p_odom + rot_z(yaw_err) @ np.array([step[0], step[1], 0.0])
        odom.append(make_T(rot_z(heading + yaw_err), p_odom + np.array([0.0, 0.0, z_err])))
        del prev_heading
    g = PoseGraph4Dof()
    for k, T in enumerate(odom):
        g.add_node(k, T)
        if k:
            g.add_odometry(k - 1, k, EdgeNoise(0.02, 0.02, 0.005))
    end_error_before = np.linalg.norm(odom[-1][:3, 3] - truth[-1][:3, 3])
    T_first_last = np.linalg.inv(truth[0]) @ truth[-1]  # what a place match at the start would measure
    g.add_loop(0, len(odom) - 1, T_first_last, EdgeNoise(0.01, 0.01, 0.002))
    g.optimise()
    end = g.corrected[len(odom) - 1]
    assert end_error_before > 0.5
    assert np.linalg.norm(end[:3, 3] - truth[-1][:3, 3]) < 0.1 * end_error_before
    M = g.map_from_odom_latest()
    assert np.allclose(M[:3, :3], rot_z(yaw_of(M[:3, :3])), atol=1e-9)  # a yaw and a translation only
    assert np.allclose(M @ odom[-1], end)


@pytest.fixture(scope="module")
def revisit_keyframes():
    """Rendered keyframes (every 0.25 s) of 20 s of the euroc preset's oscillating default motion, with landmarks from
    the rendered depth: (camera, [(t_ns, image, T_world_body, lm_px, lm_world)])."""
    import cv2

    from genie4d_core.slam.frontend import undistort_points
    from genie4d_core.synth import generate

    seq = generate("euroc", 3, 20.0)
    T_bc = np.asarray(seq.camera.T_body_cam, float)
    frames = []
    times = seq.frame_times_ns()
    for index in range(0, len(times), 5):
        f = seq.render_frame(index)
        corners = cv2.goodFeaturesToTrack(f.image, 250, 0.01, 15)
        px = corners.reshape(-1, 2).astype(float)
        z = f.depth_m[px[:, 1].astype(int), px[:, 0].astype(int)].astype(float)
        ok = z > 0.2
        n = undistort_points(seq.camera, px[ok])
        pc = np.column_stack([n * z[ok, None], z[ok]])
        pw = pc @ f.T_world_cam[:3, :3].T + f.T_world_cam[:3, 3]
        frames.append((f.t_ns, f.image, f.T_world_cam @ np.linalg.inv(T_bc), px[ok], pw))
    return seq.camera, frames


def _drifted(frames, drift_mps: float, jump_m: float = 0.0, jump_after_s: float = 1e9):
    """The keyframes with an odometry that drifts along x (and optionally jumps by ``jump_m`` after a time): the
    landmarks drift with the pose that triangulated them."""
    t0 = frames[0][0]
    out = []
    for t, img, T, px, pw in frames:
        t_s = (t - t0) * 1e-9
        off = np.array([drift_mps * t_s + (jump_m if t_s > jump_after_s else 0.0), 0.0, 0.0])
        T2 = T.copy()
        T2[:3, 3] += off
        out.append((t, img, T2, px, pw + off))
    return out


def test_loop_closer_accepts_revisits_and_refuses_look_alikes(revisit_keyframes) -> None:
    from genie4d_core.slam.evaluate import false_loops
    from genie4d_core.types import PoseSample

    camera, frames = revisit_keyframes
    cfg = LoopClosureConfig(min_age_s=5.0)
    truth = [PoseSample(t, T[:3, 3], __import__("genie4d_core.geometry", fromlist=["x"]).matrix_to_quat_xyzw(T[:3, :3]))
             for t, _, T, _, _ in frames]

    closer = LoopCloser(camera, cfg)
    for kf in _drifted(frames, 0.01):
        closer.add_keyframe(*kf)
    assert closer.stats.accepted >= 1, closer.report()
    assert false_loops(closer.events, truth) == 0
    # the correction undoes the drift: the last keyframe lands nearer the truth than the odometry put it
    _t_last, T_last = closer.corrected_keyframes()[-1]
    odom_last = _drifted(frames, 0.01)[-1][2]
    assert np.linalg.norm(T_last[:3, 3] - frames[-1][2][:3, 3]) < 0.6 * np.linalg.norm(
        odom_last[:3, 3] - frames[-1][2][:3, 3])

    # The same images, but the odometry says everything after 6 s happens 3 m away (a repeated place elsewhere):
    # loops within either part are fine, a loop across the jump would imply a correction no drift explains. With
    # the search radius opened to the whole image (unguided matching), the drift bound alone must refuse them.
    t_jump = frames[0][0] + int(6.0 * 1e9)
    for radius in (cfg.guided_radius_px, 1e4):
        lookalike = LoopCloser(camera, LoopClosureConfig(min_age_s=5.0, guided_radius_px=radius))
        for kf in _drifted(frames, 0.0, jump_m=3.0, jump_after_s=6.0):
            lookalike.add_keyframe(*kf)
        across = [e for e in lookalike.events if e.match_t_ns <= t_jump < e.t_ns]
        assert not across, (radius, lookalike.report())
    assert lookalike.stats.rejected.get("drift bound", 0) > 0, lookalike.report()


def test_train_place_vocabulary_cli(tmp_path) -> None:
    import subprocess
    import sys

    out = tmp_path / "vocab.npz"
    cmd = [sys.executable, "-m", "genie4d_core.cli", "train", "place-vocabulary", "--out", str(out), "--presets",
           "euroc", "--seeds", "500", "--duration", "1.0", "--every", "4", "--words", "64", "--quiet"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert Vocabulary.load(out).size == 64 and "64 words" in proc.stdout
    bad = subprocess.run([*cmd, "--seeds", "3"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "evaluation seeds" in bad.stderr


def _moved(frames, T_new_old: np.ndarray):
    """The keyframes as a VIO in another frame would report them: poses and landmarks moved by ``T_new_old``."""
    return [(t, img, T_new_old @ T, px, pw @ T_new_old[:3, :3].T + T_new_old[:3, 3]) for t, img, T, px, pw in frames]


def test_a_lost_segment_is_matched_without_guidance_and_rejoins_the_map(revisit_keyframes) -> None:
    """After 8 s the VIO loses track and its new segment starts 4 m and 35 deg off (where it anchored, not where the
    camera is): no drift bound applies across a lost segment, so the new segment is matched to the old keyframes
    without guidance, joins the first frame (one frame again) and lands where the truth is."""
    camera, frames = revisit_keyframes
    t_loss = frames[0][0] + int(8.0 * 1e9)
    off = make_T(rot_z(np.radians(35.0)), np.array([4.0, -1.0, 0.3]))
    before = [f for f in frames if f[0] < t_loss]
    after = _moved([f for f in frames if f[0] >= t_loss], off)
    closer = LoopCloser(camera, LoopClosureConfig(min_age_s=5.0))
    for kf in before:
        closer.add_keyframe(*kf, segment=0)
    assert closer.frames == 1
    for kf in after:
        closer.add_keyframe(*kf, segment=1)
    assert closer.frames == 1 and closer.localised, closer.report()
    assert closer.joins and closer.joins[0].segment == 1 and closer.joins[0].shift_m > 2.0
    truth = {t: T for t, _, T, _, _ in frames}
    late = [(t, T) for t, T in closer.corrected_keyframes() if t >= closer.joins[0].t_ns]
    err = [np.linalg.norm(T[:3, 3] - truth[t][:3, 3]) for t, T in late]
    assert late and max(err) < 0.1, err
    # Without the segment change the same jump is a look-alike the drift bound refuses (the test above).


def test_place_map_round_trip_and_localisation(revisit_keyframes, tmp_path) -> None:
    """A map saved from the first 10 s; a new run over the last 10 s in a frame of its own (its VIO started elsewhere)
    loads it, localises, and its keyframes land in the map's frame; a corrupt folder or another vocabulary is
    refused with a clear error."""
    from genie4d_core.errors import ConfigError
    from genie4d_core.slam.loop.place_map import read_place_map

    camera, frames = revisit_keyframes
    t_half = frames[0][0] + int(10.0 * 1e9)
    cfg = LoopClosureConfig(min_age_s=5.0)
    first = LoopCloser(camera, cfg)
    for kf in (f for f in frames if f[0] < t_half):
        first.add_keyframe(*kf)
    n = first.save_map(tmp_path / "map", {"note": "test"})
    saved = read_place_map(tmp_path / "map")
    assert n == len(saved.keyframes) == sum(1 for f in frames if f[0] < t_half) and saved.meta["note"] == "test"

    second = LoopCloser(camera, cfg)
    assert second.load_map(tmp_path / "map") == n and not second.localised
    off = make_T(rot_z(np.radians(-60.0)), np.array([-2.0, 5.0, 0.0]))
    for kf in _moved([f for f in frames if f[0] >= t_half], off):
        second.add_keyframe(*kf)
    assert second.localised and second.frames == 1, second.report()
    assert len(second.corrected_keyframes()) == sum(1 for f in frames if f[0] >= t_half)  # this run's only
    truth = {t: T for t, _, T, _, _ in frames}
    t_loc = second.joins[0].t_ns
    err = [np.linalg.norm(T[:3, 3] - truth[t][:3, 3]) for t, T in second.corrected_keyframes() if t >= t_loc]
    assert max(err) < 0.1, err
    # what a live consumer had: identity before localising, the map's frame after
    live = [(t, M) for t, M in second.causal]
    assert np.allclose(live[0][1], np.eye(4))
    t_last, M_last = live[-1]
    assert np.linalg.norm((M_last @ _moved(frames[-1:], off)[0][2])[:3, 3] - truth[t_last][:3, 3]) < 0.1

    with pytest.raises(ValueError, match="before the first keyframe"):
        second.load_map(tmp_path / "map")
    (tmp_path / "map" / "places.npz").write_bytes(b"truncated")
    with pytest.raises(ConfigError, match=r"places\.npz"):
        LoopCloser(camera, cfg).load_map(tmp_path / "map")
    with pytest.raises(ConfigError, match="no such folder"):
        LoopCloser(camera, cfg).load_map(tmp_path / "missing")
    first.save_map(tmp_path / "map2")
    other = train_vocabulary([np.random.default_rng(i).integers(0, 256, (300, 32), dtype=np.uint8) for i in range(3)],
                             n_words=16, iterations=2)
    with pytest.raises(ConfigError, match="another place vocabulary"):
        LoopCloser(camera, cfg, other).load_map(tmp_path / "map2")


def test_pose_graph_refined_odometry_edge_changes_the_solution_not_the_node_pose() -> None:
    g = PoseGraph4Dof()
    T = [make_T(np.eye(3), np.array([float(k), 0.0, 0.0])) for k in range(3)]
    for k, Tk in enumerate(T):
        g.add_node(k, Tk)
        if k:
            g.add_odometry(k - 1, k, EdgeNoise(0.01, 0.01, 0.001))
    assert not g.refine_odometry(0, 2, T[0], T[2])  # no such edge
    assert g.refine_odometry(1, 2, T[1], make_T(np.eye(3), np.array([3.0, 0.0, 0.5])))
    g.optimise()
    np.testing.assert_allclose(g.corrected[2][:3, 3], [3.0, 0.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(g.T_odom[2], T[2])  # corrections still apply to the pose the VIO first gave
    np.testing.assert_allclose(g.map_from_odom(2)[:3, 3], [1.0, 0.0, 0.5], atol=1e-6)


def test_refined_landmarks_make_loops_measure_the_revisit_better(revisit_keyframes) -> None:
    """Each keyframe's landmarks arrive as young estimates (2 % of their depth off along the ray, as after a few
    observations) and the smoother's window later holds them exact. With ``refine_from_window`` the closer keeps
    the refined ones, so its loops measure the true relative pose more precisely than from the young ones."""
    from genie4d_core.slam.estimator import WindowEstimate
    from genie4d_core.slam.loop.pose_graph import relative_4dof

    camera, frames = revisit_keyframes
    rng = np.random.default_rng(5)
    young, truth_T = [], {}
    for k, (t, img, T, px, pw) in enumerate(frames):
        ray = pw - (T @ camera.T_body_cam)[:3, 3]
        noisy = pw + ray * rng.normal(0.0, 0.02, (len(pw), 1))
        ids = np.arange(len(pw), dtype=np.int64) + 1000 * k
        young.append((t, img, T, px, noisy, ids, pw))
        truth_T[k] = T

    def window_after(k: int) -> WindowEstimate:
        ks = range(max(0, k - 4), k + 1)
        ids = np.concatenate([young[j][5] for j in ks])
        pts = np.concatenate([young[j][6] for j in ks])
        return WindowEstimate(np.array([young[j][0] for j in ks], np.int64), np.array([young[j][2] for j in ks]),
                              ids, pts)

    errors = {}
    for refine in (False, True):
        closer = LoopCloser(camera, LoopClosureConfig(min_age_s=5.0, refine_from_window=refine))
        for k, (t, img, T, px, noisy, ids, _) in enumerate(young):
            closer.add_keyframe(t, img, T, px, noisy, lm_ids=ids, window=window_after(k))
        if refine:  # the stored landmarks are the window's, by track id
            kf = closer.keyframes[3]
            np.testing.assert_allclose(kf.lm_world, young[3][6][np.searchsorted(young[3][5], kf.lm_ids)])
        assert closer.events, closer.report()
        errors[refine] = [np.linalg.norm(relative_4dof(np.eye(4), e.T_match_query)[:3]
                                         - relative_4dof(np.eye(4), np.linalg.inv(truth_T[e.match])
                                                         @ truth_T[e.query])[:3]) for e in closer.events]
    # (the fixture's own landmarks carry depth read at the corner's pixel, a few cm off at edges: the floor of both)
    assert np.median(errors[True]) < 0.85 * np.median(errors[False]), errors
