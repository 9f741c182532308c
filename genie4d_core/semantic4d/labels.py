"""Per-pixel semantic labels for the 4D points: a small probe on the frozen EfficientNet-Lite0 features.

The pairwise model has no label head. :class:`LabelProbe` is a small conv head over the stride-8 EfficientNet-Lite0
features upsampled (bilinear) to the image grid and concatenated with the pixel's own RGB: two 1x1 layers
(``kernel_size`` 1; ``hidden`` = 0 makes it a plain linear probe) or three layers that read each pixel's
neighbourhood (``kernel_size`` 3: 3x3, 3x3 dilated by 2, 1x1; trained on whole frames, the dynamic classes weighted
by ``dynamic_weight``), predicting the synthetic class table (``genie4d_core.synth.CLASS_TABLE``:
sky, road, crosswalk, sidewalk, building, vegetation, plain_wall, cyclist, pedestrian). The encoder stays frozen; the
features are the ones the Semantic Injection Adapter already consumes, so labelling a keyframe costs only the probe.

Training data: ``tum-dynamic`` sequences (training seeds), one frame in ``frame_step``; every frame is seen both in
colour and as grey replicated to RGB (mono cameras such as EuRoC's). Evaluation: pixel accuracy and mIoU on held-out
seeds (>= 1000). The shipped checkpoint (``checkpoints/labels.pt``) and its figures are described in the checkpoints
README.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from genie4d_core.errors import ConfigError
from genie4d_core.semantic4d.encoders import EncoderConfig, SemanticEncoder, build_encoder
from genie4d_core.synth.scene import DYNAMIC_CLASS_IDS

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
DEFAULT_CHECKPOINT = CHECKPOINT_DIR / "labels.pt"


def class_names() -> tuple[str, ...]:
    """Label names indexed by class id (the synthetic class table; 0 = sky / no surface)."""
    from genie4d_core.synth import CLASS_TABLE

    return tuple(c.name for c in sorted(CLASS_TABLE, key=lambda c: c.class_id))


@dataclass(frozen=True)
class ProbeConfig:
    """Shape of the probe and the frozen encoder it reads."""

    encoder: EncoderConfig = field(default_factory=lambda: EncoderConfig(name="efficientnet-lite0",
                                                                        efficientnet_stride=8))
    """Frozen semantic encoder (the one the shipped pairwise model's adapter uses)."""
    feature_channels: int = 40
    """Channels of the encoder's feature map (40 for EfficientNet-Lite0 stride 8)."""
    hidden: int = 32
    """Hidden width of the two-layer 1x1-conv head (0 = a linear probe)."""
    use_rgb: bool = True
    """Concatenate the pixel's RGB (0..1) to the upsampled features."""
    n_classes: int = 9
    """Classes predicted (the synthetic class table)."""
    kernel_size: int = 3
    """Spatial extent of the head's convolutions: 1 = per pixel (two 1x1 layers), 3 = each layer also reads its 3 x 3
    neighbourhood (a second hidden layer, dilated by 2), so a label can follow an object's outline rather than the
    stride-8 feature grid."""


@dataclass(frozen=True)
class ProbeTrainConfig:
    """One training run of the probe (stored in the checkpoint)."""

    probe: ProbeConfig = field(default_factory=ProbeConfig)
    seeds: tuple[int, ...] = tuple(range(16))
    """Training sequences (tum-dynamic generator seeds, below the held-out base 1000)."""
    duration_s: float = 5.0
    """Length of each sequence [s]."""
    resolution_scale: float = 0.25
    """Image scale of the preset (0.25 -> 160 x 120, the pairwise model's training resolution)."""
    frame_step: int = 5
    """Use one frame in frame_step."""
    steps: int = 1500
    """Optimiser steps."""
    pixels_per_step: int = 8192
    """Random training pixels per step (from random frames)."""
    lr: float = 3e-3
    """AdamW learning rate."""
    seed: int = 0
    """Seed of torch / numpy."""
    threads: int = 1
    """torch intra-op threads."""
    dynamic_weight: float = 1.0
    """Cross-entropy weight of the dynamic classes' pixels (cyclist, pedestrian: a few % of the pixels, but the ones
    the world model groups into objects)."""


class LabelProbe(nn.Module):
    """features [B, C, h, w] + image [B, 3, H, W] (0..1) -> logits [B, n_classes, H, W]."""

    def __init__(self, cfg: ProbeConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c_in = cfg.feature_channels + (3 if cfg.use_rgb else 0)
        if cfg.kernel_size not in (1, 3):
            raise ConfigError(f"label probe: kernel_size {cfg.kernel_size} must be 1 or 3")
        if cfg.kernel_size == 3:
            if cfg.hidden <= 0:
                raise ConfigError("label probe: kernel_size 3 needs hidden > 0")
            self.head = nn.Sequential(nn.Conv2d(c_in, cfg.hidden, 3, padding=1), nn.ReLU(),
                                      nn.Conv2d(cfg.hidden, cfg.hidden, 3, padding=2, dilation=2), nn.ReLU(),
                                      nn.Conv2d(cfg.hidden, cfg.n_classes, 1))
        elif cfg.hidden > 0:
            self.head = nn.Sequential(nn.Conv2d(c_in, cfg.hidden, 1), nn.ReLU(),
                                      nn.Conv2d(cfg.hidden, cfg.n_classes, 1))
        else:
            self.head = nn.Sequential(nn.Conv2d(c_in, cfg.n_classes, 1))

    def inputs(self, feats: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        """[B, C (+3), H, W] per-pixel probe inputs."""
        if feats.shape[1] != self.cfg.feature_channels:
            raise ConfigError(f"label probe: features have {feats.shape[1]} channels, the probe expects "
                              f"{self.cfg.feature_channels}")
        x = nn.functional.interpolate(feats, size=image.shape[-2:], mode="bilinear", align_corners=False)
        return torch.cat([x, image], dim=1) if self.cfg.use_rgb else x

    def forward(self, feats: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        return self.head(self.inputs(feats, image))

    @torch.no_grad()
    def predict(self, feats: torch.Tensor, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(label [B, H, W] int64, probability of that label [B, H, W] float32)."""
        return labels_from_logits(self.forward(feats, image))


def labels_from_logits(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Class logits [B, n, H, W] -> (label [B, H, W] int64, probability of that label [B, H, W] float32)."""
    p = torch.softmax(logits.float(), dim=1)
    conf, label = p.max(dim=1)
    return label, conf


def to_grey_rgb(image: torch.Tensor) -> torch.Tensor:
    """[B, 3, H, W] -> the same image as grey (ITU-R 601 luma) replicated to 3 channels."""
    w = torch.tensor([0.299, 0.587, 0.114], dtype=image.dtype).view(1, 3, 1, 1)
    return (image * w).sum(1, keepdim=True).expand_as(image).contiguous()


@dataclass
class LabelledFrames:
    """Frames with labels and their frozen features: images [N,3,H,W] 0..1, labels [N,H,W] int64,
    feats [N,C,h,w]; the grey twin of each frame in ``images_grey`` / ``feats_grey``."""

    images: torch.Tensor
    labels: torch.Tensor
    feats: torch.Tensor
    images_grey: torch.Tensor
    feats_grey: torch.Tensor


def labelled_frames(seeds: tuple[int, ...], duration_s: float, resolution_scale: float, frame_step: int,
                    encoder: SemanticEncoder) -> LabelledFrames:
    """Render every ``frame_step``-th frame of the tum-dynamic sequences ``seeds`` and encode them (colour + grey)."""
    from genie4d_core.synth import generate

    images, labels = [], []
    for s in seeds:
        seq = generate("tum-dynamic", int(s), duration_s, resolution_scale=resolution_scale, distort=False)
        for k in range(0, len(seq.frame_times_ns()), max(1, frame_step)):
            f = seq.render_frame(k)
            img = f.image if f.image.ndim == 3 else np.repeat(f.image[..., None], 3, axis=2)
            images.append(torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float() / 255.0)
            labels.append(torch.from_numpy(f.labels.astype(np.int64)))
    if not images:
        raise ConfigError("label probe: no frames (empty seed list?)")
    imgs = torch.stack(images)
    grey = to_grey_rgb(imgs)

    def enc(x: torch.Tensor) -> torch.Tensor:
        return torch.cat([encoder.encode(x[i:i + 16]) for i in range(0, len(x), 16)])

    return LabelledFrames(imgs, torch.stack(labels), enc(imgs), grey, enc(grey))


def confusion_metrics(pred: np.ndarray, truth: np.ndarray, n_classes: int) -> dict:
    """Pixel accuracy, mIoU over the classes present in ``truth``, per-class IoU (None where absent)."""
    cm = np.bincount(truth.ravel().astype(np.int64) * n_classes + pred.ravel().astype(np.int64),
                     minlength=n_classes * n_classes).reshape(n_classes, n_classes)
    tp = np.diag(cm).astype(float)
    union = cm.sum(0) + cm.sum(1) - tp
    present = cm.sum(1) > 0
    iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
    return {"pixel_accuracy": float(tp.sum() / max(cm.sum(), 1)),
            "miou": float(np.nanmean(iou[present])) if present.any() else float("nan"),
            "iou": [None if not present[k] else round(float(iou[k]), 4) for k in range(n_classes)]}


@torch.no_grad()
def evaluate_probe(probe: LabelProbe, data: LabelledFrames) -> dict:
    """{"rgb": metrics, "grey": metrics} of the probe on ``data`` (see :func:`confusion_metrics`)."""
    probe.eval()
    out = {}
    for name, imgs, feats in (("rgb", data.images, data.feats), ("grey", data.images_grey, data.feats_grey)):
        pred = torch.cat([probe.predict(feats[i:i + 16], imgs[i:i + 16])[0] for i in range(0, len(imgs), 16)])
        out[name] = confusion_metrics(pred.numpy(), data.labels.numpy(), probe.cfg.n_classes)
    return out


def train_probe(cfg: ProbeTrainConfig, data: LabelledFrames | None = None,
                encoder: SemanticEncoder | None = None) -> tuple[LabelProbe, dict]:
    """Train the probe (cross-entropy on random pixels of random frames, colour or grey with p = 0.5).

    Returns (probe in eval mode, {"losses": [...every 50 steps], "wall_s", "frames"}).
    """
    torch.set_num_threads(max(1, cfg.threads))
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    if data is None:
        encoder = encoder or build_encoder(cfg.probe.encoder)
        data = labelled_frames(cfg.seeds, cfg.duration_s, cfg.resolution_scale, cfg.frame_step, encoder)
    probe = LabelProbe(cfg.probe)
    opt = torch.optim.AdamW(probe.parameters(), lr=cfg.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, cfg.steps))
    N, _, H, W = data.images.shape
    frames_per_step = min(N, 8)
    losses = []
    weight = torch.ones(cfg.probe.n_classes)
    weight[[c for c in DYNAMIC_CLASS_IDS if c < cfg.probe.n_classes]] = cfg.dynamic_weight
    probe.train()
    for step in range(1, cfg.steps + 1):
        idx = torch.from_numpy(rng.choice(N, frames_per_step, replace=False))
        grey = rng.random() < 0.5
        imgs = (data.images_grey if grey else data.images)[idx]
        feats = (data.feats_grey if grey else data.feats)[idx]
        if cfg.probe.kernel_size > 1:  # a spatial head: whole frames, every pixel
            loss = nn.functional.cross_entropy(probe(feats, imgs), data.labels[idx], weight=weight)
        else:
            x = probe.inputs(feats, imgs).permute(0, 2, 3, 1).reshape(-1, probe.head[0].in_channels)
            y = data.labels[idx].reshape(-1)
            sel = torch.from_numpy(rng.choice(len(y), min(cfg.pixels_per_step, len(y)), replace=False))
            logits = probe.head(x[sel][:, :, None, None]).flatten(1)
            loss = nn.functional.cross_entropy(logits, y[sel], weight=weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % 50 == 0 or step == cfg.steps:
            losses.append({"step": step, "loss": round(loss.item(), 5)})
    return probe.eval(), {"losses": losses, "wall_s": round(time.perf_counter() - t0, 2), "frames": int(N),
                          "image_hw": [int(H), int(W)]}


def save_probe(path: str | Path, probe: LabelProbe, train_cfg: ProbeTrainConfig, info: dict) -> Path:
    """Weights as float16 + the configs, class names and the ``info`` dict (training log, held-out figures)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"model": {k: v.half() for k, v in probe.state_dict().items()}, "probe": asdict(probe.cfg),
            "train": asdict(train_cfg), "class_names": list(class_names()), "info": info, "kind": "genie4d-labels"}
    torch.save(blob, path)
    return path


def load_probe(path: str | Path | None = None) -> tuple[LabelProbe, tuple[str, ...], dict]:
    """(probe in eval mode, class names, raw checkpoint dict); ``path`` None = the shipped ``checkpoints/labels.pt``.
    ConfigError when the file is missing or not a label-probe checkpoint."""
    p = Path(path) if path else DEFAULT_CHECKPOINT
    if not p.is_file():
        raise ConfigError(f"label checkpoint {p} does not exist")
    blob = torch.load(p, map_location="cpu", weights_only=False)
    if not isinstance(blob, dict) or blob.get("kind") != "genie4d-labels":
        raise ConfigError(f"{p} is not a genie4d label-probe checkpoint")
    pc = dict(blob["probe"])
    pc["encoder"] = EncoderConfig(**pc["encoder"])
    pc.setdefault("kernel_size", 1)  # checkpoints from before the spatial head
    probe = LabelProbe(ProbeConfig(**pc))
    probe.load_state_dict({k: v.float() for k, v in blob["model"].items()})
    return probe.eval(), tuple(blob["class_names"]), blob


def main(argv: list[str] | None = None) -> int:
    """Train, evaluate on held-out seeds 1000/1001 and write the checkpoint: ``python -m
    genie4d_core.semantic4d.labels [--steps N] [--out PATH]``."""
    import argparse
    import json

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--steps", type=int, default=ProbeTrainConfig.steps)
    ap.add_argument("--hidden", type=int, default=ProbeConfig.hidden)
    ap.add_argument("--kernel-size", type=int, default=ProbeConfig.kernel_size, choices=(1, 3))
    ap.add_argument("--dynamic-weight", type=float, default=ProbeTrainConfig.dynamic_weight)
    ap.add_argument("--out", default=str(DEFAULT_CHECKPOINT))
    a = ap.parse_args(argv)
    cfg = ProbeTrainConfig(probe=ProbeConfig(hidden=a.hidden, kernel_size=a.kernel_size), steps=a.steps,
                           dynamic_weight=a.dynamic_weight)
    torch.set_num_threads(1)
    encoder = build_encoder(cfg.probe.encoder)
    t0 = time.perf_counter()
    data = labelled_frames(cfg.seeds, cfg.duration_s, cfg.resolution_scale, cfg.frame_step, encoder)
    data_s = time.perf_counter() - t0
    probe, log = train_probe(cfg, data)
    heldout = labelled_frames((1000, 1001), cfg.duration_s, cfg.resolution_scale, cfg.frame_step, encoder)
    info = {**log, "data_s": round(data_s, 2), "train": evaluate_probe(probe, data),
            "heldout_seeds": [1000, 1001], "heldout": evaluate_probe(probe, heldout),
            "parameters": sum(p.numel() for p in probe.parameters())}
    save_probe(a.out, probe, cfg, info)
    print(json.dumps({k: v for k, v in info.items() if k != "losses"}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
