"""SIGReg and the vector quantiser: normality statistic, straight-through gradients, dead-code restart."""
import pytest
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.worldmodel.sigreg import sigreg
from genie4d_core.worldmodel.vq import VectorQuantizer

torch.set_num_threads(1)


def test_sigreg_small_on_gaussian_large_on_collapsed():
    g = torch.Generator().manual_seed(0)
    gauss = torch.randn(1024, 32, generator=g)
    s_gauss = float(sigreg(gauss, 256, generator=g))
    s_const = float(sigreg(torch.zeros(1024, 32), 256, generator=g))
    rank1 = torch.randn(1024, 1, generator=g) * torch.ones(1, 32) / 32 ** 0.5 * 0.05
    s_rank1 = float(sigreg(rank1, 256, generator=g))
    s_scaled = float(sigreg(3.0 * gauss, 256, generator=g))
    assert s_gauss < 2e-3
    assert s_const > 0.3
    assert s_rank1 > 0.2
    assert s_scaled > 20 * s_gauss  # wrong variance is penalised too


def test_sigreg_gradient_pushes_collapsed_batch_apart():
    torch.manual_seed(0)
    z = (0.1 * torch.randn(256, 8)).requires_grad_(True)
    opt = torch.optim.SGD([z], lr=50.0)
    first = float(sigreg(z.detach(), 128, generator=torch.Generator().manual_seed(1)))
    for i in range(60):
        opt.zero_grad()
        sigreg(z, 64, generator=torch.Generator().manual_seed(i)).backward()
        opt.step()
    assert float(sigreg(z.detach(), 128, generator=torch.Generator().manual_seed(1))) < 0.5 * first
    assert float(z.detach().std(0).min()) > 0.3


def test_sigreg_rejects_bad_shapes():
    with pytest.raises(ConfigError):
        sigreg(torch.zeros(5))
    with pytest.raises(ConfigError):
        sigreg(torch.zeros(1, 4))


def test_vq_straight_through_gradients_flow():
    torch.manual_seed(0)
    vq = VectorQuantizer(8, 4)
    e = torch.randn(32, 4, requires_grad=True)
    out = vq(e)
    assert out.quantized.shape == (32, 4) and out.index.shape == (32,)
    assert torch.allclose(out.quantized, vq.codebook[out.index], atol=1e-6)  # forward: the codes
    w = torch.randn(32, 4)
    (out.quantized * w).sum().backward()
    assert torch.allclose(e.grad, w)  # backward: identity (straight-through)
    e.grad = None
    vq.codebook.grad = None
    vq(e).loss.backward()
    assert e.grad.abs().sum() > 0  # commitment term reaches the encoder
    assert vq.codebook.grad.abs().sum() > 0  # codebook term moves the codes


def test_vq_dead_code_restart_revives_unused_codes():
    torch.manual_seed(0)
    vq = VectorQuantizer(8, 2, usage_decay=0.5)
    vq.train()
    vq(torch.randn(64, 2))  # data-dependent init
    far = torch.tensor([[100.0, 100.0]])
    with torch.no_grad():
        vq.codebook.data[3:] = far  # codes 3..7 are never nearest
    x = torch.randn(256, 2)
    for _ in range(20):
        vq(x)
    assert set(vq(x).index.tolist()) <= {0, 1, 2}
    assert bool((vq.usage[3:] < 0.1 / 8).all())
    dead = vq.restart_dead_codes(generator=torch.Generator().manual_seed(0))
    assert set(dead) == {3, 4, 5, 6, 7}
    assert float(vq.codebook.detach()[3:].abs().max()) < 10  # moved onto the data
    assert int(vq.restarts[3:].min()) == 1
    used = set(vq(x).index.tolist())
    assert len(used & {3, 4, 5, 6, 7}) >= 1


def test_vq_lookup_refuses_out_of_range():
    vq = VectorQuantizer(8, 4)
    assert vq.lookup(torch.tensor([0, 7])).shape == (2, 4)
    with pytest.raises(ConfigError, match=r"out of range \[0, 8\)"):
        vq.lookup(torch.tensor([8]))
    with pytest.raises(ConfigError):
        vq.lookup(torch.tensor([-1]))
