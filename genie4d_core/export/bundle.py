"""``genie4d export``'s folder: the graphs of one model (``graphs``), ``manifest.json`` (the checkpoint and its
SHA-256, the opset, the fixed image size, every graph's inputs and outputs) and ``parity.json`` (ONNX Runtime
against torch on held-out inputs: ``max_abs_diff``, ``mean_abs_diff`` and the latency of both at batch 1); and its
loading by the runners (``load_bundle``, :class:`Semantic4DOnnx`, :class:`OrtDenoiser`, ``use_onnx_world_model``).
Held-out inputs come from synthetic seed 1000 and up, which no training run uses."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from torch import nn

from genie4d_core.errors import ConfigError
from genie4d_core.export.graphs import refiner_graphs, semantic4d_graphs, world_model_graphs
from genie4d_core.export.onnx_graph import OPSET, GraphSpec, OrtGraph, compare_latency, export_graph, parity

MODELS = ("semantic4d", "refiner", "world-model")
FORMAT = "genie4d-onnx-1"
HELD_OUT_SEED = 1000


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_bundle(model: str, specs: list[GraphSpec], out_dir: str | Path, sources: dict[str, str],
                 image_hw: tuple[int, int] | None, opset: int = OPSET) -> dict:
    """Export every spec to OUT and write OUT/manifest.json; returns the manifest. ``sources``: role -> checkpoint
    path (their SHA-256 is recorded so that a runner refuses graphs of another checkpoint)."""
    out = Path(out_dir)
    graphs = {}
    for spec in specs:
        path = export_graph(spec, out, opset)
        graphs[spec.name] = {"file": path.name,
                             "inputs": {n: list(t.shape[1:]) for n, t in zip(spec.input_names, spec.example,
                                                                            strict=True)},
                             "outputs": list(spec.output_names)}
    import onnx
    import onnxruntime

    manifest = {"format": FORMAT, "model": model, "opset": opset, "batch": "dynamic",
                "image_hw": list(image_hw) if image_hw else None,
                "checkpoints": {role: {"path": str(p), "sha256": file_sha256(p)} for role, p in sources.items()},
                "graphs": graphs, "torch": torch.__version__, "onnx": onnx.__version__,
                "onnxruntime": onnxruntime.__version__}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return manifest


def cache_dir(sources: dict[str, str], image_hw: tuple[int, int] | None) -> Path:
    """Where a runner keeps the graphs it exported itself: $XDG_CACHE_HOME/genie4d/onnx/<the checkpoints'
    hash>/<W>x<H> (a different checkpoint or size gets its own folder)."""
    import os

    h = hashlib.sha256()
    for role in sorted(sources):
        h.update(f"{role}={file_sha256(sources[role])};".encode())
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "genie4d" / "onnx"
    return base / h.hexdigest()[:16] / (f"{image_hw[1]}x{image_hw[0]}" if image_hw else "any")


def load_bundle(folder: str | Path, model: str, sources: dict[str, str | Path] | None = None,
                image_hw: tuple[int, int] | None = None, threads: int = 1) -> dict[str, OrtGraph]:
    """The graphs of an exported folder as :class:`OrtGraph` by name. ConfigError when it is not an export of
    ``model``, was exported from other checkpoints than ``sources`` (role -> path), or for another image size."""
    d = Path(folder)
    mpath = d / "manifest.json"
    if not mpath.is_file():
        raise ConfigError(f"onnx_dir {d}: no manifest.json (write one with genie4d export --model {model})")
    try:
        m = json.loads(mpath.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"onnx_dir {d}: unreadable manifest.json: {exc}") from None
    if m.get("format") != FORMAT or m.get("model") != model:
        raise ConfigError(f"onnx_dir {d}: an export of {m.get('model')!r} ({m.get('format')}), not of {model!r}")
    for role, p in (sources or {}).items():
        if role not in m.get("checkpoints", {}):
            raise ConfigError(f"onnx_dir {d}: exported without a {role} checkpoint, and this runner loaded {p}; "
                              f"re-export with genie4d export --model {model} (or run without it)")
        want = m["checkpoints"][role].get("sha256")
        if want != file_sha256(p):
            raise ConfigError(f"onnx_dir {d}: exported from another {role} checkpoint than {p}; re-export with "
                              f"genie4d export --model {model}")
    if image_hw is not None and m.get("image_hw") and tuple(m["image_hw"]) != tuple(image_hw):
        raise ConfigError(f"onnx_dir {d}: exported for {m['image_hw'][1]}x{m['image_hw'][0]} images, the input is "
                          f"{image_hw[1]}x{image_hw[0]}; re-export with --height {image_hw[0]} --width {image_hw[1]}")
    graphs = {}
    for name, g in m["graphs"].items():
        path = d / g["file"]
        if not path.is_file():
            raise ConfigError(f"onnx_dir {d}: {g['file']} is missing")
        graphs[name] = OrtGraph(path, threads)
    return graphs


def check_bundle(specs: list[GraphSpec], graphs: dict[str, OrtGraph], held_out: dict[str, list[tuple]],
                 repeats: int = 20) -> dict[str, dict]:
    """Parity of every graph on its held-out input sets and the latency of both backends at batch 1."""
    report = {}
    for spec in specs:
        sets = held_out.get(spec.name) or [spec.example]
        row = parity(spec, graphs[spec.name], sets)
        one = next((s for s in sets if s[0].shape[0] == 1), spec.example)
        row.update(compare_latency(spec, graphs[spec.name], one, repeats))
        report[spec.name] = row
    return report


# --- semantic 4D -----------------------------------------------------------------------------------------------------
def held_out_images(preset: str, resolution_scale: float, multiple: int, hw: tuple[int, int] | None,
                    n: int = 4) -> torch.Tensor:
    """[n, 3, H, W] frames of held-out synthetic sequence HELD_OUT_SEED (resized to ``hw`` when given)."""
    from genie4d_core.semantic4d.data import SequenceFrames

    seq = SequenceFrames(preset, HELD_OUT_SEED, 1.0, resolution_scale, multiple=multiple)
    step = max(1, seq.n_frames // n)
    img = torch.stack([torch.from_numpy(seq.frame(k * step)["image"]) for k in range(n)])
    if hw is not None and tuple(img.shape[-2:]) != tuple(hw):
        img = nn.functional.interpolate(img, size=hw, mode="bilinear", align_corners=False).clamp(0, 1)
    return img


def semantic4d_specs(model: nn.Module, encoder: nn.Module | None, probe: nn.Module | None,
                     image_hw: tuple[int, int]) -> list[GraphSpec]:
    return semantic4d_graphs(model, encoder, probe, torch.rand(1, 3, *image_hw))


class Semantic4DOnnx:
    """The pieces :class:`~genie4d_core.semantic4d.infer.Semantic4DRunner` calls, run in ONNX Runtime."""

    def __init__(self, graphs: dict[str, OrtGraph]) -> None:
        self.graphs = graphs

    def features(self, image: torch.Tensor) -> torch.Tensor:
        return self.graphs["semantic_encoder"](image)

    def tokens(self, image: torch.Tensor, sem: torch.Tensor | None) -> torch.Tensor:
        g = self.graphs["frame_tokens"]
        return g(image, sem) if len(g.input_names) == 2 else g(image)

    def decode(self, ti: torch.Tensor, tj: torch.Tensor, img_i: torch.Tensor, img_j: torch.Tensor):
        from genie4d_core.semantic4d.model import PairOutput

        g = self.graphs["pair_decoder"]
        out = g(ti, tj, img_i, img_j) if len(g.input_names) == 4 else g(ti, tj)
        return PairOutput(*out)

    def probe_logits(self, sem: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        return self.graphs["label_probe"](sem, image)


class OrtDenoiser:
    """A refiner's denoiser with ``condition`` and the step in ONNX Runtime; the state's (un)patching and the DDIM
    loop stay the torch net's."""

    def __init__(self, net: nn.Module, graphs: dict[str, OrtGraph]) -> None:
        self.torch_net, self.graphs = net, graphs

    def condition(self, xc_n: torch.Tensor, F_i: torch.Tensor, F_j: torch.Tensor):
        from genie4d_core.semantic4d.refiner import Conditioning

        return Conditioning(*self.graphs["refiner_condition"](xc_n, F_i, F_j))

    def __call__(self, z: torch.Tensor, t: torch.Tensor, cond) -> torch.Tensor:
        return self.graphs["refiner_denoise"](z, t, cond.c0, cond.c1, cond.film1, cond.film0)

    def __getattr__(self, name: str):  # state_shape, state_maps, cfg, ... of the torch net
        return getattr(self.torch_net, name)


