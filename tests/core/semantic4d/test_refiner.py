"""Diffusion refiner: the DDPM schedule, forward noising and the K-step sampler against closed-form quantities;
a perfect denoiser oracle recovers the residual (sampler alone and through ``Refiner.refine_outputs``); K <= 0 is
refused; checkpoint loading errors; the backbone exposes its fused tokens without changing its outputs."""
import itertools
import math
from dataclasses import replace

import pytest
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.semantic4d import refiner as rf
from genie4d_core.semantic4d.model import PairOutput, PairwiseModel
from genie4d_core.semantic4d.refiner import (
    Denoiser,
    Refiner,
    RefinerConfig,
    coarse_scale,
    ddim_step,
    ddim_step_x0,
    linear_schedule,
    load_refiner,
    q_sample,
    residual_target,
    sample,
    sample_timesteps,
)
from genie4d_core.semantic4d.train import preset_config


def test_linear_schedule_closed_form():
    s = linear_schedule(1000, 1e-4, 0.02)
    assert s.T == 1000
    assert float(s.betas[0]) == pytest.approx(1e-4) and float(s.betas[-1]) == pytest.approx(0.02)
    assert float(s.betas[500] - s.betas[499]) == pytest.approx((0.02 - 1e-4) / 999)
    ab = 1.0
    for t in range(1000):
        ab *= 1.0 - float(s.betas[t])
        if t in (0, 10, 499, 999):
            assert float(s.alphas_bar[t]) == pytest.approx(ab, rel=1e-12)
    # the linear schedule destroys the signal: ᾱ_T ≈ 4e-5 (≈ exp(-Σβ) up to the β² terms)
    assert 3e-5 < float(s.alphas_bar[-1]) < 5e-5
    with pytest.raises(ConfigError):
        linear_schedule(1000, 0.02, 1e-4)


def test_forward_noising_moments():
    s = linear_schedule()
    x0 = torch.full((200_000,), 0.7)
    gen = torch.Generator().manual_seed(0)
    for t in (0, 300, 999):
        eps = torch.randn(x0.shape, generator=gen)
        z = q_sample(s, x0, torch.full((x0.numel(),), t), eps)
        ab = float(s.alphas_bar[t])
        assert float(z.mean()) == pytest.approx(math.sqrt(ab) * 0.7, abs=0.01)
        assert float(z.var()) == pytest.approx(1.0 - ab, rel=0.02, abs=1e-4)
        torch.testing.assert_close(z, math.sqrt(ab) * x0 + math.sqrt(1 - ab) * eps)


def oracle(s, x0):
    """The perfect ε-predictor for a known clean sample x0."""
    def eps_fn(z, t):
        ab = float(s.alphas_bar[t])
        return (z - math.sqrt(ab) * x0) / math.sqrt(1.0 - ab)
    return eps_fn


def test_stochastic_step_is_the_ddpm_posterior():
    s = linear_schedule()
    t = 500
    x0, z = torch.tensor([0.3, -1.2]), torch.tensor([0.5, 0.1])
    eps = oracle(s, x0)(z, t)
    mean, _ = ddim_step(s, z, eps, t, t - 1, eta=1.0, noise=torch.zeros(2))
    plus, _ = ddim_step(s, z, eps, t, t - 1, eta=1.0, noise=torch.ones(2))
    ab_t, ab_p, beta = float(s.alphas_bar[t]), float(s.alphas_bar[t - 1]), float(s.betas[t])
    mu = math.sqrt(ab_p) * beta / (1 - ab_t) * x0 + math.sqrt(1 - beta) * (1 - ab_p) / (1 - ab_t) * z
    torch.testing.assert_close(mean, mu, rtol=1e-5, atol=1e-6)
    var = (1 - ab_p) / (1 - ab_t) * beta  # β̃_t
    torch.testing.assert_close(plus - mean, torch.full((2,), math.sqrt(var)), rtol=1e-5, atol=1e-7)


def test_deterministic_step_keeps_the_noise_direction():
    s = linear_schedule()
    x0, eps0 = torch.tensor([0.3, -1.2, 2.0]), torch.tensor([1.0, -0.5, 0.2])
    z = q_sample(s, x0, torch.full((3,), 799), eps0)
    z_prev, x0_hat = ddim_step(s, z, oracle(s, x0)(z, 799), 799, 599)
    torch.testing.assert_close(x0_hat, x0, rtol=1e-5, atol=1e-5)
    ab = float(s.alphas_bar[599])
    torch.testing.assert_close(z_prev, math.sqrt(ab) * x0 + math.sqrt(1 - ab) * eps0, rtol=1e-5, atol=1e-5)


