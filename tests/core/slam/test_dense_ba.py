"""Dense BA on a synthetic window with known poses and depth: converges from perturbed inputs."""
from __future__ import annotations

import numpy as np
import pytest

from genie4d_core.geometry.resample import resize_nearest
from genie4d_core.slam.dense_ba import DenseBA, DenseBAConfig, DenseBAError, _gray
from genie4d_core.synth import generate


@pytest.fixture(scope="module")
def seq():
    return generate("euroc", 0, 8.0, distort=False, resolution_scale=0.5, motion_blur=False)


class _DISProbe:
    """The real OpenCV DIS object of a DenseBA, calling ``on_call(a, b, flow)`` before each ``calc``."""

    def __init__(self, dis, on_call):
        self.dis, self.on_call = dis, on_call

    def calc(self, a, b, flow):
        self.on_call(a, b, flow)
        return self.dis.calc(a, b, flow)


def _gt_depth(seq, k, ba):
    return resize_nearest(seq.render_frame(k, with_image=False).depth_m, (ba.w, ba.h))


def test_converges_from_perturbed_poses_and_depth(seq):
    # Priors as loose as the 1 cm perturbation (the defaults are tighter: VIO poses are better than that).
    ba = DenseBA(seq.camera, DenseBAConfig(window=4, iterations=6, prior_sigma_trans_m=0.01,
                                           prior_sigma_rot_rad=0.005))
    rng = np.random.default_rng(0)
    frames = list(range(100, 140, 10))
    res = None
    init_err, gt_T = [], []
    for k in frames:
        f = seq.render_frame(k)
        gt_T.append(f.T_world_cam)
        T = f.T_world_cam.copy()
        T[:3, 3] += rng.normal(0, 0.01, 3)
        gd = _gt_depth(seq, k, ba)
        d0 = np.where(gd > 0, gd * rng.uniform(0.7, 1.3, gd.shape), 0).astype(np.float32)
        init_err.append(np.median(np.abs(d0[gd > 0] - gd[gd > 0]) / gd[gd > 0]))
        res = ba.add_keyframe(f.t_ns, f.image, T, depth_init_m=d0)
    assert res is not None and res.depth_m.shape == (4, ba.h, ba.w) and len(res.edges) >= 6
    assert res.cost_history[-1] < 0.7 * res.cost_history[0]
    errs = []
    for i, k in enumerate(frames):
        gd = _gt_depth(seq, k, ba)
        ok = (gd > 0) & (res.depth_m[i] > 0)
        # the newest keyframe may keep no depth (its flows are not guided, the check can drop them: README)
        errs.append(np.median(np.abs(res.depth_m[i][ok] - gd[ok]) / gd[ok]) if ok.any() else np.nan)
    print("dense-BA depth median AbsRel init", np.round(init_err, 3), "-> refined", np.round(errs, 3))
    assert np.mean(errs[:-1]) < np.mean(init_err[:-1])
    t_err = [np.linalg.norm(res.T_world_cam[i][:3, 3] - gt_T[i][:3, 3]) for i in range(4)]
    assert max(t_err) < 0.1
    assert np.all((res.confidence >= 0) & (res.confidence <= 1))


def test_rejects_nan_pose(seq):
    ba = DenseBA(seq.camera)
    f = seq.render_frame(0)
    T = f.T_world_cam.copy()
    T[1, 1] = np.nan
    with pytest.raises(DenseBAError, match="finite"):
        ba.add_keyframe(f.t_ns, f.image, T)


