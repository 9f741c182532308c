"""Mapper on synthetic frames with ground-truth poses and depth; export round trips; bad input rejected."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from genie4d_core.errors import Genie4DError
from genie4d_core.geometry.resample import resize_nearest
from genie4d_core.slam.gaussians import (
    GaussianMapper,
    MapperConfig,
    MapperError,
    psnr,
    read_ply,
    to_pointcloud_array,
    write_ply,
)
from genie4d_core.slam.ply import write_ply_arrays
from genie4d_core.synth import generate


@pytest.fixture(scope="module")
def seq():
    return generate("euroc", 0, 3.0, distort=False, resolution_scale=0.25, motion_blur=False, noise_sigma_dn=0.0)


def _mapper(seq, **kw):
    return GaussianMapper(seq.camera, MapperConfig(downscale=2, **kw))


def test_fit_improves_psnr_monotonically(seq):
    m = _mapper(seq, iters_per_keyframe=0, densify_every=0)
    f = seq.render_frame(30)
    m.add_keyframe(f.t_ns, f.image, f.T_world_cam, f.depth_m)
    kf = m.keyframes[-1]
    scores = []
    for n in (0, 10, 10, 20):
        for _ in range(n):
            m.step(kf)
        scores.append(psnr(m.render(f.T_world_cam).color.clamp(0, 1), kf.rgb))
    assert all(b >= a - 0.05 for a, b in itertools.pairwise(scores)), scores
    assert scores[-1] > scores[0] + 1.0, scores


def test_incremental_mapping_renders_held_out_view(seq):
    m = _mapper(seq, iters_per_keyframe=6)
    for k in range(20, 60, 5):
        f = seq.render_frame(k)
        info = m.add_keyframe(f.t_ns, f.image, f.T_world_cam, f.depth_m)
        assert info["gaussians"] == len(m.model) > 0
    f = seq.render_frame(42)  # not a keyframe
    r = m.render(f.T_world_cam)
    gd = resize_nearest(f.depth_m, (m.width, m.height))
    ok = (gd > 0) & (r.alpha.numpy() > 0.5)
    assert ok.mean() > 0.5
    assert np.median(np.abs(r.depth.numpy()[ok] - gd[ok]) / gd[ok]) < 0.1


def test_ply_and_pointcloud_round_trip(seq, tmp_path):
    m = _mapper(seq, iters_per_keyframe=2)
    f = seq.render_frame(30)
    m.add_keyframe(f.t_ns, f.image, f.T_world_cam, f.depth_m)
    path = write_ply(m.model, tmp_path / "map.ply")
    back = read_ply(path)
    for a, b in zip(m.model.params(), back.params(), strict=True):
        torch.testing.assert_close(a.detach().float(), b.detach())
    header = path.read_bytes()[:1000].decode("ascii", "replace")
    assert "property float f_dc_0" in header and "property float rot_3" in header
    # the torch-free writer (the odometry process saves with it) writes the same bytes from plain arrays
    raw = {k: v.numpy().copy() for k, v in m.model.detached().items()}
    assert write_ply_arrays(raw, tmp_path / "raw.ply").read_bytes() == path.read_bytes()
    arr = to_pointcloud_array(m.model)
    assert arr.dtype.names[:5] == ("x", "y", "z", "rgb", "opacity") and len(arr) == len(m.model)
    assert np.all((arr["opacity"] > 0) & (arr["opacity"] < 1))
    np.testing.assert_allclose(arr["rot_w"] ** 2 + arr["rot_x"] ** 2 + arr["rot_y"] ** 2 + arr["rot_z"] ** 2, 1,
                               atol=1e-5)


def test_nan_pose_and_empty_depth_rejected(seq):
    m = _mapper(seq, iters_per_keyframe=1)
    f = seq.render_frame(30)
    m.add_keyframe(f.t_ns, f.image, f.T_world_cam, f.depth_m)
    before = [p.detach().clone() for p in m.model.params()]
    bad = f.T_world_cam.copy()
    bad[0, 3] = np.nan
    with pytest.raises(MapperError, match="NaN"):
        m.add_keyframe(f.t_ns + 1, f.image, bad, f.depth_m)
    with pytest.raises(MapperError, match="empty"):
        m.add_keyframe(f.t_ns + 2, f.image, f.T_world_cam, np.zeros_like(f.depth_m))
    with pytest.raises(Genie4DError, match="rigid"):
        m.add_keyframe(f.t_ns + 3, f.image, f.T_world_cam * 2, f.depth_m)
    assert len(m.keyframes) == 1
    for a, b in zip(before, m.model.params(), strict=True):
        assert torch.equal(a, b.detach())
    fresh = _mapper(seq)
    with pytest.raises(MapperError, match="first keyframe needs a depth"):
        fresh.add_keyframe(f.t_ns, f.image, f.T_world_cam, None)


def test_exposure_learns_the_gain_of_a_darker_keyframe(seq):
    """With ``exposure`` on, a keyframe shown 30 % darker gets a negative log-gain; the colours stay the bright ones."""
    m = _mapper(seq, iters_per_keyframe=0, densify_every=0, exposure=True, lr_exposure=0.02)
    f = seq.render_frame(30)
    m.add_keyframe(f.t_ns, f.image, f.T_world_cam, f.depth_m)
    for _ in range(10):
        m.step(m.keyframes[0])
    dark = (f.image.astype(np.float32) * 0.7).astype(np.uint8)
    m.add_keyframe(f.t_ns + 1, dark, f.T_world_cam, None)
    for _ in itertools.repeat(None, 40):
        for kf in m.keyframes:
            m.step(kf)
    gain_bright, gain_dark = (float(torch.exp(kf.exposure.detach()[0])) for kf in m.keyframes)
    assert gain_dark < 0.85 and gain_dark < gain_bright - 0.1
    off = _mapper(seq, iters_per_keyframe=0, densify_every=0)
    off.add_keyframe(f.t_ns, f.image, f.T_world_cam, f.depth_m)
    off.step()
    assert float(off.keyframes[0].exposure.detach().abs().sum()) == 0.0  # not learnt when the option is off


def test_refine_fits_all_keyframes_with_decaying_rates_and_restores_them(seq):
    m = _mapper(seq, iters_per_keyframe=1)
    frames = [seq.render_frame(k) for k in (20, 30, 40)]
    for f in frames:
        m.add_keyframe(f.t_ns, f.image, f.T_world_cam, f.depth_m)

    def fit() -> float:
        return float(np.mean([psnr(m.render(f.T_world_cam).color.clamp(0, 1), kf.rgb)
                              for f, kf in zip(frames, m.keyframes, strict=True)]))

    before, n, lrs = fit(), len(m.model), dict(m._opt.lrs)
    m.refine(40, final_lr_scale=0.1, densify=False)
    assert len(m.model) == n  # no densification / pruning when asked not to
    assert fit() > before + 0.5
    assert m._opt.lrs == lrs  # the decay is undone afterwards
    with pytest.raises(MapperError, match="final_lr_scale"):
        m.refine(1, final_lr_scale=0.0)
    with pytest.raises(MapperError, match="refine_final_lr_scale"):  # a bad config is refused before any mapping
        _mapper(seq, refine_final_lr_scale=1.5)


def test_fill_depth_takes_the_nearest_measured_depth_within_reach():
    from genie4d_core.slam.gaussians.mapper import fill_depth

    d = torch.zeros(6, 8)
    d[1, 1], d[4, 6] = 2.0, 5.0
    fd, fc = fill_depth(d, None, 3, 0.3)
    assert fd[1, 1] == 2.0 and fc[1, 1] == 1.0 and fd[4, 6] == 5.0  # measured pixels keep value and confidence
    assert fd[1, 4] == 2.0 and fd[4, 3] == 5.0 and fc[1, 4] == pytest.approx(0.3)  # 3 px away: filled, nearest
    assert fd[5, 0] == 0.0 and fc[5, 0] == 0.0  # farther than 3 px from both: still unknown
    conf = torch.where(d > 0, torch.full_like(d, 0.8), torch.zeros_like(d))
    _, fc2 = fill_depth(d, conf, 3, 0.3)
    assert fc2[1, 1] == pytest.approx(0.8) and fc2[1, 4] == pytest.approx(0.3)
    assert torch.equal(fill_depth(torch.zeros(4, 4), None, 3, 0.3)[0], torch.zeros(4, 4))  # nothing to fill from


def test_filled_depth_seeds_where_the_measured_depth_has_holes(seq):
    f = seq.render_frame(0)
    holes = f.depth_m.copy()
    holes[:, (np.arange(holes.shape[1]) // 16) % 4 == 0] = 0.0  # bands of 16 columns unmeasured, at any resampling
    plain, filled = _mapper(seq, iters_per_keyframe=0), _mapper(seq, iters_per_keyframe=0, fill_depth_px=2)
    plain.add_keyframe(f.t_ns, f.image, f.T_world_cam, holes)
    filled.add_keyframe(f.t_ns, f.image, f.T_world_cam, holes)
    assert int((filled.keyframes[0].depth > 0).sum()) > int((plain.keyframes[0].depth > 0).sum())
    assert len(filled.model) >= len(plain.model)
    for bad in ({"fill_depth_px": -1}, {"fill_confidence": 1.5}):
        with pytest.raises(MapperError, match="fill_depth_px"):
            _mapper(seq, **bad)


def test_exposure_at_interpolates_the_keyframes_exposure_in_time(seq):
    """A frame between two keyframes is exposed as the linear blend of theirs (nearest outside their span); colours
    pass unchanged when the option is off."""
    m = _mapper(seq, iters_per_keyframe=0, densify_every=0, exposure=True)
    f = seq.render_frame(30)
    m.add_keyframe(1_000, f.image, f.T_world_cam, f.depth_m)
    m.add_keyframe(3_000, f.image, f.T_world_cam, f.depth_m)
    with torch.no_grad():
        m.keyframes[0].exposure.copy_(torch.tensor([0.0, 0.1]))
        m.keyframes[1].exposure.copy_(torch.tensor([math.log(2.0), -0.1]))
    a, b = m.exposure_at(1_500)
    assert a == pytest.approx(0.25 * math.log(2.0)) and b == pytest.approx(0.05)
    assert m.exposure_at(0) == pytest.approx((0.0, 0.1))  # the nearest keyframe's outside their span
    assert m.exposure_at(9_000) == pytest.approx((math.log(2.0), -0.1))
    c = torch.full((2, 2, 3), 0.25)
    assert torch.allclose(m.expose(c, 3_000), torch.full((2, 2, 3), 0.4))
    off = _mapper(seq, iters_per_keyframe=0, densify_every=0)
    assert off.exposure_at(5) == (0.0, 0.0)
    off.add_keyframe(1_000, f.image, f.T_world_cam, f.depth_m)
    assert off.expose(c, 1_000) is c


@pytest.mark.parametrize("visibility", ["render", "points"])
def test_seeding_skips_what_the_map_covers_and_adds_a_surface_in_front(seq, visibility):
    """The same keyframe twice seeds (almost) nothing the second time; a depth map half a metre nearer seeds again
    (new surface in front). Both visibility tests agree on it."""
    m = _mapper(seq, iters_per_keyframe=0, densify_every=0, seed_visibility=visibility)
    f = seq.render_frame(30)
    first = m.add_keyframe(1_000, f.image, f.T_world_cam, f.depth_m)["seeded"]
    again = m.add_keyframe(2_000, f.image, f.T_world_cam, f.depth_m)["seeded"]
    assert first > 100 and again < 0.1 * first, (first, again)
    nearer = np.where(f.depth_m > 0, 0.5 * f.depth_m, 0.0).astype(np.float32)
    front = m.add_keyframe(3_000, f.image, f.T_world_cam, nearer)["seeded"]
    assert front > 0.8 * first, (first, front)


def test_centre_zbuffer_marks_cells_with_nearby_centres_and_their_nearest_depth(seq):
    m = _mapper(seq, iters_per_keyframe=0, densify_every=0, seed_visibility="points", seed_stride=2)
    f = seq.render_frame(30)
    m.add_keyframe(1_000, f.image, f.T_world_cam, f.depth_m)
    covered, depth = m._centre_zbuffer(m.keyframes[0].T_cam_world)
    assert covered.shape == depth.shape == (m.height, m.width)
    known = m.keyframes[0].depth > 0
    assert covered[known].float().mean() > 0.9  # seeded from every other pixel of the known depth
    ok = covered & known
    rel = (depth[ok] - m.keyframes[0].depth[ok]).abs() / m.keyframes[0].depth[ok]
    assert float(rel.median()) < 0.1  # the nearest centre in 3 x 3 cells: the surface there
    away = torch.diag(torch.tensor([-1.0, 1.0, -1.0, 1.0])) @ m.keyframes[0].T_cam_world  # turned around
    covered, depth = m._centre_zbuffer(away)
    assert not bool(covered.any()) and bool(torch.isinf(depth).all())
    with pytest.raises(MapperError, match="MapperConfig"):
        _mapper(seq, seed_visibility="splat")


def test_mapping_twice_gives_the_same_map_to_the_last_bit(seq):
    """Same keyframes, same config: the same map, bit for bit, with torch's threads on (a Gaussian's gradient is
    summed over its tiles in a fixed order; with ``x[idx]`` gathers the CPU added them in thread order, and two
    benchmark runs differed by ~0.001 AbsRel)."""
    frames = [seq.render_frame(k) for k in range(0, 60, 6)]

    def build():
        m = _mapper(seq, iters_per_keyframe=3, transient_front=True, exposure=True)
        for f in frames:
            m.add_keyframe(f.t_ns, f.image, f.T_world_cam, f.depth_m)
        m.refine(20)
        return m

    a, b = build(), build()
    assert len(a.model) == len(b.model) > 0
    for name in ("means", "quats_wxyz", "log_scales", "opacity_logits", "f_dc"):
        assert torch.equal(getattr(a.model, name), getattr(b.model, name)), name
    assert torch.equal(a._log_sigma_t, b._log_sigma_t)


@pytest.mark.parametrize("visibility", ["render", "points"])
def test_transient_front_seeds_show_only_around_their_time(seq, visibility):
    """With ``transient_front``, a surface seeded in front of the map (here: the same view at 0.6x depth, 1 s later)
    is transient: rendered at its own time it hides the first surface, 5 s later (many σ_t) and without a time it
    does not, and the static model leaves it out. Densification and pruning keep the time attributes aligned."""
    m = _mapper(seq, iters_per_keyframe=0, densify_every=0, seed_visibility=visibility, transient_front=True,
                transient_sigma_s=0.5)
    f = seq.render_frame(30)
    t0 = 1_000_000_000
    m.add_keyframe(t0, f.image, f.T_world_cam, f.depth_m)
    assert m.num_transient == 0  # the first surface is static
    nearer = np.where(f.depth_m > 0, 0.6 * f.depth_m, 0.0).astype(np.float32)
    n_static = len(m.model)
    m.add_keyframe(t0 + 1_000_000_000, f.image, f.T_world_cam, nearer)
    assert m.num_transient == len(m.model) - n_static > 0.8 * n_static
    gt = torch.from_numpy(resize_nearest(f.depth_m, (m.width, m.height)))
    ok = gt > 0

    def depth_ratio(**kw):
        r = m.render(f.T_world_cam, **kw)
        hit = ok & (r.alpha > 0.5)
        return float((r.depth[hit] / gt[hit]).median())

    assert depth_ratio(t_ns=t0 + 1_000_000_000) < 0.7  # the front surface, at its time
    assert abs(depth_ratio(t_ns=t0 + 6_000_000_000) - 1.0) < 0.05  # faded: the static surface
    assert abs(depth_ratio() - 1.0) < 0.05  # no time: static Gaussians only
    assert len(m.static_model()) == n_static
    before = m._log_sigma_t.detach().clone()
    for _ in range(3):
        m.step(m.keyframes[0])  # the static view: the transient Gaussians there should fade faster
    assert float(m._log_sigma_t.detach()[m._transient].mean()) < float(before[m._transient].mean())
    assert torch.equal(m._log_sigma_t.detach()[~m._transient], before[~m._transient])  # static ones untouched
    m.config = MapperConfig(**{**m.config.__dict__, "prune_opacity": 0.5, "densify_grad_px": 0.0})
    m.densify_and_prune()
    n = len(m.model)
    assert n > 0 and len(m._t_seed_s) == len(m._transient) == len(m._log_sigma_t) == len(m._sigma_opt.m) == n
    for bad in ({"transient_sigma_s": 0.0}, {"transient_sigma_s": float("nan")}, {"lr_transient": -1.0}):
        with pytest.raises(MapperError, match="transient_sigma_s"):
            _mapper(seq, **bad)


def test_render_opacity_scale_multiplies_each_gaussians_opacity(seq):
    m = _mapper(seq, iters_per_keyframe=0, densify_every=0)
    f = seq.render_frame(30)
    m.add_keyframe(1_000, f.image, f.T_world_cam, f.depth_m)
    from genie4d_core.slam.gaussians.model import GaussianModel
    from genie4d_core.slam.gaussians.rasterizer import render

    T = m.keyframes[0].T_cam_world
    half = torch.full((len(m.model),), 0.5)
    a = render(m.model, T, m.K, m.width, m.height, opacity_scale=half)
    raw = m.model.detached()
    raw["opacity_logits"] = torch.logit(0.5 * torch.sigmoid(raw["opacity_logits"]))
    b = render(GaussianModel(**raw), T, m.K, m.width, m.height)
    torch.testing.assert_close(a.color, b.color, atol=1e-5, rtol=0)
    with torch.no_grad():
        none = render(m.model, T, m.K, m.width, m.height, opacity_scale=torch.zeros(len(m.model)))
    assert float(none.alpha.max()) == 0
