"""One ONNX graph: export from a torch module (TorchScript exporter, dynamic batch), ``onnx.checker``, an ONNX
Runtime CPU session, parity against torch and latency of both."""
from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from genie4d_core.errors import ConfigError

OPSET = 17
"""Default ONNX opset (>= 17: LayerNormalization is a native op)."""


@dataclass
class GraphSpec:
    """A torch callable to export as one graph: ``module(*example)`` returns a tensor or a tuple of tensors. Axis 0
    of every input and output is the batch (dynamic); other sizes are fixed at the example's."""

    name: str
    module: nn.Module
    example: tuple[torch.Tensor, ...]
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    batch_dynamic: bool = True

    def run_torch(self, inputs: Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
        with torch.no_grad():
            out = self.module(*inputs)
        return out if isinstance(out, tuple) else (out,)


def _require_onnx() -> tuple[object, object]:
    try:
        import onnx
        import onnxruntime
    except ImportError as exc:
        raise ConfigError(f"ONNX export and the onnxruntime backend need the onnx and onnxruntime packages "
                          f"(pinned in requirements/constants.txt; make setup installs them): {exc}") from None
    return onnx, onnxruntime


def export_graph(spec: GraphSpec, out_dir: Path, opset: int = OPSET) -> Path:
    """Write OUT/<name>.onnx and check it with ``onnx.checker``; returns the path."""
    onnx, _ = _require_onnx()
    if opset < 17:
        raise ConfigError(f"opset {opset}: genie4d exports opset >= 17")
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{spec.name}.onnx"
    axes = {n: {0: "batch"} for n in (*spec.input_names, *spec.output_names)} if spec.batch_dynamic else None
    spec.module.eval()
    # not under no_grad (also when the caller is): there, attention takes a fast path with no ONNX symbolic
    with warnings.catch_warnings(), torch.enable_grad():
        warnings.simplefilter("ignore")  # TracerWarnings about fixed sizes (parity runs at two batch sizes)
        torch.onnx.export(spec.module, spec.example, str(path), dynamo=False, opset_version=opset,
                          input_names=list(spec.input_names), output_names=list(spec.output_names),
                          dynamic_axes=axes, do_constant_folding=True)
    onnx.checker.check_model(onnx.load(str(path)), full_check=True)
    return path


def ort_session(path: Path, threads: int = 1) -> object:
    """An ONNX Runtime session on the CPU execution provider with ``threads`` intra-op threads."""
    _, ort = _require_onnx()
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, int(threads))
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


class OrtGraph(nn.Module):
    """An exported graph called like the torch module it replaces: torch tensors in (CPU, any float dtype is cast
    to the graph's), a tensor (one output) or a tuple of tensors out. Has no parameters."""

    def __init__(self, path: Path, threads: int = 1) -> None:
        super().__init__()
        self.path = Path(path)
        self.session = ort_session(self.path, threads)
        self.input_names = [i.name for i in self.session.get_inputs()]
        self._dtypes = [np.int64 if "int64" in i.type else np.float32 for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]

    def run_numpy(self, *arrays: np.ndarray) -> list[np.ndarray]:
        if len(arrays) != len(self.input_names):
            raise ConfigError(f"{self.path.name}: expects inputs {self.input_names}, got {len(arrays)}")
        feed = {n: np.ascontiguousarray(a, dtype=dt) for n, a, dt in zip(self.input_names, arrays, self._dtypes,
                                                                          strict=True)}
        return self.session.run(self.output_names, feed)

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, ...]:
        outs = [torch.from_numpy(o) for o in self.run_numpy(*(t.detach().cpu().numpy() for t in tensors))]
        return outs[0] if len(outs) == 1 else tuple(outs)


def parity(spec: GraphSpec, graph: OrtGraph, inputs: Sequence[Sequence[torch.Tensor]]) -> dict[str, float]:
    """max / mean |ONNX Runtime − torch| over every output element of every input set."""
    diffs = []
    for ins in inputs:
        ref = spec.run_torch(ins)
        got = graph.run_numpy(*(t.numpy() for t in ins))
        if len(ref) != len(got):
            raise ConfigError(f"{spec.name}: torch gives {len(ref)} outputs, ONNX Runtime {len(got)}")
        for r, g in zip(ref, got, strict=True):
            if tuple(r.shape) != tuple(g.shape):
                raise ConfigError(f"{spec.name}: output shape {tuple(g.shape)} in ONNX Runtime, {tuple(r.shape)} "
                                  f"in torch (a size fixed at export?)")
            diffs.append(np.abs(g.astype(np.float64) - r.double().numpy()).ravel())
    d = np.concatenate(diffs) if diffs else np.zeros(1)
    return {"max_abs_diff": float(d.max()), "mean_abs_diff": float(d.mean()), "input_sets": len(inputs)}


def latency_ms(fn: Callable[[], object], repeats: int = 20, warmup: int = 3) -> float:
    """Median wall time of ``fn()`` [ms]."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def compare_latency(spec: GraphSpec, graph: OrtGraph, inputs: Sequence[torch.Tensor], repeats: int = 20
                    ) -> dict[str, float]:
    """Median latency of torch (``torch.get_num_threads()`` threads) and of the session on the same inputs [ms]."""
    arrays = [t.numpy() for t in inputs]
    torch_ms = latency_ms(lambda: spec.run_torch(inputs), repeats)
    ort_ms = latency_ms(lambda: graph.run_numpy(*arrays), repeats)
    return {"torch_ms": round(torch_ms, 3), "onnxruntime_ms": round(ort_ms, 3), "batch": int(inputs[0].shape[0])}