def _gt_window(seq, ba, frames):
    """GT poses (T_cam_world), grid depth (n, P) and a flow function built from them (perfect correspondences)."""
    fr = [seq.render_frame(k) for k in frames]
    depth = np.stack([_gt_depth(seq, k, ba).ravel() for k in frames]).astype(np.float64)
    T_cw = np.stack([np.linalg.inv(f.T_world_cam) for f in fr])
    by_t = {f.t_ns: i for i, f in enumerate(fr)}

    def flow(fi, fj, *levels):  # DenseBA._flow with perfect correspondences (any flow levels)
        i, j = by_t[fi["t_ns"]], by_t[fj["t_ns"]]
        g = depth[i]
        T_ji = T_cw[j] @ np.linalg.inv(T_cw[i])
        Xj = (ba._rays * np.where(g > 0, g, 50.0)[:, None]) @ T_ji[:3, :3].T + T_ji[:3, 3]
        p = Xj[:, :2] / Xj[:, 2:3] * ba.K[[0, 1], [0, 1]] + ba.K[:2, 2]
        ok = (g > 0) & (Xj[:, 2] > 0.1) & (p[:, 0] >= 0) & (p[:, 0] <= ba.w - 1) & (p[:, 1] >= 0) & \
            (p[:, 1] <= ba.h - 1)
        return p - ba._uv, ok.astype(np.float64)

    return fr, depth, T_cw, flow


