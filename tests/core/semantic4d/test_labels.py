"""Label probe on the frozen semantic features: metrics, training on tiny data, the shipped checkpoint on held-out
frames, clear errors for missing / foreign checkpoints."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.semantic4d.encoders import EncoderConfig, build_encoder
from genie4d_core.semantic4d.labels import (
    LabelProbe,
    ProbeConfig,
    ProbeTrainConfig,
    class_names,
    confusion_metrics,
    evaluate_probe,
    labelled_frames,
    load_probe,
    save_probe,
    to_grey_rgb,
    train_probe,
)
from genie4d_core.synth import CLASS_TABLE


def test_class_names_follow_the_synthetic_table() -> None:
    names = class_names()
    assert len(names) == len(CLASS_TABLE) and names[0] == "sky" and names[8] == "pedestrian"


def test_confusion_metrics() -> None:
    truth = np.array([1, 1, 2, 2, 3])
    pred = np.array([1, 2, 2, 2, 0])
    m = confusion_metrics(pred, truth, 4)
    assert m["pixel_accuracy"] == pytest.approx(3 / 5)
    # IoU: class 1 = 1/2, class 2 = 2/3, class 3 = 0; class 0 absent from the truth -> not averaged
    assert m["iou"][0] is None and m["iou"][1] == 0.5 and m["miou"] == pytest.approx((0.5 + 2 / 3 + 0) / 3)


def test_grey_replicates_luma() -> None:
    img = torch.rand(2, 3, 4, 5)
    g = to_grey_rgb(img)
    assert g.shape == img.shape and torch.equal(g[:, 0], g[:, 2])
    assert torch.allclose(g[:, 0], 0.299 * img[:, 0] + 0.587 * img[:, 1] + 0.114 * img[:, 2])


def test_probe_trains_on_tiny_data_and_round_trips(tmp_path) -> None:
    torch.manual_seed(0)  # the random-conv encoder and the probe draw from torch's global generator
    enc_cfg = EncoderConfig(name="random-conv", random_conv_channels=16)
    cfg = ProbeTrainConfig(probe=ProbeConfig(encoder=enc_cfg, feature_channels=16, hidden=8, kernel_size=1), seeds=(0,),
                           duration_s=0.5, resolution_scale=0.1, frame_step=3, steps=25, pixels_per_step=1024,
                           lr=1e-2)
    data = labelled_frames(cfg.seeds, cfg.duration_s, cfg.resolution_scale, cfg.frame_step, build_encoder(enc_cfg))
    untrained = evaluate_probe(LabelProbe(cfg.probe), data)["rgb"]["pixel_accuracy"]
    probe, log = train_probe(cfg, data)
    assert log["losses"][-1]["loss"] < log["losses"][0]["loss"] * 1.5 and log["frames"] == len(data.images)
    trained = evaluate_probe(probe, data)["rgb"]["pixel_accuracy"]
    majority = np.bincount(data.labels.numpy().ravel()).max() / data.labels.numel()
    assert trained > max(untrained, majority - 0.05)
    path = save_probe(tmp_path / "p.pt", probe, cfg, {"note": "test"})
    again, names, blob = load_probe(path)
    assert names == class_names() and blob["info"] == {"note": "test"}
    x = probe.predict(data.feats[:2], data.images[:2])
    y = again.predict(data.feats[:2], data.images[:2])
    assert (x[0] == y[0]).float().mean() > 0.99  # float16 storage
    assert ((x[1] > 0) & (x[1] <= 1)).all()
    del blob["probe"]["kernel_size"]  # a checkpoint from before the spatial head: per-pixel
    torch.save(blob, tmp_path / "old.pt")
    assert load_probe(tmp_path / "old.pt")[0].cfg.kernel_size == 1


def test_spatial_probe_trains_on_whole_frames_and_weighs_the_dynamic_classes(tmp_path) -> None:
    torch.manual_seed(0)
    enc_cfg = EncoderConfig(name="random-conv", random_conv_channels=16)
    cfg = ProbeTrainConfig(probe=ProbeConfig(encoder=enc_cfg, feature_channels=16, hidden=8, kernel_size=3),
                           seeds=(0,), duration_s=0.5, resolution_scale=0.1, frame_step=3, steps=25, lr=1e-2,
                           dynamic_weight=3.0)
    data = labelled_frames(cfg.seeds, cfg.duration_s, cfg.resolution_scale, cfg.frame_step, build_encoder(enc_cfg))
    untrained = evaluate_probe(LabelProbe(cfg.probe), data)["rgb"]["pixel_accuracy"]
    probe, _ = train_probe(cfg, data)
    assert evaluate_probe(probe, data)["rgb"]["pixel_accuracy"] > untrained
    assert isinstance(probe.head[2], torch.nn.Conv2d) and probe.head[2].dilation == (2, 2)
    logits = probe(data.feats[:1], data.images[:1])
    assert logits.shape[-2:] == data.images.shape[-2:]  # every pixel labelled, same grid
    again, _, _ = load_probe(save_probe(tmp_path / "k3.pt", probe, cfg, {}))
    assert again.cfg.kernel_size == 3
    with pytest.raises(ConfigError, match="kernel_size"):
        LabelProbe(ProbeConfig(encoder=enc_cfg, feature_channels=16, kernel_size=5))
    with pytest.raises(ConfigError, match="hidden > 0"):
        LabelProbe(ProbeConfig(encoder=enc_cfg, feature_channels=16, hidden=0, kernel_size=3))


def test_shipped_probe_on_held_out_frames() -> None:
    probe, names, blob = load_probe()
    assert names == class_names() and blob["info"]["heldout_seeds"] == [1000, 1001]
    data = labelled_frames((1001,), 1.0, 0.25, 10, build_encoder(probe.cfg.encoder))
    m = evaluate_probe(probe, data)
    assert m["rgb"]["pixel_accuracy"] > 0.85 and m["grey"]["pixel_accuracy"] > 0.8, m  # README: 0.94 / 0.92
    assert m["rgb"]["miou"] > 0.5


def test_load_probe_errors(tmp_path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_probe(tmp_path / "missing.pt")
    torch.save({"model": {}}, tmp_path / "other.pt")
    with pytest.raises(ConfigError, match="not a genie4d label-probe"):
        load_probe(tmp_path / "other.pt")
