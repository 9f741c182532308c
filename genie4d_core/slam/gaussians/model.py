"""The Gaussian map's parameters (``GaussianModel``) and the differentiable maps from raw parameters to geometry.

Raw (optimised) parameters, N Gaussians, world frame:
``means`` (N, 3) [m]; ``quats_wxyz`` (N, 4) unnormalised rotation quaternion (w first, as the 3DGS PLY ``rot_*``);
``log_scales`` (N, 3) log of the per-axis standard deviation [log m]; ``opacity_logits`` (N,) logit of the opacity;
``f_dc`` (N, 3) degree-0 spherical-harmonic colour, ``rgb = 0.5 + SH_C0 * f_dc`` (the 3DGS convention).
"""
from __future__ import annotations

import torch

SH_C0 = 0.28209479177387814
"""Degree-0 real spherical-harmonic constant: rgb = 0.5 + SH_C0 · f_dc."""

PARAM_NAMES = ("means", "quats_wxyz", "log_scales", "opacity_logits", "f_dc")


def quat_wxyz_to_rotmat(q_wxyz: torch.Tensor) -> torch.Tensor:
    """(N, 4) quaternions (w x y z, any norm) -> (N, 3, 3) rotation matrices (differentiable)."""
    q = q_wxyz / q_wxyz.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape((*q.shape[:-1], 3, 3))


def covariances(quats_wxyz: torch.Tensor, log_scales: torch.Tensor) -> torch.Tensor:
    """(N, 4) quaternions, (N, 3) log-scales -> (N, 3, 3) world covariances Σ = R S Sᵀ Rᵀ [m²]."""
    R = quat_wxyz_to_rotmat(quats_wxyz)
    M = R * torch.exp(log_scales)[:, None, :]
    return M @ M.transpose(1, 2)


def inverse_sigmoid(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(1e-6, 1 - 1e-6)
    return torch.log(x / (1 - x))


class GaussianModel:
    """A set of anisotropic 3D Gaussians with SH-degree-0 colour. Tensors are leaf tensors with ``requires_grad``
    so that an optimiser can own them; ``replace`` swaps in a new set (after densify / prune / add)."""

    def __init__(self, means: torch.Tensor, quats_wxyz: torch.Tensor, log_scales: torch.Tensor,
                 opacity_logits: torch.Tensor, f_dc: torch.Tensor) -> None:
        n = means.shape[0]
        shapes = {"means": (n, 3), "quats_wxyz": (n, 4), "log_scales": (n, 3), "opacity_logits": (n,), "f_dc": (n, 3)}
        vals = dict(zip(PARAM_NAMES, (means, quats_wxyz, log_scales, opacity_logits, f_dc), strict=True))
        for k, v in vals.items():
            if tuple(v.shape) != shapes[k]:
                raise ValueError(f"GaussianModel.{k}: expected shape {shapes[k]}, got {tuple(v.shape)}")
        self.means = means.detach().clone().requires_grad_(True)
        self.quats_wxyz = quats_wxyz.detach().clone().requires_grad_(True)
        self.log_scales = log_scales.detach().clone().requires_grad_(True)
        self.opacity_logits = opacity_logits.detach().clone().requires_grad_(True)
        self.f_dc = f_dc.detach().clone().requires_grad_(True)

    # ------------------------------------------------------------------ construction
    @classmethod
    def empty(cls, dtype: torch.dtype = torch.float32) -> GaussianModel:
        z = lambda *s: torch.zeros(*s, dtype=dtype)  # noqa: E731
        return cls(z(0, 3), z(0, 4), z(0, 3), z(0), z(0, 3))

    @classmethod
    def from_points(cls, points_m: torch.Tensor, rgb: torch.Tensor, scale_m: torch.Tensor,
                    opacity: float = 0.5) -> GaussianModel:
        """Isotropic Gaussians at ``points_m`` (N, 3) with colours ``rgb`` (N, 3) in [0, 1] and standard deviations
        ``scale_m`` (N,) [m]."""
        n = points_m.shape[0]
        dt = points_m.dtype
        q = torch.zeros(n, 4, dtype=dt)
        q[:, 0] = 1.0
        return cls(points_m, q, torch.log(scale_m.clamp_min(1e-6))[:, None].expand(n, 3).clone(),
                   inverse_sigmoid(torch.full((n,), opacity, dtype=dt)), (rgb.to(dt) - 0.5) / SH_C0)

    # ------------------------------------------------------------------ accessors
    def __len__(self) -> int:
        return int(self.means.shape[0])

    def params(self) -> list[torch.Tensor]:
        """The five leaf tensors in ``PARAM_NAMES`` order."""
        return [self.means, self.quats_wxyz, self.log_scales, self.opacity_logits, self.f_dc]

    @property
    def opacities(self) -> torch.Tensor:
        """(N,) opacity in (0, 1)."""
        return torch.sigmoid(self.opacity_logits)

    @property
    def scales(self) -> torch.Tensor:
        """(N, 3) standard deviations along the Gaussian's own axes [m]."""
        return torch.exp(self.log_scales)

    @property
    def rgb(self) -> torch.Tensor:
        """(N, 3) colour in [0, 1] (SH degree 0, clamped)."""
        return (0.5 + SH_C0 * self.f_dc).clamp(0.0, 1.0)

    def detached(self) -> dict[str, torch.Tensor]:
        """Raw parameters without grad, by name."""
        return {k: v.detach() for k, v in zip(PARAM_NAMES, self.params(), strict=True)}

    def replace(self, **raw: torch.Tensor) -> None:
        """Swap in new raw parameters (every name in ``PARAM_NAMES``), as fresh leaf tensors."""
        fresh = GaussianModel(*(raw[k] for k in PARAM_NAMES))
        for k in PARAM_NAMES:
            setattr(self, k, getattr(fresh, k))

    def select(self, keep: torch.Tensor) -> dict[str, torch.Tensor]:
        """Raw parameters of the Gaussians where ``keep`` (N,) bool is true."""
        return {k: v[keep] for k, v in self.detached().items()}

    def extend(self, other: dict[str, torch.Tensor]) -> None:
        """Append raw parameters ``other`` (same names) to this model."""
        cur = self.detached()
        self.replace(**{k: torch.cat([cur[k], other[k].to(cur[k].dtype)]) for k in PARAM_NAMES})