@pytest.mark.parametrize("gate_px, expect_good", [(3.0, True), (0.0, False)])
def test_outlier_gate_ignores_consistent_but_wrong_flow(seq, gate_px, expect_good):
    """One edge's flow is shifted by 6 px on a block of pixels (what DIS does between distant keyframes): with the gate
    the block's depth stays at the truth; with Huber alone it is pulled off."""
    ba = DenseBA(seq.camera, DenseBAConfig(window=4, frame_gap=3, iterations=6, outlier_px=gate_px,
                                           consistency_rel=0.0))  # the gate alone
    frames = [100, 104, 108, 112]  # keyframe 0 is seen by 3 edges, one of them corrupted
    fr, depth, _, flow = _gt_window(seq, ba, frames)
    block = np.zeros((ba.h, ba.w), bool)
    block[ba.h // 4:ba.h // 2, ba.w // 4:ba.w // 2] = True
    block = block.ravel()

    def corrupted(fi, fj, *levels):
        f, w = flow(fi, fj)
        if fi["t_ns"] == fr[0].t_ns and fj["t_ns"] == fr[1].t_ns:
            f = f.copy()
            f[block, 0] += 6.0
        return f, w

    ba._flow = corrupted
    res = None
    for f, k in zip(fr, frames, strict=True):
        res = ba.add_keyframe(f.t_ns, f.image, f.T_world_cam, depth_init_m=_gt_depth(seq, k, ba) * 1.1)
    gd = depth[0]
    ok = block & (gd > 0) & (res.depth_m[0].ravel() > 0)
    err = np.median(np.abs(res.depth_m[0].ravel()[ok] - gd[ok]) / gd[ok])
    print(f"gate {gate_px} px: median AbsRel in the corrupted block {err:.3f}")
    assert (err < 0.02) == expect_good


def test_consistency_filter_drops_depth_the_window_disagrees_with(seq):
    ba = DenseBA(seq.camera, DenseBAConfig(consistency_rel=0.05, consistency_min_views=2))
    _, depth, T_cw, _ = _gt_window(seq, ba, [100, 104, 108, 112])
    bad = depth.copy()
    block = np.zeros((ba.h, ba.w), bool)
    block[ba.h // 3:2 * ba.h // 3, ba.w // 3:2 * ba.w // 3] = True
    bad[1, block.ravel()] *= 1.3
    out = ba._consistent(bad, T_cw)
    assert np.all(out[1, block.ravel()] == 0)  # the wrong block is removed ...
    good = (depth[1] > 0) & ~block.ravel()
    assert (out[1][good] > 0).mean() > 0.5  # ... most of the rest of that keyframe survives
    np.testing.assert_array_equal(out[out > 0], bad[out > 0])  # kept depths are unchanged


def test_dis_flow_runs_once_per_ordered_pair(seq):
    """Edges (i, j) and (j, i) need the same two raw flows (forward and backward check): each ordered keyframe pair
    is computed once per window, and the cache forgets keyframes that left the window."""
    import cv2

    ba = DenseBA(seq.camera, DenseBAConfig(window=3, iterations=1, flow_guided=False))
    calls = []
    ba._dis = _DISProbe(ba._dis, lambda a, b, flow: calls.append((a.tobytes().__hash__(), b.tobytes().__hash__())))
    for k in (100, 104, 108, 112):
        f = seq.render_frame(k)
        ba.add_keyframe(f.t_ns, f.image, f.T_world_cam)
    assert len(calls) == len(set(calls))  # never the same ordered pair twice
    live = {id(f) for f in ba._frames}
    assert ba._dis_cache and all(i in live and j in live for i, j in ba._dis_cache)
    fi, fj = ba._frames[0], ba._frames[1]
    np.testing.assert_array_equal(ba._dis_flow(fi, fj), cv2.DISOpticalFlow_create(ba.config.dis_preset).calc(
        fi["gray"][0], fj["gray"][0], None))


def test_guided_flow_starts_from_the_predicted_flow(seq):
    """flow_guided (default): DIS for an edge i→j starts from the flow that frame i's solved depth and the poses
    predict; the newest keyframe's own edges (depth not solved yet) start from zero."""
    ba = DenseBA(seq.camera, DenseBAConfig(window=3, iterations=1))
    assert DenseBAConfig().flow_guided
    inits = []
    ba._dis = _DISProbe(ba._dis, lambda a, b, flow: inits.append((a.tobytes(), None if flow is None else flow.copy())))
    for k in (100, 104):
        f = seq.render_frame(k)
        ba.add_keyframe(f.t_ns, f.image, f.T_world_cam)
    assert [flow is None for _, flow in inits] == [True, True]  # neither keyframe was solved before
    f0, f1 = ba._frames
    inits.clear()
    f = seq.render_frame(108)
    ba.add_keyframe(f.t_ns, f.image, f.T_world_cam)
    by_source = {}
    for a, flow in inits:
        by_source.setdefault(a, []).append(flow)
    f2 = ba._frames[-1]
    assert all(flow is None for flow in by_source[f2["gray"][0].tobytes()])  # the newest: from zero
    old = [flow for src in (f0, f1) for flow in by_source.get(src["gray"][0].tobytes(), [])]
    assert old and all(flow is not None and flow.shape == (ba.fh, ba.fw, 2) and np.isfinite(flow).all()
                       for flow in old)
    assert np.abs(old[0]).max() > 1.0  # the camera moved: a real prediction, not zeros


def test_guided_flow_holds_over_a_wide_baseline(seq):
    """Between keyframes 0.5 s apart (median flow ~40 px at this size) DIS from zero goes wrong by many pixels; started
    from the flow that a depth with ±20 % error predicts, it stays near the true flow."""
    ba = DenseBA(seq.camera, DenseBAConfig(flow_downscale=1))
    rng = np.random.default_rng(0)
    fr = [seq.render_frame(k) for k in (100, 110)]
    gd = [_gt_depth(seq, k, ba).ravel() for k in (100, 110)]
    fs = [{"gray": ba._dis_inputs(f.image), "T_cw": np.linalg.inv(f.T_world_cam), "rho": 1 / np.where(g > 0, g, 3.0)}
          for f, g in zip(fr, gd, strict=True)]
    true = ba._predicted_flow(fs[0], fs[1])
    noisy = dict(fs[0], rho=fs[0]["rho"] * rng.uniform(0.8, 1.2, fs[0]["rho"].shape))
    valid = resize_nearest(fr[0].depth_m, (ba.fw, ba.fh)) > 0

    def epe(flow):
        return float(np.median(np.linalg.norm(flow - true, axis=2)[valid]))

    from_zero = epe(ba._dis.calc(fs[0]["gray"][0], fs[1]["gray"][0], None))
    guided = epe(ba._dis.calc(fs[0]["gray"][0], fs[1]["gray"][0], ba._predicted_flow(noisy, fs[1])))
    print(f"median end-point error vs the true flow: DIS from zero {from_zero:.2f} px, guided {guided:.2f} px")
    assert guided < 0.5 * from_zero


def _two_frame_problem(seq, seed: int):
    """Two keyframes at their true poses with random inverse depths and random flow targets: (ba, T_cw (2, 4, 4),
    rho (2, P), edges both ways, targets (2, 2, P), the random generator)."""
    ba = DenseBA(seq.camera, DenseBAConfig())
    rng = np.random.default_rng(seed)
    fr = [seq.render_frame(k) for k in (100, 106)]
    T_cw = np.stack([np.linalg.inv(f.T_world_cam) for f in fr])
    P = ba.h * ba.w
    rho = 1.0 / rng.uniform(2.0, 6.0, (2, P))
    targets = rng.normal(0, 5, (2, 2, P)) + ba._uv.T[None]
    return ba, T_cw, rho, np.array([[0, 1], [1, 0]]), targets, rng


def test_jacobians_match_finite_differences(seq):
    """The closed-form ∂r/∂ξ_j, ∂r/∂ξ_i = −(∂r/∂ξ_j) Ad(T_ji) and ∂r/∂ρ_i of the solver against central differences of
    the residual (left perturbation exp(ξ) · T_cam_world, ξ = (v, ω))."""
    from genie4d_core.slam.dense_ba import _se3_left_update

    ba, T_cw, rho, edges, targets, rng = _two_frame_problem(seq, 3)
    P = ba.h * ba.w
    wflow = np.ones((2, P))
    r, _, Jj, Ad, Jr, _ = ba._linearise(edges, targets, wflow, T_cw, rho)
    px = rng.choice(P, 40, replace=False)
    eps = 1e-6
    for e, (i, j) in enumerate(edges):
        Ji = -np.einsum("acp,ab->bcp", Jj[e], Ad[e])  # (6, 2, P)
        for k in range(6):
            xi = np.zeros(6)
            xi[k] = eps
            for frame, J in ((j, Jj[e]), (i, Ji)):
                Tp, Tm = T_cw.copy(), T_cw.copy()
                Tp[frame] = _se3_left_update(T_cw[frame], xi)
                Tm[frame] = _se3_left_update(T_cw[frame], -xi)
                rp = ba._linearise(edges[e:e + 1], targets[e:e + 1], wflow[e:e + 1], Tp, rho)[0][0]
                rm = ba._linearise(edges[e:e + 1], targets[e:e + 1], wflow[e:e + 1], Tm, rho)[0][0]
                np.testing.assert_allclose(J[k][:, px], ((rp - rm) / (2 * eps))[:, px], rtol=1e-4, atol=1e-4)
        rp_, rm_ = rho.copy(), rho.copy()
        rp_[i] += eps
        rm_[i] -= eps
        rp = ba._linearise(edges[e:e + 1], targets[e:e + 1], wflow[e:e + 1], T_cw, rp_)[0][0]
        rm = ba._linearise(edges[e:e + 1], targets[e:e + 1], wflow[e:e + 1], T_cw, rm_)[0][0]
        np.testing.assert_allclose(Jr[e][:, px], ((rp - rm) / (2 * eps))[:, px], rtol=1e-4, atol=1e-3)
    assert np.isfinite(r).all()


def test_consistency_votes_match_a_per_pair_loop(seq):
    """The all-pairs vectorised filter against the plain definition: a pixel of keyframe i is kept when, moved into
    at least ``consistency_min_views`` other keyframes j, its depth there agrees with j's within ``consistency_rel``."""
    ba = DenseBA(seq.camera, DenseBAConfig(consistency_rel=0.05, consistency_min_views=2))
    _, depth, T_cw, _ = _gt_window(seq, ba, [100, 103, 106, 109, 112])
    rng = np.random.default_rng(5)
    noisy = depth * rng.uniform(0.93, 1.07, depth.shape) * (rng.random(depth.shape) > 0.2)
    n, P = noisy.shape
    votes = np.zeros((n, P), int)
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            X = ba._rays * noisy[i][:, None]
            T = T_cw[j] @ np.linalg.inv(T_cw[i])
            Xj = X @ T[:3, :3].T + T[:3, 3]
            for p in range(P):
                z = Xj[p, 2]
                if noisy[i, p] <= 0 or z <= 0.05:
                    continue
                u = int(np.rint(Xj[p, 0] / z * ba.K[0, 0] + ba.K[0, 2]))
                v = int(np.rint(Xj[p, 1] / z * ba.K[1, 1] + ba.K[1, 2]))
                if 0 <= u < ba.w and 0 <= v < ba.h:
                    d = noisy[j, v * ba.w + u]
                    votes[i, p] += d > 0 and abs(z - d) <= 0.05 * d
    expect = np.where(votes >= 2, noisy, 0.0)
    out = ba._consistent(noisy, T_cw)
    np.testing.assert_array_equal(out, expect)
    assert 0 < (out > 0).sum() < (noisy > 0).sum()  # the check keeps some and drops some


def test_last_evaluation_skips_pose_jacobians_only(seq):
    ba, T_cw, rho, edges, targets, _ = _two_frame_problem(seq, 4)
    P = ba.h * ba.w
    full = ba._linearise(edges, targets, np.ones((2, P)), T_cw, rho, gate=True)
    lean = ba._linearise(edges, targets, np.ones((2, P)), T_cw, rho, gate=True, pose_jacobians=False)
    assert lean[2] is None and lean[3] is None
    for a, b in zip(full[:2] + full[4:], lean[:2] + lean[4:], strict=True):
        np.testing.assert_array_equal(a, b)


def test_dis_refinement_iterations_and_gap_only_edges(seq):
    ba = DenseBA(seq.camera, DenseBAConfig(dis_refine_iters=1, frame_gap=1, min_overlap=float("inf"), iterations=1))
    assert ba._dis.getVariationalRefinementIterations() == 1
    assert DenseBA(seq.camera, DenseBAConfig())._dis.getVariationalRefinementIterations() == 5  # MEDIUM's
    for k in (100, 103, 106, 109):
        f = seq.render_frame(k)
        res = ba.add_keyframe(f.t_ns, f.image, f.T_world_cam)
    assert sorted(map(tuple, res.edges)) == [(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)]  # neighbours only
    with pytest.raises(DenseBAError, match="invalid DenseBAConfig"):
        DenseBA(seq.camera, DenseBAConfig(dis_refine_iters=-1))


def test_dis_patch_stride_and_gradient_iterations_reach_the_flow(seq):
    preset = DenseBA(seq.camera, DenseBAConfig())._dis
    assert (preset.getPatchStride(), preset.getGradientDescentIterations()) == (3, 25)  # MEDIUM's
    ba = DenseBA(seq.camera, DenseBAConfig(dis_patch_stride=4, dis_grad_iters=12))
    assert (ba._dis.getPatchStride(), ba._dis.getGradientDescentIterations()) == (4, 12)
    a, b = (_gray(seq.render_frame(k).image) for k in (100, 102))
    np.testing.assert_array_equal(ba._dis.calc(a, b, None), ba._dis.calc(a, b, None))
    assert not np.array_equal(ba._dis.calc(a, b, None), preset.calc(a, b, None))  # the settings change the flow
    for bad in ({"dis_patch_stride": 0}, {"dis_grad_iters": 0}):
        with pytest.raises(DenseBAError, match="invalid DenseBAConfig"):
            DenseBA(seq.camera, DenseBAConfig(**bad))


def test_covisibility_pairs_get_their_own_flow_resolution(seq):
    """covis_flow_downscale: of a pair more than frame_gap apart, the DIS call from the older keyframe to the newer
    runs at that resolution (its own DIS object), the newer one's own flow and the neighbours' at flow_downscale;
    unset, every call runs at flow_downscale."""

    def run(cfg):
        ba = DenseBA(seq.camera, cfg)
        sizes: dict[str, list] = {"near": [], "covis": []}

        def record(name):  # the input size of each call
            def on_call(a, b, flow):
                assert a.shape == b.shape and (flow is None or flow.shape[:2] == a.shape)
                sizes[name].append(a.shape)
            return on_call

        ba._dis = _DISProbe(ba._dis, record("near"))
        if ba._dis_covis is not None:
            ba._dis_covis = _DISProbe(ba._dis_covis, record("covis"))
        for k in (100, 104, 108, 112):
            f = seq.render_frame(k)
            res = ba.add_keyframe(f.t_ns, f.image, f.T_world_cam)
        return ba, res, sizes

    base = dict(window=4, frame_gap=1, min_overlap=0.1, iterations=2, flow_downscale=1)
    ba, res, sizes = run(DenseBAConfig(**base, covis_flow_downscale=2))
    far = [(i, j) for i, j in res.edges if abs(i - j) > 1]
    assert far  # the window has co-visibility edges
    fine, coarse = (ba.fh, ba.fw), (round(seq.camera.height / 2), round(seq.camera.width / 2))
    assert sizes["near"] and set(sizes["near"]) == {fine}
    assert set(sizes["covis"]) == {coarse}
    index = {id(f): k for k, f in enumerate(ba._frames)}
    for (a, b), flow in ba._dis_cache.items():  # the window's raw flows, by direction
        assert flow.shape[:2] == (coarse if index[b] - index[a] > 1 else fine), (index[a], index[b])
    assert np.isfinite(res.T_world_cam).all() and (res.depth_m > 0).any()
    _, _, sizes_one = run(DenseBAConfig(**base))
    assert not sizes_one["covis"] and set(sizes_one["near"]) == {fine}
    with pytest.raises(DenseBAError, match="invalid DenseBAConfig"):
        DenseBA(seq.camera, DenseBAConfig(covis_flow_downscale=0))


def test_dense_ba_runs_its_flow_and_solve_with_one_blas_thread():
    from threadpoolctl import threadpool_limits

    from genie4d_core.blas import blas_thread_counts

    seq = generate("euroc", 0, 2.0, distort=False, resolution_scale=0.25, motion_blur=False)
    ba = DenseBA(seq.camera, DenseBAConfig(window=3, iterations=1))
    seen: list[list[int]] = []
    ba._dis = _DISProbe(ba._dis, lambda a, b, flow: seen.append(blas_thread_counts()))  # BLAS threads at each call
    with threadpool_limits(limits=2, user_api="blas"):
        for k in (10, 14, 18):
            f = seq.render_frame(k)
            res = ba.add_keyframe(f.t_ns, f.image, f.T_world_cam)
        assert res is not None and np.isfinite(res.T_world_cam).all()
        assert seen and all(counts == [1] * len(counts) for counts in seen)
        assert all(n == 2 for n in blas_thread_counts())  # restored for the caller


@pytest.mark.parametrize("radius", [1, 2])
def test_discontinuity_filter_drops_both_sides_of_a_depth_step_only(seq, radius):
    ba = DenseBA(seq.camera, DenseBAConfig(edge_rel=0.1, edge_px=radius))
    h, w = ba.h, ba.w
    d = np.full((h, w), 2.0)
    d[:, w // 2:] = 4.0  # a step between columns w/2 - 1 and w/2
    d *= np.random.default_rng(0).uniform(0.98, 1.02, d.shape)  # noise below the threshold
    d[5, 5] = 0.0  # an unknown pixel is no discontinuity
    out = ba._drop_discontinuities(d.reshape(1, -1)).reshape(h, w)
    dropped = (out == 0) & (d > 0)
    cols = np.nonzero(dropped.any(0))[0]
    assert cols.tolist() == list(range(w // 2 - radius, w // 2 + radius))  # radius columns on each side
    assert dropped[:, cols].all()
    np.testing.assert_array_equal(out[~dropped], d[~dropped])
    assert DenseBAConfig().edge_rel == 0.0  # off by default
    for bad in ({"edge_rel": -0.1}, {"edge_rel": float("nan")}, {"edge_px": 0}):
        with pytest.raises(DenseBAError, match="invalid DenseBAConfig"):
            DenseBA(seq.camera, DenseBAConfig(**bad))
