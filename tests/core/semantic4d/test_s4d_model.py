"""Pairwise model: shapes, zero-init equivalence of the Semantic Injection Adapter, parameter counts."""
import pytest
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.semantic4d.model import (
    ModelConfig,
    PairwiseModel,
    SemanticInjectionAdapter,
    load_baseline_into_adapter,
)

CFG = ModelConfig(patch_size=8, dim=32, enc_depth=1, dec_depth=1, heads=4, adapter_heads=8, sem_channels=12)


def test_shapes_and_confidence():
    torch.manual_seed(0)
    m = PairwiseModel(CFG)
    x = torch.rand(2, 3, 32, 48)
    sem = torch.rand(2, 12, 4, 6)
    o = m(x, x.flip(0), sem, sem)
    assert o.X_track.shape == o.X_recon.shape == (2, 3, 32, 48)
    assert o.conf_track.shape == o.conf_recon.shape == (2, 32, 48)
    assert (o.conf_track > 1).all() and (o.conf_recon > 1).all()
    with pytest.raises(ConfigError, match="multiples"):
        m(torch.rand(1, 3, 30, 48), torch.rand(1, 3, 30, 48), sem[:1], sem[:1])
    with pytest.raises(ConfigError, match="sem_i"):
        m(x, x)


def test_zero_init_adapter_equals_baseline_exactly():
    torch.manual_seed(0)
    base = PairwiseModel(ModelConfig(**{**CFG.__dict__, "use_adapter": False})).eval()
    torch.manual_seed(1)
    ad = PairwiseModel(CFG).eval()
    load_baseline_into_adapter(ad, base.state_dict())
    xi, xj = torch.rand(1, 3, 32, 48), torch.rand(1, 3, 32, 48)
    si, sj = torch.randn(1, 12, 5, 7), torch.randn(1, 12, 5, 7)
    with torch.no_grad():
        ob, oa = base(xi, xj), ad(xi, xj, si, sj)
    for f in ("X_track", "conf_track", "X_recon", "conf_recon"):
        assert torch.equal(getattr(ob, f), getattr(oa, f)), f
    # the adapter alone is the identity at init, but not once its output projections move
    geo = torch.randn(1, 24, 32)
    a = SemanticInjectionAdapter(32, 12, heads=8)
    assert torch.equal(a(geo, si), geo)
    with torch.no_grad():
        a.attn.out_proj.weight.normal_()
    assert not torch.allclose(a(geo, si), geo)
    # the zero-init projections still get gradients (so the adapter can learn)
    ad.train()
    out = ad(xi, xj, si, sj)
    (out.X_track.square().mean() + out.X_recon.square().mean()).backward()
    assert ad.adapter.attn.out_proj.weight.grad.abs().sum() > 0


def test_parameter_counts_per_module():
    c = PairwiseModel(CFG).parameter_counts()
    b = PairwiseModel(ModelConfig(**{**CFG.__dict__, "use_adapter": False})).parameter_counts()
    assert set(c) == {"encoder", "adapter", "decoders", "heads", "total"}
    assert c["total"] == sum(v for k, v in c.items() if k != "total")
    assert b["adapter"] == 0 and c["adapter"] > 0 and c["encoder"] == b["encoder"]
    with pytest.raises(ConfigError):
        SemanticInjectionAdapter(36, 12, heads=8)


