"""The graphs each learned model is cut into: exactly the pieces its runner calls, so that a node with
``backend:=onnxruntime`` runs the same computation as with torch.

* semantic4d: ``semantic_encoder`` (image -> frozen features), ``frame_tokens`` (image [+ features] -> fused tokens,
  once per keyframe), ``pair_decoder`` (two frames' tokens -> both heads), ``label_probe`` (features + image -> class
  logits) and ``backbone`` (the whole pair forward, for the latency comparison);
* refiner: ``refiner_condition`` (once per pair) and ``refiner_denoise`` (one sampling step; the DDIM loop and its
  seeded noise stay in the caller, so both backends draw the same noise);
* world-model: ``state_encoder``, ``latent_action`` (continuous action before the codebook), ``predictor``,
  ``point_decoder``.
Image sizes are fixed at export (the attention layouts are traced); the batch is dynamic.
"""
from __future__ import annotations

import torch
from torch import nn

from genie4d_core.export.onnx_graph import GraphSpec
from genie4d_core.semantic4d.model import PairwiseModel


class _SemanticEncoder(nn.Module):
    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.encoder._features(image).float()


class _FrameTokens(nn.Module):
    def __init__(self, model: PairwiseModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor, sem: torch.Tensor | None = None) -> torch.Tensor:
        tok, _, _ = self.model.encode_frame(image)
        return self.model.inject(tok, sem) if self.model.cfg.use_adapter else tok


