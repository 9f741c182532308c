"""Device selection shared by training, evaluation and the learned nodes: ``cpu`` (the default, tested here),
``cuda`` (refused with a clear message when no GPU is visible) or ``auto`` (CUDA when available, else CPU), and
the bf16 autocast of either."""
from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from genie4d_core.compute import DEVICES
from genie4d_core.errors import ConfigError


def resolve_device(name: str, local_rank: int | None = None) -> torch.device:
    """``cpu`` / ``cuda`` / ``cuda:N`` / ``auto`` -> a torch.device. Under torchrun, ``cuda`` means this process's
    GPU (``local_rank``). ConfigError for an unknown name or CUDA without a GPU."""
    text = str(name).strip().lower()
    base = text.split(":")[0]
    if base not in DEVICES:
        raise ConfigError(f"device {name!r}: expected one of {', '.join(DEVICES)} (or cuda:N)")
    if base == "auto":
        base = text = "cuda" if torch.cuda.is_available() else "cpu"
    if base == "cpu":
        if text != "cpu":
            raise ConfigError(f"device {name!r}: the CPU takes no index")
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError(f"device {name!r}: no CUDA GPU is visible to torch {torch.__version__} "
                          f"(this build: CUDA {torch.version.cuda or 'none'}); use --device cpu or auto")
    if text == "cuda":
        index = local_rank if local_rank is not None else 0
    else:
        try:
            index = int(text.split(":", 1)[1])
        except ValueError:
            raise ConfigError(f"device {name!r}: expected cuda:N") from None
    if not 0 <= index < torch.cuda.device_count():
        raise ConfigError(f"device {name!r}: GPU {index} does not exist ({torch.cuda.device_count()} visible)")
    return torch.device("cuda", index)


@contextlib.contextmanager
def autocast(device: torch.device, bf16: bool) -> Iterator[None]:
    """bf16 autocast on the device's type when ``bf16``, else a no-op (the same call on CPU and CUDA)."""
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bool(bf16)):
        yield


def to_device(tensors: dict, device: torch.device) -> dict:
    """A dict with every tensor value moved to ``device`` (other values as they are)."""
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in tensors.items()}
