"""Several training processes via ``torchrun``: process-group set-up, sharding helpers, reductions.

``torchrun --nproc_per_node K -m cvampose train cvae ...`` sets ``RANK``, ``WORLD_SIZE`` and
``LOCAL_RANK``; :func:`init_distributed` turns them into a :class:`DistContext` (gloo on CPU, nccl on
CUDA). Without those variables everything here is a no-op, so one code path serves 1..K processes.

BatchNorm: plain (per-process) BatchNorm is kept, as in single-process training with a per-process
batch; after every epoch the BN running statistics (all floating buffers) of rank 0 are broadcast, so all
ranks hold identical weights *and* buffers at each epoch boundary and validation/checkpoints agree.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel as DDP


@dataclass(frozen=True)
class DistContext:
    """Where this process sits: ``rank`` in ``0..world_size-1``; ``enabled`` iff ``world_size > 1``."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Only the main process (rank 0) writes files and shows progress bars."""
        return self.rank == 0


def env_world_size() -> int:
    """``WORLD_SIZE`` from the environment (1 when unset)."""
    try:
        return int(os.environ.get("WORLD_SIZE", "1"))
    except ValueError:
        return 1


def init_distributed(device_type: str) -> DistContext:
    """Join the process group described by ``RANK``/``WORLD_SIZE``/``LOCAL_RANK`` (env://) if any.

    ``device_type`` is ``"cpu"`` (gloo) or ``"cuda"`` (nccl; the process is bound to ``cuda:LOCAL_RANK``).
    Returns a disabled context for a single process.
    """
    world = env_world_size()
    if world <= 1:
        return DistContext()
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
    backend = "nccl" if device_type == "cuda" else "gloo"
    if device_type == "cuda":
        torch.cuda.set_device(local_rank)
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, init_method="env://", rank=rank, world_size=world)
    return DistContext(rank=rank, world_size=world, local_rank=local_rank, backend=backend)


def shutdown(ctx: DistContext) -> None:
    """Leave the process group (no-op for a single process)."""
    if ctx.enabled and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    """Wait for every rank (no-op for a single process)."""
    if ctx.enabled:
        dist.barrier()


def all_reduce_sums(ctx: DistContext, values: list[float], device: torch.device | str = "cpu") -> list[float]:
    """Sum each float over all ranks (float64, so weighted means stay exact enough); identity if alone."""
    if not ctx.enabled:
        return [float(v) for v in values]
    if ctx.backend == "nccl":
        device = torch.device("cuda", ctx.local_rank)
    else:
        device = torch.device("cpu")
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return [float(v) for v in t.cpu().tolist()]


def broadcast_buffers(ctx: DistContext, module: nn.Module) -> None:
    """Copy rank 0's buffers (BatchNorm running stats, counters) to every rank."""
    if not ctx.enabled:
        return
    for buf in module.buffers():
        dist.broadcast(buf.data, src=0)


def wrap_ddp(model: nn.Module, ctx: DistContext) -> nn.Module:
    """``DistributedDataParallel`` around ``model`` when distributed, else ``model`` itself.

    Parameters and buffers are broadcast from rank 0 at construction, so all ranks start identical.
    """
    if not ctx.enabled:
        return model

    if ctx.backend == "nccl":
        return DDP(model, device_ids=[ctx.local_rank], output_device=ctx.local_rank)
    return DDP(model)
