"""Learning-rate schedules: end points, monotonic decay, warm-up, refusal of unknown names."""
import pytest

from genie4d_core.errors import ConfigError
from genie4d_core.lr_schedule import scheduled_lr, warmup_cosine


def test_cosine_runs_from_peak_to_final_fraction():
    lrs = [warmup_cosine(s, 100, 3e-4, 0.1) for s in range(1, 101)]
    assert lrs[0] == pytest.approx(3e-4, rel=1e-3) and lrs[-1] == pytest.approx(3e-5)
    assert lrs == sorted(lrs, reverse=True)
    assert lrs[49] == pytest.approx(3e-4 * (0.1 + 0.9 * 0.5), rel=0.05)  # half-way: the mean of the end points


def test_warmup_is_linear_then_decays():
    assert warmup_cosine(1, 50, 1.0, 0.05, warmup=10) == pytest.approx(0.1)
    assert warmup_cosine(10, 50, 1.0, 0.05, warmup=10) == pytest.approx(1.0)
    assert warmup_cosine(50, 50, 1.0, 0.05, warmup=10) == pytest.approx(0.05)


def test_constant_and_unknown_schedule():
    assert scheduled_lr("constant", 7, 10, 2e-4, 0.1) == 2e-4
    assert scheduled_lr("cosine", 10, 10, 2e-4, 0.1) == pytest.approx(2e-5)
    with pytest.raises(ConfigError, match="linear"):
        scheduled_lr("linear", 1, 10, 1e-3, 0.1)
