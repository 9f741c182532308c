"""SIGReg (LeWorldModel / LeJEPA): an Epps–Pulley normality statistic over random unit projections of a batch.

For embeddings z (B, D) and P random unit directions u_p, each projection x = z·u_p (B,) is compared with N(0, 1)
through its empirical characteristic function φ̂(t) = mean_b exp(i t x_b):

    EP_p = ∫ |φ̂(t) − exp(−t²/2)|² · exp(−t²/2) dt,   t ∈ [−t_max, t_max]

(the integrand is even: 2 × trapezoid rule over ``knots`` points on [0, t_max]); SIGReg = mean_p EP_p. It is about
1/B for samples of a standard normal distribution and of order 0.1–1 for collapsed (constant or low-rank)
embeddings. Not multiplied by B here, so its scale does not change with the batch size (β absorbs the constant).
Fresh directions are drawn on every call (``generator`` makes them reproducible).
"""
from __future__ import annotations

import torch

from genie4d_core.errors import ConfigError


def sigreg(z: torch.Tensor, n_projections: int = 1024, knots: int = 17, t_max: float = 3.0,
           generator: torch.Generator | None = None) -> torch.Tensor:
    """z (B, D) or (B, ..., D) (flattened to (B, D')) -> scalar SIGReg statistic (differentiable in z)."""
    if z.ndim < 2:
        raise ConfigError(f"sigreg: expected a batch (B, D), got shape {tuple(z.shape)}")
    z = z.reshape(z.shape[0], -1)
    if z.shape[0] < 2:
        raise ConfigError("sigreg: need at least 2 samples in the batch")
    d = z.shape[1]
    u = torch.randn(d, n_projections, generator=generator, dtype=z.dtype).to(z.device)  # drawn on the CPU generator
    u = u / u.norm(dim=0, keepdim=True)
    x = z @ u  # (B, P)
    t = torch.linspace(0.0, t_max, knots, dtype=z.dtype, device=z.device)  # (K,)
    tx = x[:, :, None] * t  # (B, P, K)
    re = torch.cos(tx).mean(dim=0) - torch.exp(-0.5 * t ** 2)  # (P, K)
    im = torch.sin(tx).mean(dim=0)
    integrand = (re ** 2 + im ** 2) * torch.exp(-0.5 * t ** 2)
    return 2.0 * torch.trapezoid(integrand, t, dim=-1).mean()