def test_uniform_timesteps_and_bad_K_refused():
    assert sample_timesteps(1000, 5) == [999, 799, 599, 399, 199]
    assert sample_timesteps(1000, 1) == [999]
    ts = sample_timesteps(1000, 10)
    assert len(ts) == 10 and ts[0] == 999 and all(a - b == 100 for a, b in itertools.pairwise(ts))
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ConfigError, match="positive integer"):
            sample_timesteps(1000, bad)
    with pytest.raises(ConfigError, match="exceed"):
        sample_timesteps(1000, 1001)


@pytest.mark.parametrize("K", [1, 2, 5, 10])
@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_sampler_with_perfect_oracle_recovers_the_residual(K, eta):
    s = linear_schedule()
    x0 = torch.randn(2, 96, 6, 8, generator=torch.Generator().manual_seed(1))
    for tau in (1.0, 0.0):
        out = sample(oracle(s, x0), s, tuple(x0.shape), K, eta=eta, generator=torch.Generator().manual_seed(2),
                     noise_scale=tau)
        torch.testing.assert_close(out, x0, rtol=0, atol=2e-4)
        # an x0-predicting network (the refiner's) gives the same chain without the x0 -> eps -> x0 round trip
        out_x0 = sample(lambda z, t: x0, s, tuple(x0.shape), K, eta=eta, noise_scale=tau,
                        generator=torch.Generator().manual_seed(2), predicts_x0=True)
        torch.testing.assert_close(out_x0, out, rtol=0, atol=2e-4)