def test_pixel_head_starts_exactly_as_the_linear_head_and_then_learns():
    torch.manual_seed(0)
    lin = PairwiseModel(ModelConfig(**{**CFG.__dict__, "use_adapter": False})).eval()
    pix = PairwiseModel(ModelConfig(**{**CFG.__dict__, "use_adapter": False, "pixel_head_channels": 6})).eval()
    missing, unexpected = pix.load_state_dict(lin.state_dict(), strict=False)
    assert not unexpected and missing and all(".pixel." in k for k in missing)
    xi, xj = torch.rand(1, 3, 32, 48), torch.rand(1, 3, 32, 48)
    with torch.no_grad():
        a, b = lin(xi, xj), pix(xi, xj)
    for f in ("X_track", "conf_track", "X_recon", "conf_recon"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    assert pix.parameter_counts()["heads"] > lin.parameter_counts()["heads"]
    # its zero-init output layer gets a gradient, and once it moves the output depends on single pixels of the image
    pix.train()
    out = pix(xi, xj)
    out.X_recon.square().mean().backward()
    assert pix.head_recon.pixel.out.weight.grad.abs().sum() > 0
    with torch.no_grad():  # once it moves, one image pixel changes the output around it only (3 convs: +-3 px)
        r = pix.head_recon.pixel
        r.out.weight.normal_()
        tok = torch.rand(1, 24, 32)
        xj2 = xj.clone()
        xj2[0, :, 10, 20] = 1.0 - xj2[0, :, 10, 20]
        d = (r(xj2, tok, 4, 6) - r(xj, tok, 4, 6)).abs().sum(dim=1)[0]
    outside = torch.ones_like(d, dtype=torch.bool)
    outside[7:14, 17:24] = False
    assert d[10, 20] > 0 and d[outside].abs().max() == 0
    with pytest.raises(ConfigError, match="image"):
        pix.head_track(torch.rand(1, 24, 32), 4, 6)
    with pytest.raises(ConfigError, match="pixel_head_channels"):
        PairwiseModel(ModelConfig(**{**CFG.__dict__, "pixel_head_channels": -1}))


def test_slam_prior_starts_exactly_as_the_model_without_it_and_then_reads_the_prior():
    from genie4d_core.semantic4d.model import POSE_FEATURES, PRIOR_CHANNELS, load_state_with_new_modules

    torch.manual_seed(0)
    plain = PairwiseModel(CFG).eval()
    slam = PairwiseModel(ModelConfig(**{**CFG.__dict__, "slam_prior": True})).eval()
    load_state_with_new_modules(slam, plain.state_dict())
    xi, xj = torch.rand(1, 3, 32, 48), torch.rand(1, 3, 32, 48)
    si, sj = torch.randn(1, 12, 4, 6), torch.randn(1, 12, 4, 6)
    pi, pj = torch.rand(1, PRIOR_CHANNELS, 32, 48), torch.rand(1, PRIOR_CHANNELS, 32, 48)
    pose = torch.randn(1, POSE_FEATURES)
    with torch.no_grad():
        a, b = plain(xi, xj, si, sj), slam(xi, xj, si, sj, pi, pj, pose)
    for f in ("X_track", "conf_track", "X_recon", "conf_recon"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    with pytest.raises(ConfigError, match="depth prior"):
        slam(xi, xj, si, sj)
    with pytest.raises(ConfigError, match="pose_j_i"):
        slam(xi, xj, si, sj, pi, pj)
    # the zero-init embeddings get gradients, and once they move the prior and the pose change the output
    slam.train()
    out = slam(xi, xj, si, sj, pi, pj, pose)
    (out.X_track.square().mean() + out.X_recon.square().mean()).backward()
    assert slam.prior_embed.weight.grad.abs().sum() > 0 and slam.pose_embed[2].weight.grad.abs().sum() > 0
    slam.eval()
    with torch.no_grad():
        slam.prior_embed.weight.normal_()
        slam.pose_embed[2].weight.normal_()
        c = slam(xi, xj, si, sj, pi * 2, pj, pose)
        d = slam(xi, xj, si, sj, pi, pj, pose * 2)
        e = slam(xi, xj, si, sj, pi, pj, pose)
    assert not torch.allclose(c.X_track, e.X_track) and not torch.allclose(d.X_recon, e.X_recon)
    assert slam.parameter_counts()["encoder"] > plain.parameter_counts()["encoder"]


def test_slam_geometry_gate_blends_the_slams_points_only_where_measured():
    from genie4d_core.semantic4d.model import POSE_FEATURES, PRIOR_CHANNELS

    with pytest.raises(ConfigError, match="slam_geometry needs slam_prior"):
        PairwiseModel(ModelConfig(**{**CFG.__dict__, "slam_geometry": True}))
    torch.manual_seed(0)
    m = PairwiseModel(ModelConfig(**{**CFG.__dict__, "slam_prior": True, "slam_geometry": True})).eval()
    xi, xj = torch.rand(1, 3, 32, 48), torch.rand(1, 3, 32, 48)
    si, sj = torch.randn(1, 12, 4, 6), torch.randn(1, 12, 4, 6)
    pri = torch.rand(1, PRIOR_CHANNELS, 32, 48)
    pose = torch.randn(1, POSE_FEATURES)
    geo = torch.cat([torch.randn(1, 3, 32, 48) + torch.tensor([0, 0, 5.0])[None, :, None, None],
                     torch.ones(1, 1, 32, 48)], 1)
    unknown = geo.clone()
    unknown[:, 3] = 0.0
    with torch.no_grad():
        net = m(xi, xj, si, sj, pri, pri, pose, unknown, unknown)  # nothing measured: the network's points
        with pytest.raises(ConfigError, match="geo_track"):
            m(xi, xj, si, sj, pri, pri, pose)
        m.gate_track.bias.fill_(30.0)  # a gate that trusts the SLAM fully: its points, at the network's scale
        full = m(xi, xj, si, sj, pri, pri, pose, geo, unknown)
    s = net.X_track[0].norm(dim=0).median() / geo[0, :3].norm(dim=0).median()
    torch.testing.assert_close(full.X_track, s * geo[:, :3])
    torch.testing.assert_close(full.X_recon, net.X_recon)  # its own gate saw no measured point