class _PairDecoder(nn.Module):
    def __init__(self, model: PairwiseModel, h: int, w: int) -> None:
        super().__init__()
        self.model, self.h, self.w = model, h, w

    def forward(self, ti: torch.Tensor, tj: torch.Tensor, img_i: torch.Tensor | None = None,
                img_j: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        o = self.model.decode(ti, tj, self.h, self.w, img_i, img_j)
        return o.X_track, o.conf_track, o.X_recon, o.conf_recon


class _Backbone(nn.Module):
    def __init__(self, model: PairwiseModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, img_i: torch.Tensor, img_j: torch.Tensor, sem_i: torch.Tensor | None = None,
                sem_j: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        o = self.model(img_i, img_j, sem_i, sem_j)
        return o.X_track, o.conf_track, o.X_recon, o.conf_recon


class _Probe(nn.Module):
    def __init__(self, probe: nn.Module) -> None:
        super().__init__()
        self.probe = probe

    def forward(self, sem: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        return self.probe(sem, image)


HEADS = ("X_track", "conf_track", "X_recon", "conf_recon")


def semantic4d_graphs(model: PairwiseModel, encoder: nn.Module | None, probe: nn.Module | None,
                      image: torch.Tensor) -> list[GraphSpec]:
    """Graphs of a pairwise model (+ its frozen encoder and label probe) for images shaped like ``image``
    [1, 3, H, W] (0..1)."""
    model.eval()
    pix = model.cfg.pixel_head_channels > 0
    sem = encoder._features(image).float() if encoder is not None else None
    specs: list[GraphSpec] = []
    if encoder is not None:
        specs.append(GraphSpec("semantic_encoder", _SemanticEncoder(encoder), (image,), ("image",), ("sem",)))
    adapter = model.cfg.use_adapter
    tok_in = (image, sem) if adapter else (image,)
    specs.append(GraphSpec("frame_tokens", _FrameTokens(model), tok_in, ("image", "sem")[: len(tok_in)],
                           ("tokens",)))
    with torch.no_grad():
        tok = _FrameTokens(model)(*tok_in)
    p = model.cfg.patch_size
    h, w = image.shape[-2] // p, image.shape[-1] // p
    dec_in = (tok, tok, image, image) if pix else (tok, tok)
    specs.append(GraphSpec("pair_decoder", _PairDecoder(model, h, w), dec_in,
                           ("tokens_i", "tokens_j", "image_i", "image_j")[: len(dec_in)], HEADS))
    bb_in = (image, image, sem, sem) if adapter else (image, image)
    specs.append(GraphSpec("backbone", _Backbone(model), bb_in, ("image_i", "image_j", "sem_i", "sem_j")[: len(bb_in)],
                           HEADS))
    if probe is not None:
        if sem is None:
            raise ValueError("semantic4d_graphs: a label probe needs the semantic encoder")
        specs.append(GraphSpec("label_probe", _Probe(probe.eval()), (sem, image), ("sem", "image"), ("logits",)))
    return specs


class _RefinerCondition(nn.Module):
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, xc_n: torch.Tensor, F_i: torch.Tensor, F_j: torch.Tensor) -> tuple[torch.Tensor, ...]:
        c = self.net.condition(xc_n, F_i, F_j)
        return c.c0, c.c1, c.film1, c.film0


class _RefinerDenoise(nn.Module):
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, z: torch.Tensor, t: torch.Tensor, c0: torch.Tensor, c1: torch.Tensor, film1: torch.Tensor,
                film0: torch.Tensor) -> torch.Tensor:
        from genie4d_core.semantic4d.refiner import Conditioning

        with torch.enable_grad():  # the timestep path is computed, not taken from the inference memo
            return self.net(z, t, Conditioning(c0, c1, film1, film0)).detach()


def refiner_graphs(net: nn.Module, xc_n: torch.Tensor, F_i: torch.Tensor, F_j: torch.Tensor) -> list[GraphSpec]:
    """Graphs of a refiner's denoiser for one pair's normalised coarse maps xc_n [1, 6, H, W] and fused token grids
    F_i, F_j [1, D, h, w]."""
    net.eval()
    with torch.no_grad():
        cond = _RefinerCondition(net)(xc_n, F_i, F_j)
    z = torch.randn(net.state_shape(1, xc_n.shape[-2], xc_n.shape[-1]))
    t = torch.full((1,), 500, dtype=torch.long)
    return [GraphSpec("refiner_condition", _RefinerCondition(net), (xc_n, F_i, F_j), ("xc_n", "F_i", "F_j"),
                      ("c0", "c1", "film1", "film0")),
            GraphSpec("refiner_denoise", _RefinerDenoise(net), (z, t, *cond),
                      ("z", "t", "c0", "c1", "film1", "film0"), ("x0",))]


class _Call(nn.Module):
    """A bound method of a submodule as a module (the graph's forward)."""

    def __init__(self, owner: nn.Module, method: str) -> None:
        super().__init__()
        self.owner, self.method = owner, method

    def forward(self, *args: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, ...]:
        return getattr(self.owner, self.method)(*args)


def inputs_of(module: nn.Module, call) -> tuple[list[torch.Tensor], object]:
    """(the first positional inputs ``module`` receives while ``call()`` runs, what ``call()`` returns)."""
    seen: list[torch.Tensor] = []
    h = module.register_forward_pre_hook(lambda _m, args: seen.append(args[0]))
    try:
        result = call()
    finally:
        h.remove()
    return seen, result


def world_model_graphs(model: nn.Module, points: torch.Tensor) -> list[GraphSpec]:
    """Graphs of a world model for object point sets shaped like ``points`` [B, n, 3] (B >= 2 windows' steps).
    ``latent_action`` is the latent-action MLP (``lam.net``) on the features ``lam.encode`` gives it (latents and
    motion features): the glue before it stays the torch model's."""
    from functools import partial

    from genie4d_core.worldmodel.model import pair_motion

    model.eval()
    cfg = model.cfg
    with torch.no_grad():
        z = model.encoder(points)
        motion = pair_motion(points[:-1], points[1:]) if cfg.lam_motion else None
        seen, _ = inputs_of(model.lam.net, partial(model.lam.encode, z[:-1], z[1:], motion))
        action = model.lam.vq.lookup(torch.zeros(len(points), dtype=torch.long))
    ctx = torch.stack([z] * cfg.context, dim=1)  # (B, C, T, d)
    return [GraphSpec("state_encoder", _Call(model.encoder, "forward"), (points,), ("points",), ("z",)),
            GraphSpec("latent_action", _Call(model.lam.net, "forward"), (seen[0],), ("features",), ("action",)),
            GraphSpec("predictor", _Call(model.predictor, "forward"), (ctx, action), ("context", "action"),
                      ("z_next",)),
            GraphSpec("point_decoder", _Call(model.decoder, "forward"), (z,), ("z",), ("points", "centroid"))]
