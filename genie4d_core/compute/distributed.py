"""Data-parallel training with ``torch.distributed`` as started by ``torchrun`` (gloo on CPU, NCCL on CUDA).

One step's global batch is drawn by every rank from the same seeded sampler, and rank r trains on items
r, r + world, r + 2·world, ... of it (the role of a ``DistributedSampler``: disjoint shards, together the whole
batch). DDP averages the gradients, so with each rank's loss the mean over its shard, a run of N processes takes
exactly the steps of one process at the same global batch (up to floating-point summation order). Rank 0 alone
logs, draws progress bars and writes checkpoints.

Launch: ``torchrun --nproc_per_node N -m genie4d_core.cli train semantic4d ...`` or ``genie4d train semantic4d
--nproc N``, which runs that command; multi-node: torchrun's own ``--nnodes``, ``--node_rank``, ``--rdzv_backend
c10d --rdzv_endpoint HOST:PORT`` flags (docs/training.md).
"""
from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from genie4d_core.errors import ConfigError


@dataclass(frozen=True)
class DistContext:
    """This process's place in a training job (``world_size`` 1: a plain single-process run)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str = ""
    """``gloo`` / ``nccl`` when a process group is up, "" for a single process."""

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that logs and writes checkpoints."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def env_world_size() -> int:
    """WORLD_SIZE set by torchrun (1 outside it)."""
    try:
        return max(1, int(os.environ.get("WORLD_SIZE", "1")))
    except ValueError:
        raise ConfigError(f"WORLD_SIZE={os.environ.get('WORLD_SIZE')!r} is not an integer") from None


def init_distributed(device: torch.device) -> DistContext:
    """Join the torchrun job this process belongs to (or return a single-process context). The backend is NCCL for
    CUDA, gloo for CPU; a process group already up (tests, a caller) is reused."""
    world = env_world_size()
    if world == 1:
        return DistContext()
    import torch.distributed as dist

    if not dist.is_available():
        raise ConfigError("torch.distributed is not available in this torch build")
    backend = "nccl" if device.type == "cuda" else "gloo"
    if not dist.is_initialized():
        for key in ("RANK", "MASTER_ADDR", "MASTER_PORT"):
            if key not in os.environ:
                raise ConfigError(f"WORLD_SIZE={world} but {key} is not set: start the job with torchrun")
        dist.init_process_group(backend=backend)
    return DistContext(rank=dist.get_rank(), world_size=dist.get_world_size(),
                       local_rank=int(os.environ.get("LOCAL_RANK", "0")), backend=dist.get_backend())


def shard(items: Sequence, ctx: DistContext) -> list:
    """This rank's share of one global batch: items rank, rank + world, ... (ConfigError when the batch does not
    split evenly, which would weight the ranks' gradients unequally)."""
    if len(items) % ctx.world_size:
        raise ConfigError(f"a global batch of {len(items)} does not split over {ctx.world_size} processes: use a "
                          f"batch that is a multiple of the process count")
    return list(items[ctx.rank::ctx.world_size])


def mean_over_ranks(values: dict[str, float], ctx: DistContext) -> dict[str, float]:
    """The mean of each value over all ranks (the values themselves for one process); every rank gets the result."""
    if not ctx.distributed:
        return dict(values)
    import torch.distributed as dist

    keys = list(values)  # the same insertion order on every rank (the same code built the dict)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64)
    if ctx.backend == "nccl":
        t = t.cuda()
    dist.all_reduce(t)
    return {k: float(v) / ctx.world_size for k, v in zip(keys, t.cpu().tolist(), strict=True)}


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        import torch.distributed as dist

        dist.barrier()


def shutdown() -> None:
    """Leave the process group this process joined (no-op when there is none)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def refuse_distributed(what: str, why: str) -> None:
    """ConfigError when this process is one rank of a multi-process job (a loop that trains in one process)."""
    if env_world_size() > 1:
        raise ConfigError(f"{what} trains in one process ({why}); run it without torchrun / --nproc")


def torchrun_command(nproc: int, module: str, args: Sequence[str]) -> list[str]:
    """The command line that starts ``python -m module args`` as ``nproc`` processes on this machine."""
    if nproc < 1:
        raise ConfigError(f"--nproc {nproc}: must be >= 1")
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
            "-m", module, *args]
