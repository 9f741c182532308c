"""Settings of the on-line runners that a node and an evaluation both drive: one definition, which the node's
schema extends (``Semantic4DSettings`` is a ``RunnerConfig`` plus the node's own fields), so the node runs what the
evaluation measured."""
from __future__ import annotations

from dataclasses import dataclass

from genie4d_core.config.schema import setting
from genie4d_core.errors import ConfigError


@dataclass(frozen=True)
class RunnerConfig:
    """Settings of :class:`genie4d_core.semantic4d.infer.Semantic4DRunner`."""

    checkpoint: str = setting("")
    """Pairwise-model checkpoint (empty = the shipped adapter_semloss.pt)."""
    labels_checkpoint: str = setting("")
    """Label-probe checkpoint (empty = the shipped labels.pt, 'none' = no labels, all 0)."""
    refiner: str = setting("auto")
    """'auto' (the diffusion refiner when its checkpoint is installed), 'none', or a refiner checkpoint path."""
    reanchor_every: int = setting(10, min=1, max=1000)
    """Keyframes per reference keyframe (the newest keyframe becomes the reference after this many)."""
    clip_window: int = setting(4, min=1, max=64)
    """Keyframe results in one output (the newest and up to clip_window - 1 before it)."""
    max_points: int = setting(4000, min=1, max=1_000_000)
    """At most this many points per output (reference pixels are subsampled on a regular grid), plus, with
    ``surface``, the newest keyframe's pixels labelled a dynamic class (all of them)."""
    target_height: int = setting(120, unit="px", min=16, max=1024)
    """Rows of the model input (the model was trained at 160 x 120)."""
    max_width: int = setting(224, unit="px", min=16, max=4096)
    """At most this many columns after resizing (centre crop)."""
    surface: bool = setting(True)
    """Each output also carries the newest keyframe's own surface: its pixels at its time (the sampling grid and every
    pixel labelled a dynamic class; from its depth when the keyframe has one, else the reconstruction head),
    labelled on that keyframe, ``t`` 0 and ``track_id`` 0 (no track).
    The tracking head follows the reference's pixels and barely moves with movers; the world model reads objects
    from this surface."""
    min_track_confidence: float = setting(0.0, min=0.0, max=0.99)
    """Drop points whose track confidence (0..1) is below this."""
    min_baseline_m: float = setting(0.05, unit="m", min=0.001, max=100.0)
    """VIO baseline needed for a scale estimate from it (when keyframes carry no depth)."""
    prior_depth_m: float = setting(3.0, unit="m", min=0.1, max=1000.0)
    """Median scene depth assumed before any depth / VIO-baseline scale exists."""
    threads: int = setting(1, min=1, max=64)
    """torch (or ONNX Runtime) intra-op threads."""
    backend: str = setting("torch", choices=("torch", "onnxruntime"))
    """Where the networks run: ``torch``, or ``onnxruntime`` (CPU execution provider) on graphs exported from the
    very checkpoints loaded here (``genie4d export``)."""
    onnx_dir: str = setting("")
    """backend onnxruntime: a ``genie4d export --model semantic4d`` folder (with the refiner's graphs in
    ``refiner/`` when a refiner runs); empty = export the loaded checkpoints at the first keyframe of each image
    size into the cache (``$XDG_CACHE_HOME/genie4d/onnx``)."""
    device: str = setting("cpu", choices=("cpu", "cuda", "auto"))
    """backend torch: ``cpu``, ``cuda`` or ``auto`` (CUDA when available)."""

    def validate(self) -> RunnerConfig:
        """Self, or a ConfigError naming the first setting out of range (for configs built in code)."""
        checks = [(self.reanchor_every >= 1, "reanchor_every must be >= 1"),
                  (self.clip_window >= 1, "clip_window must be >= 1"),
                  (self.max_points >= 1, "max_points must be >= 1"),
                  (16 <= self.target_height <= 1024, "target_height must be in 16..1024"),
                  (self.max_width >= 16, "max_width must be >= 16"),
                  (0.0 <= self.min_track_confidence < 1.0, "min_track_confidence must be in [0, 1)"),
                  (self.min_baseline_m > 0, "min_baseline_m must be > 0"),
                  (self.prior_depth_m > 0, "prior_depth_m must be > 0"), (self.threads >= 1, "threads >= 1"),
                  (self.backend in ("torch", "onnxruntime"), f"backend {self.backend!r}: torch or onnxruntime"),
                  (self.backend == "torch" or self.device == "cpu",
                   f"device {self.device!r}: the onnxruntime backend runs on the CPU (device cpu)"),
                  (self.backend == "onnxruntime" or not self.onnx_dir, "onnx_dir is read by backend onnxruntime only")]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(f"semantic4d runner: {msg}")
        return self
