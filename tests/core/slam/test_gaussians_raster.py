"""Rasterizer: closed form of one Gaussian, tiled vs dense reference, hand-written backward vs autograd, gradcheck."""
from __future__ import annotations

import math

import pytest
import torch

from genie4d_core.slam.gaussians.model import GaussianModel
from genie4d_core.slam.gaussians.rasterizer import RasterConfig, render
from genie4d_core.slam.gaussians.reference import render_reference

D = torch.float64


def _scene(n: int, seed: int = 0) -> GaussianModel:
    g = torch.Generator().manual_seed(seed)
    m = torch.randn(n, 3, dtype=D, generator=g) * 0.4
    m[:, 2] += 3.0
    return GaussianModel(m, torch.randn(n, 4, dtype=D, generator=g),
                         torch.log(torch.rand(n, 3, dtype=D, generator=g) * 0.15 + 0.05),
                         torch.randn(n, dtype=D, generator=g), torch.randn(n, 3, dtype=D, generator=g))


K = torch.tensor([[30.0, 0, 11.5], [0, 30.0, 9.5], [0, 0, 1]], dtype=D)
W, H = 24, 20


def test_single_gaussian_matches_closed_form():
    z, sx, sy, o, rgb = 4.0, 0.2, 0.1, 0.8, torch.tensor([[0.9, 0.4, 0.1]], dtype=D)
    g = GaussianModel(torch.tensor([[0.0, 0.0, z]], dtype=D), torch.tensor([[1.0, 0, 0, 0]], dtype=D),
                      torch.log(torch.tensor([[sx, sy, 0.05]], dtype=D)), torch.logit(torch.tensor([o], dtype=D)),
                      (rgb - 0.5) / 0.28209479177387814)
    cfg = RasterConfig(blur_px2=0.0)
    out = render(g, torch.eye(4, dtype=D), K, W, H, cfg)
    v, u = torch.meshgrid(torch.arange(H, dtype=D), torch.arange(W, dtype=D), indexing="ij")
    s2x, s2y = (30.0 * sx / z) ** 2, (30.0 * sy / z) ** 2  # EWA at the optical axis: exact
    alpha = (o * torch.exp(-0.5 * ((u - 11.5) ** 2 / s2x + (v - 9.5) ** 2 / s2y))).clamp_max(0.99)
    alpha = torch.where(alpha >= 1 / 255, alpha, torch.zeros_like(alpha))
    torch.testing.assert_close(out.alpha, alpha, atol=1e-12, rtol=0)
    torch.testing.assert_close(out.color, alpha[..., None] * rgb[0], atol=1e-12, rtol=0)
    lit = alpha > 0
    torch.testing.assert_close(out.depth[lit], torch.full_like(out.depth[lit], z))
    # Normal: the shortest axis (z) facing the camera.
    torch.testing.assert_close(out.normal[lit] / alpha[lit, None], torch.tensor([0, 0, -1.0], dtype=D).expand(
        int(lit.sum()), 3))


@pytest.mark.parametrize("tile", [4, 8, 16])
def test_tiled_equals_reference(tile):
    g = _scene(25)
    T = torch.eye(4, dtype=D)
    T[:3, 3] = torch.tensor([0.1, -0.05, 0.2], dtype=D)
    a = render(g, T, K, W, H, RasterConfig(tile_px=tile, max_batch_elems=5000))
    b = render_reference(g, T, K, W, H)
    for k in ("color", "depth", "alpha", "normal"):
        torch.testing.assert_close(getattr(a, k), b[k], atol=1e-10, rtol=0)
    assert a.depth_median is None  # only on request
    m = render(g, T, K, W, H, RasterConfig(tile_px=tile, max_batch_elems=5000), median_depth=True)
    torch.testing.assert_close(m.depth_median, b["depth_median"], atol=1e-10, rtol=0)
    torch.testing.assert_close(m.color, a.color, atol=0, rtol=0)  # asking for it changes nothing else
    band = (m.alpha - 0.5).abs() > 1e-9  # defined exactly where more than half the light stops (up to rounding)
    assert torch.equal((m.depth_median > 0)[band], (m.alpha > 0.5)[band])


def test_median_depth_picks_the_surface_in_front_of_a_silhouette_where_the_mean_blends():
    """A small opaque disc at 2 m over a wide plane at 4 m: along the disc's soft rim the expected depth lies between
    the two surfaces; the median depth is one of them (the disc where it stops half the light)."""
    g = GaussianModel(torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 4.0]], dtype=D),
                      torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=D),
                      torch.log(torch.tensor([[0.3, 0.3, 0.01], [5.0, 5.0, 0.01]], dtype=D)),
                      torch.logit(torch.tensor([0.99, 0.99], dtype=D)), torch.zeros(2, 3, dtype=D))
    out = render(g, torch.eye(4, dtype=D), K, W, H, median_depth=True)
    mixed = (out.depth > 2.2) & (out.depth < 3.8)
    assert mixed.sum() >= 4
    med = out.depth_median[mixed]
    on_disc = (med - 2.0).abs() < 1e-9
    assert bool((on_disc | ((med - 4.0).abs() < 1e-9)).all())
    assert on_disc.any() and not on_disc.all()  # the rim splits between the two surfaces


def test_backward_matches_autograd_of_reference():
    g = _scene(12, seed=1)
    gen = torch.Generator().manual_seed(2)
    wc, wd, wn = (torch.randn(H, W, 3, dtype=D, generator=gen), torch.randn(H, W, dtype=D, generator=gen),
                  torch.randn(H, W, 3, dtype=D, generator=gen))

    def loss(c, d, a, n):
        return (c * wc).sum() + (d * wd).sum() + (n * wn).sum() + a.sum()

    r = render(g, torch.eye(4, dtype=D), K, W, H)
    loss(r.color, r.depth, r.alpha, r.normal).backward()
    fast = [p.grad.clone() for p in g.params()]
    for p in g.params():
        p.grad = None
    ref = render_reference(g, torch.eye(4, dtype=D), K, W, H)
    loss(ref["color"], ref["depth"], ref["alpha"], ref["normal"]).backward()
    for a, b in zip(fast, [p.grad for p in g.params()], strict=True):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-7)


def test_gradcheck_tiny_scene():
    g = _scene(4, seed=3)
    base = g.detached()
    Ws, Hs = 12, 10
    Ks = torch.tensor([[15.0, 0, 5.5], [0, 15.0, 4.5], [0, 0, 1]], dtype=D)
    names = ("means", "quats_wxyz", "log_scales", "opacity_logits", "f_dc")

    def f(*params):
        m = GaussianModel(*(base[k] for k in names))
        m.means, m.quats_wxyz, m.log_scales, m.opacity_logits, m.f_dc = params
        r = render(m, torch.eye(4, dtype=D), Ks, Ws, Hs, RasterConfig(tile_px=4))
        return r.color.sum(-1), r.alpha, (r.depth * r.alpha)

    inputs = tuple(base[k].clone().requires_grad_(True) for k in names)
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_empty_and_behind_camera():
    g = _scene(5)
    T = torch.eye(4, dtype=D)
    T[2, 3] = -10.0  # everything behind the camera
    r = render(g, T, K, W, H)
    assert float(r.alpha.abs().max()) == 0.0 and not math.isnan(float(r.color.sum()))
    r0 = render(GaussianModel.empty(D), torch.eye(4, dtype=D), K, W, H)
    assert r0.color.shape == (H, W, 3) and float(r0.alpha.sum()) == 0.0
