"""Vector quantiser of the latent actions: a small codebook (8 entries) with the straight-through estimator,
codebook + commitment losses, usage statistics and dead-code restart (the codes start on K inputs of the first
training batch)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from genie4d_core.errors import ConfigError


@dataclass
class VQOutput:
    quantized: torch.Tensor
    """(B, D) straight-through quantised vectors (forward: the code; backward: identity to the input)."""
    index: torch.Tensor
    """(B,) int64 code indices."""
    loss: torch.Tensor
    """Scalar codebook loss ‖sg[e] − c‖² + commitment · ‖e − sg[c]‖²."""
    distances: torch.Tensor
    """(B, K) squared distances of each input to each code."""


class VectorQuantizer(nn.Module):
    """K codes of dimension D. ``usage`` is an exponential moving average of the code frequencies (training only);
    :meth:`restart_dead_codes` moves codes whose usage fell below ``dead_fraction / K`` onto random recent inputs."""

    def __init__(self, n_codes: int = 8, dim: int = 16, commitment: float = 0.25, usage_decay: float = 0.95,
                 dead_fraction: float = 0.1) -> None:
        super().__init__()
        if n_codes < 2 or dim < 1:
            raise ConfigError(f"VectorQuantizer: need n_codes >= 2 and dim >= 1, got {n_codes}, {dim}")
        self.n_codes, self.dim = n_codes, dim
        self.commitment, self.usage_decay, self.dead_fraction = commitment, usage_decay, dead_fraction
        self.codebook = nn.Parameter(torch.randn(n_codes, dim) * 0.5)
        self.register_buffer("usage", torch.full((n_codes,), 1.0 / n_codes))
        self.register_buffer("restarts", torch.zeros(n_codes, dtype=torch.long))
        self.register_buffer("initialized", torch.zeros((), dtype=torch.bool))

    def distances(self, e: torch.Tensor) -> torch.Tensor:
        """e (B, D) -> (B, K) squared Euclidean distances to the codes."""
        return (e.pow(2).sum(1, keepdim=True) - 2 * e @ self.codebook.t() + self.codebook.pow(2).sum(1)[None])

    def lookup(self, index: torch.Tensor) -> torch.Tensor:
        """(B,) int code indices -> (B, D) codes."""
        if index.numel() and (int(index.min()) < 0 or int(index.max()) >= self.n_codes):
            raise ConfigError(f"latent action index out of range [0, {self.n_codes}): {index.tolist()}")
        return self.codebook[index]

    def forward(self, e: torch.Tensor) -> VQOutput:
        """e (B, D) continuous latent actions -> :class:`VQOutput`; updates ``usage`` in training mode."""
        if self.training and not bool(self.initialized) and len(e) >= self.n_codes:
            with torch.no_grad():  # data-dependent initialisation: K distinct inputs of the first batch
                self.codebook.data.copy_(e.detach()[torch.randperm(len(e))[: self.n_codes]])
                self.initialized.fill_(True)
        d = self.distances(e)
        idx = d.argmin(dim=1)
        c = self.codebook[idx]
        loss = (e.detach() - c).pow(2).mean() + self.commitment * (e - c.detach()).pow(2).mean()
        q = e + (c - e).detach()
        if self.training:
            with torch.no_grad():
                freq = torch.bincount(idx, minlength=self.n_codes).float() / max(len(idx), 1)
                self.usage.mul_(self.usage_decay).add_((1 - self.usage_decay) * freq)
                self._last_inputs = e.detach()
        return VQOutput(q, idx, loss, d)

    @torch.no_grad()
    def restart_dead_codes(self, inputs: torch.Tensor | None = None, generator: torch.Generator | None = None
                           ) -> list[int]:
        """Re-initialise every code whose EMA usage < dead_fraction / K onto a random input vector (of ``inputs``
        (B, D), default the last training batch) plus a little noise; their usage is reset to 1/K. Returns the
        restarted code indices."""
        x = inputs if inputs is not None else getattr(self, "_last_inputs", None)
        if x is None or len(x) == 0:
            return []
        dead = torch.nonzero(self.usage < self.dead_fraction / self.n_codes).flatten().tolist()
        if not dead:
            return []
        pick = torch.randint(0, len(x), (len(dead),), generator=generator).to(x.device)  # the CPU generator's draws
        noise = 0.01 * x.std() * torch.randn(len(dead), self.dim, generator=generator).to(x.device)
        self.codebook.data[dead] = x[pick] + noise
        self.usage[dead] = 1.0 / self.n_codes
        self.restarts[dead] += 1
        return dead