def test_x0_and_eps_steps_agree_with_clipping():
    s = linear_schedule()
    g = torch.Generator().manual_seed(3)
    z, x0 = torch.randn(2, 6, 4, 4, generator=g), 3.0 * torch.randn(2, 6, 4, 4, generator=g)
    for t, t_prev in ((999, 799), (400, 0), (199, -1)):
        ab = float(s.alphas_bar[t])
        eps = (z - ab ** 0.5 * x0) / (1 - ab) ** 0.5
        n = torch.randn(z.shape, generator=g)
        for eta in (0.0, 1.0):
            a = ddim_step(s, z, eps, t, t_prev, eta=eta, noise=n, clip_x0=2.0)
            b = ddim_step_x0(s, z, x0, t, t_prev, eta=eta, noise=n, clip_x0=2.0)
            torch.testing.assert_close(a[1], b[1], rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(a[0], b[0], rtol=1e-4, atol=1e-4)
            assert float(b[1].abs().max()) <= 2.0


def test_gaussian_toy_full_chain_reproduces_the_data_distribution():
    """Data x0 ~ N(μ, σ²): the exact ε-predictor is E[ε | z_t] = sqrt(1-ᾱ)(z - sqrt(ᾱ)μ)/(ᾱσ² + 1 - ᾱ); the
    1000-step chain (DDPM, eta = 1) and the deterministic DDIM chain must both produce N(μ, σ²)."""
    s = linear_schedule()
    mu, sd = 1.5, 0.4

    def eps_fn(z, t):
        ab = float(s.alphas_bar[t])
        return math.sqrt(1 - ab) * (z - math.sqrt(ab) * mu) / (ab * sd * sd + 1 - ab)

    for eta in (1.0, 0.0):
        x = sample(eps_fn, s, (20_000,), 1000, eta=eta, generator=torch.Generator().manual_seed(3))
        assert float(x.mean()) == pytest.approx(mu, abs=0.02)
        assert float(x.std()) == pytest.approx(sd, rel=0.04)


def tiny_backbone():
    torch.manual_seed(0)
    return PairwiseModel(preset_config("tiny", "adapter_semloss").model).eval()


def tiny_output(B=2, H=48, W=64, D=32):
    g = torch.Generator().manual_seed(4)
    return PairOutput(torch.randn(B, 3, H, W, generator=g) + torch.tensor([0, 0, 4.0]).view(1, 3, 1, 1),
                      1 + torch.rand(B, H, W, generator=g), torch.randn(B, 3, H, W, generator=g),
                      1 + torch.rand(B, H, W, generator=g), torch.randn(B, (H // 8) * (W // 8), D, generator=g),
                      torch.randn(B, (H // 8) * (W // 8), D, generator=g))


class OracleDenoiser(Denoiser):
    """Perfect x0-predictor of a known residual (the test oracle for the whole refine_outputs chain)."""

    def __init__(self, cfg, x0_patches):
        super().__init__(cfg)
        self.x0 = x0_patches

    def forward(self, z, t, cond):
        return self.x0


def test_refine_outputs_with_oracle_recovers_the_ground_truth_residual():
    cfg = RefinerConfig(token_dim=32, ch0=16, ch1=32, residual_std=0.07, clip_x0=1e6)
    o = tiny_output()
    Gt, Gr = 1.3 * o.X_track + 0.05, 1.3 * o.X_recon - 0.02  # "ground truth" in another scale
    valid = torch.ones(2, 48, 64, dtype=torch.bool)
    r, _ = residual_target(o, {"X_track": Gt, "X_recon": Gr, "valid_i": valid, "valid_j": valid})
    net = OracleDenoiser(cfg, None)
    net.x0 = net.to_patches(r / cfg.residual_std)
    ref = Refiner(cfg, net)
    for K in (1, 5):
        out = ref.refine_outputs(o, steps=K)
        s_c = coarse_scale(o.X_track, o.X_recon)
        torch.testing.assert_close(out.X_track, o.X_track + r[:, :3] * s_c, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(out.X_recon, o.X_recon + r[:, 3:] * s_c, rtol=1e-4, atol=1e-4)
        assert out.conf_track is o.conf_track and out.conf_recon is o.conf_recon
    # heads = "recon": the same reconstruction correction, the tracking head passed through untouched
    out = Refiner(replace(cfg, heads="recon"), net).refine_outputs(o, steps=5)
    assert out.X_track is o.X_track
    torch.testing.assert_close(out.X_recon, o.X_recon + r[:, 3:] * coarse_scale(o.X_track, o.X_recon), rtol=1e-4,
                               atol=1e-4)
    with pytest.raises(ConfigError, match="heads"):
        Refiner(replace(cfg, heads="track"), net).refine_outputs(o)
    # the residual target is the ground truth in the prediction's scale minus the prediction
    s = (torch.cat([o.X_track, o.X_recon], 3).norm(dim=1).mean(dim=(1, 2))
         / torch.cat([Gt, Gr], 3).norm(dim=1).mean(dim=(1, 2))).view(-1, 1, 1, 1)
    torch.testing.assert_close(r[:, :3] * coarse_scale(o.X_track, o.X_recon), Gt * s - o.X_track,
                               rtol=1e-4, atol=1e-4)


def test_untrained_refiner_is_the_identity_and_bad_inputs_are_refused():
    ref = Refiner(RefinerConfig(token_dim=32, ch0=16, ch1=32))
    o = tiny_output()
    out = ref.refine_outputs(o)  # zero-initialised output layer: no correction
    torch.testing.assert_close(out.X_track, o.X_track)
    torch.testing.assert_close(out.X_recon, o.X_recon)
    for K in (0, -1):
        with pytest.raises(ConfigError, match="positive integer"):
            ref.refine_outputs(o, steps=K)
    bare = PairOutput(o.X_track, o.conf_track, o.X_recon, o.conf_recon)
    with pytest.raises(ConfigError, match="fused tokens"):
        ref.refine_outputs(bare)
    with pytest.raises(ConfigError, match="width"):
        Refiner(RefinerConfig(token_dim=64)).refine_outputs(o)
    with pytest.raises(ConfigError, match="multiples"):
        ref.refine_outputs(tiny_output(H=44))


def test_backbone_exposes_fused_tokens_without_changing_outputs():
    m = tiny_backbone()
    x, y, s = torch.rand(1, 3, 48, 64), torch.rand(1, 3, 48, 64), torch.rand(1, 16, 6, 8)
    with torch.no_grad():
        o = m(x, y, s, s)
        ti, h, w = m.encode_frame(x)
        tj, _, _ = m.encode_frame(y)
        ref = m.decode(m.inject(ti, s), m.inject(tj, s), h, w)
    assert o.F_fused_i.shape == (1, 48, 32) and o.F_fused_j.shape == (1, 48, 32)
    torch.testing.assert_close(o.X_track, ref.X_track)
    torch.testing.assert_close(o.X_recon, ref.X_recon)
    torch.testing.assert_close(o.F_fused_i, m.inject(ti, s))
    out = Refiner(RefinerConfig(token_dim=32, ch0=16, ch1=32)).refine_outputs(o, steps=2)  # takes o.F_fused_*
    assert out.X_track.shape == o.X_track.shape


def test_load_refiner_errors(tmp_path, monkeypatch):
    monkeypatch.setattr(rf, "DEFAULT_CHECKPOINT", tmp_path / "absent.pt")
    assert load_refiner() is None
    with pytest.raises(ConfigError, match="does not exist"):
        load_refiner(tmp_path / "nope.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="could not be read"):
        load_refiner(tmp_path / "junk.pt")
    torch.save({"model": {}, "config": {}}, tmp_path / "other.pt")
    with pytest.raises(ConfigError, match="not a genie4d refiner"):
        load_refiner(tmp_path / "other.pt")
    cfg = RefinerConfig(token_dim=32, ch0=16, ch1=32)
    net = Denoiser(cfg)
    blob = rf.refiner_checkpoint_blob(net, cfg, backbone_fingerprint="abc")
    blob["model"] = {k: v.half() for k, v in blob["model"].items()}
    torch.save(blob, tmp_path / "ok.pt")
    r = load_refiner(tmp_path / "ok.pt")
    assert r.cfg == cfg and r.backbone_fingerprint == "abc" and r.path == tmp_path / "ok.pt"
    assert next(r.net.parameters()).dtype == torch.float32
    blob["config"] = {**blob["config"], "ch0": 24}
    torch.save(blob, tmp_path / "mismatch.pt")
    with pytest.raises(ConfigError, match="do not fit"):
        load_refiner(tmp_path / "mismatch.pt")


def test_shipped_refiner_loads_when_present():
    r = load_refiner()
    if r is None:
        pytest.skip("no shipped refiner checkpoint")
    assert r.cfg.sample_steps == 5 and r.cfg.eta == 0.0 and r.cfg.residual_std > 0 and r.cfg.heads in rf.REFINE_HEADS
    assert rf.DEFAULT_CHECKPOINT.stat().st_size < 1_000_000


def test_pooled_state_target_is_the_weighted_block_mean():
    net = Denoiser(RefinerConfig(token_dim=32, ch0=16, ch1=32, residual_pool=2))
    r = torch.arange(6 * 8 * 8, dtype=torch.float32).view(1, 6, 8, 8)
    w = torch.ones_like(r)
    w[:, :, 0, 0] = 0.0  # one pixel of the first block does not count
    x0, ws = net.state_target(r, w)
    assert x0.shape == ws.shape == net.state_shape(1, 8, 8) == (1, 6 * 2 * 2, 2, 2)
    blocks = net.from_patches(x0)  # back to pixels: block-constant
    assert blocks.shape == (1, 6, 8, 8)
    c0 = r[0, 0]
    assert float(blocks[0, 0, 0, 0]) == pytest.approx(float((c0[0, 1] + c0[1, 0] + c0[1, 1]) / 3))
    assert float(blocks[0, 0, 1, 1]) == float(blocks[0, 0, 0, 0])
    assert float(blocks[0, 0, 2, 2]) == pytest.approx(float(c0[2:4, 2:4].mean()))
    assert float(net.from_patches(ws)[0, 0, 0, 0]) == pytest.approx(0.75)
    # residual_pool = 1 is the identity (pixel state, unit weights)
    net1 = Denoiser(RefinerConfig(token_dim=32, ch0=16, ch1=32))
    x1, _ = net1.state_target(r, torch.ones_like(r))
    torch.testing.assert_close(net1.from_patches(x1), r)
    for bad in (0, 3, 8, 2.0, True):
        with pytest.raises(ConfigError, match="residual_pool"):
            Denoiser(RefinerConfig(token_dim=32, ch0=16, ch1=32, residual_pool=bad))
    for ch0, ch1 in ((0, 32), (16, -8), (12, 32)):  # widths from --ch0 / --ch1
        with pytest.raises(ConfigError, match="positive multiples of groups"):
            Denoiser(RefinerConfig(token_dim=32, ch0=ch0, ch1=ch1))


def test_pooled_refiner_with_oracle_adds_the_block_residual():
    cfg = RefinerConfig(token_dim=32, ch0=16, ch1=32, residual_std=0.05, clip_x0=1e6, residual_pool=4)
    o = tiny_output()
    blocks = torch.randn(2, 6, 12, 16) * 0.03
    r = blocks.repeat_interleave(4, dim=2).repeat_interleave(4, dim=3)  # block-constant residual / s_c
    net = OracleDenoiser(cfg, None)
    net.x0 = net.state_target(r / cfg.residual_std, torch.ones_like(r))[0]
    assert net.x0.shape == (2, 6, 12, 16)  # s = 1: the state is the 1/4-resolution map itself
    out = Refiner(cfg, net).refine_outputs(o, steps=5)
    s_c = coarse_scale(o.X_track, o.X_recon)
    torch.testing.assert_close(out.X_track, o.X_track + r[:, :3] * s_c, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out.X_recon, o.X_recon + r[:, 3:] * s_c, rtol=1e-4, atol=1e-4)


def test_timestep_film_memo_follows_the_weights():
    net = Denoiser(RefinerConfig(token_dim=32, ch0=16, ch1=32)).eval()
    t = torch.tensor([500])
    with torch.no_grad():
        a = net.time_film(t)
        assert net.time_film(t) is a  # memoised at inference
        net.t_mlp[2].bias.add_(1.0)  # a weight update invalidates it
        b = net.time_film(t)
    assert float((b - a).abs().min()) == pytest.approx(1.0)
    assert len(net._t_memo) == 2  # the stale entry is gone: the version and the new entry
    net.train()
    c = net.time_film(t)  # training: computed afresh, with gradients
    assert c.requires_grad
