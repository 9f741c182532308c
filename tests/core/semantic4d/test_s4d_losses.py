"""Confidence-weighted regression and the semantic-consistency loss."""
import itertools

import torch

from genie4d_core.semantic4d.losses import conf_regression, semantic_consistency


def _setup(H=32, W=48, h=8, w=12, C=6, z=4.0):
    K = torch.tensor([[[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]]])
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32),
                          indexing="ij")
    X = torch.stack([(u - K[0, 0, 2]) / 40 * z, (v - K[0, 1, 2]) / 40 * z, torch.full_like(u, z)])[None]
    torch.manual_seed(0)
    F = torch.nn.functional.interpolate(torch.randn(1, C, h // 2, w // 2), size=(h, w), mode="bilinear",
                                        align_corners=False)
    return K, X, F


def test_semantic_loss_zero_for_identical_features_and_identity_motion():
    K, X, F = _setup()
    loss = semantic_consistency(F, F.clone(), X, torch.eye(4)[None], K, (32, 48))
    assert float(loss) < 1e-5


def test_semantic_loss_grows_with_drift():
    K, X, F = _setup()
    losses = []
    for drift_m in (0.0, 0.2, 0.5, 1.0):
        Xd = X.clone()
        Xd[:, 0] += drift_m  # the predicted track drifts sideways: it lands on other features of frame j
        losses.append(float(semantic_consistency(F, F, Xd, torch.eye(4)[None], K, (32, 48))))
    assert losses[0] < 1e-5
    assert all(b > a for a, b in itertools.pairwise(losses)), losses


def test_semantic_loss_has_gradient_wrt_track():
    K, X, F = _setup()
    Xd = (X + torch.tensor([0.3, 0.0, 0.0]).view(1, 3, 1, 1)).requires_grad_(True)
    semantic_consistency(F, F, Xd, torch.eye(4)[None], K, (32, 48)).backward()
    assert Xd.grad.abs().sum() > 0


def test_conf_regression_known_values():
    X = torch.zeros(1, 3, 2, 2)
    G = torch.zeros(1, 3, 2, 2)
    G[0, 0] = 1.0  # every error is 1 m
    c = torch.full((1, 2, 2), 2.0)
    valid = torch.tensor([[[True, True], [False, False]]])
    val = conf_regression(X, c, G, valid, alpha=0.5)
    assert abs(float(val) - (2.0 * 1.0 - 0.5 * torch.log(torch.tensor(2.0)))) < 1e-6
    assert float(conf_regression(G, torch.ones(1, 2, 2), G, valid, alpha=0.5)) == 0.0


def test_dynamic_weight_weighs_the_moving_pixels_of_the_tracking_loss():
    import pytest

    from genie4d_core.semantic4d.losses import LossConfig, pair_loss
    from genie4d_core.semantic4d.model import PairOutput

    X = torch.zeros(1, 3, 2, 2)
    G = torch.zeros(1, 3, 2, 2)
    G[0, 0, 0, 0] = 2.0  # only the (moving) pixel (0, 0) has an error of 2 m
    valid = torch.tensor([[[True, True], [False, False]]])
    w = torch.tensor([[[3.0, 1.0], [1.0, 1.0]]])
    # weighted mean over valid pixels: (3 · term(2 m) + 1 · term(0)) / 4 with term = c·err − α·log c, c = 1
    assert abs(float(conf_regression(X, torch.ones(1, 2, 2), G, valid, 0.5, w)) - 3 * 2.0 / 4) < 1e-6
    ones = torch.ones(1, 2, 2)
    out = PairOutput(X_track=X + 1.0, conf_track=ones, X_recon=X + 1.0, conf_recon=ones)
    G1 = G + 1.0
    batch = {"X_track": G1, "X_recon": X + 1.0, "valid_i": valid, "valid_j": valid,
             "dynamic_i": torch.tensor([[[True, False], [False, False]]])}
    plain = pair_loss(out, batch, LossConfig(normalize=False)).track
    heavy = pair_loss(out, batch, LossConfig(normalize=False, dynamic_weight=3.0)).track
    assert abs(plain - 1.0) < 1e-6 and abs(heavy - 1.5) < 1e-6
    for bad in (0.0, float("nan")):
        with pytest.raises(ValueError, match="dynamic_weight must be > 0"):
            pair_loss(out, batch, LossConfig(dynamic_weight=bad))
    with pytest.raises(ValueError, match="dynamic_i"):
        pair_loss(out, {k: v for k, v in batch.items() if k != "dynamic_i"}, LossConfig(dynamic_weight=2.0))


def test_reprojection_loss_zero_for_consistent_geometry_and_grows_with_error():
    from genie4d_core.semantic4d.losses import reprojection_loss

    K, X_j, _ = _setup()  # frame j's geometry in its own camera
    T_j_i = torch.eye(4)[None]
    T_j_i[0, :3, 3] = torch.tensor([0.3, -0.1, 0.2])  # camera i -> camera j
    X_in_i = X_j - T_j_i[0, :3, 3].view(1, 3, 1, 1)  # the same points in camera i
    assert float(reprojection_loss(X_in_i, T_j_i, K)) < 1e-8
    errs = [float(reprojection_loss(X_in_i * s, T_j_i, K)) for s in (1.0, 1.05, 1.2)]
    assert errs[0] < errs[1] < errs[2]


def test_plain_track_term_known_values_and_gradient_on_a_low_confidence_pixel():
    from genie4d_core.semantic4d.losses import LossConfig, pair_loss, plain_regression
    from genie4d_core.semantic4d.model import PairOutput

    G = torch.zeros(1, 3, 2, 2)
    G[0, 0, 0, 0] = 2.0  # pixel (0, 0) is off by 2 m, (0, 1) is exact
    valid = torch.tensor([[[True, True], [False, False]]])
    X = torch.zeros(1, 3, 2, 2)
    assert abs(float(plain_regression(X, G, valid)) - 1.0) < 1e-6
    w = torch.tensor([[[3.0, 1.0], [1.0, 1.0]]])
    assert abs(float(plain_regression(X, G, valid, w)) - 1.5) < 1e-6

    def grad_at_bad_pixel(lam: float) -> tuple[float, dict]:
        Xt = X.clone().requires_grad_(True)
        conf = torch.tensor([[[1.0, 15.0], [1.0, 1.0]]])  # the bad pixel at the confidence floor
        out = PairOutput(X_track=Xt, conf_track=conf, X_recon=torch.zeros(1, 3, 2, 2), conf_recon=torch.ones(1, 2, 2))
        batch = {"X_track": G, "X_recon": torch.zeros(1, 3, 2, 2), "valid_i": valid, "valid_j": valid}
        terms = pair_loss(out, batch, LossConfig(normalize=False, lambda_track_plain=lam))
        terms.total.backward()
        return float(Xt.grad[0, 0, 0, 0]), terms.as_dict()

    g0, d0 = grad_at_bad_pixel(0.0)
    g4, d4 = grad_at_bad_pixel(4.0)
    # d/dX of (c·err)/2 at c = 1 is -1/2; the plain term adds -lam/2
    assert abs(g0 + 0.5) < 1e-6 and abs(g4 + 2.5) < 1e-6
    assert d0["track_plain"] == 0.0 and abs(d4["track_plain"] - 1.0) < 1e-6
    assert abs(d4["loss"] - d0["loss"] - 4.0) < 1e-5