def refiner_specs(refiner, out, fused_i: torch.Tensor, fused_j: torch.Tensor) -> list[GraphSpec]:
    """Refiner graphs for one backbone output ``out`` (PairOutput, batch 1) and the frames' fused tokens."""
    from genie4d_core.semantic4d.refiner import pointmap_scale, tokens_to_grid

    H, W = out.X_track.shape[-2:]
    xc = torch.cat([out.X_track, out.X_recon], dim=1).float()
    return refiner_graphs(refiner.net, xc / pointmap_scale(xc), tokens_to_grid(fused_i.float(), H, W),
                          tokens_to_grid(fused_j.float(), H, W))


# --- world model -----------------------------------------------------------------------------------------------------
class _LeadingDims(nn.Module):
    """A graph over [B, ...] called with any leading dims, like ``StateEncoder`` ([..., n, 3] -> [..., T, d])."""

    def __init__(self, graph: OrtGraph, trailing_in: int) -> None:
        super().__init__()
        self.graph, self.trailing_in = graph, trailing_in

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[: x.ndim - self.trailing_in]
        y = self.graph(x.reshape(-1, *x.shape[x.ndim - self.trailing_in:]))
        return y.reshape(*lead, *y.shape[1:])


def use_onnx_world_model(model: nn.Module, graphs: dict[str, OrtGraph]) -> nn.Module:
    """``model`` with its encoder, latent-action MLP, predictor and decoder replaced by the exported graphs (the
    codebook and the glue between the pieces stay the torch model's)."""
    model.encoder = _LeadingDims(graphs["state_encoder"], 2)
    model.lam.net = graphs["latent_action"]
    model.predictor = graphs["predictor"]
    model.decoder = graphs["point_decoder"]
    return model


def world_model_specs(model: nn.Module, n_points: int) -> list[GraphSpec]:
    return world_model_graphs(model, torch.randn(2, n_points, 3))


def export_for_runner(model: nn.Module, encoder: nn.Module | None, probe: nn.Module | None, refiner,
                      image_hw: tuple[int, int], out_dir: Path, sources: dict[str, str]) -> None:
    """Export what a semantic-4D runner loaded (backbone, encoder, probe and, when present, the refiner's graphs
    into OUT/refiner) for one image size: the runner's cache when no ``onnx_dir`` is given."""
    specs = semantic4d_specs(model, encoder, probe, image_hw)
    write_bundle("semantic4d", specs, out_dir, {k: v for k, v in sources.items() if k != "refiner"}, image_hw)
    if refiner is not None:
        img = torch.rand(1, 3, *image_hw)
        sem = encoder.encode(img) if encoder is not None and model.cfg.use_adapter else None
        with torch.no_grad():
            o = model(img, img, sem, sem)
        write_bundle("refiner", refiner_specs(refiner, o, o.F_fused_i, o.F_fused_j), out_dir / "refiner",
                     {k: v for k, v in sources.items() if k in ("refiner", "semantic4d")}, image_hw)

