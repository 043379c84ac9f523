"""torch.distributed for training: join the group torchrun set up, agree across ranks, leave.

Launched by ``torchrun`` (``WORLD_SIZE`` > 1), each rank trains on its shard of every global
batch under ``DistributedDataParallel``; outside it every helper here is the one-process case.
Decisions that must not differ between ranks (a time limit, a validation's result) are
rank 0's, broadcast.
"""

from __future__ import annotations

import os
from typing import Any

import torch
import torch.distributed as dist


def world() -> tuple[int, int]:
    """(rank, world size) of this process (``(0, 1)`` outside torch.distributed)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed(device: torch.device) -> bool:
    """Join the process group when launched by torchrun (``WORLD_SIZE`` > 1); True when this
    call created it (and so should destroy it, :func:`shutdown_distributed`)."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)  # NCCL's object collectives use the current device
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        return True
    return False


def shutdown_distributed() -> None:
    """Leave the process group (a no-op outside one)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def local_processes() -> int:
    """Processes torchrun started on this machine (1 outside torchrun)."""
    return int(os.environ.get("LOCAL_WORLD_SIZE", "1"))


def global_num_boxes(local: int, device: torch.device) -> float:
    """GT count normalising the losses: the mean over ranks of the per-rank counts, at least 1.

    DDP averages gradients over ranks, so dividing each rank's summed loss by the mean
    count gives the gradient of the whole batch's loss divided by its total count.
    """
    n = torch.tensor([float(local)], device=device)
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(n)
        n = n / dist.get_world_size()
    return max(float(n.item()), 1.0)


def rank0_values(values: list[float], device: torch.device) -> list[float]:
    """Rank 0's ``values`` on every rank (e.g. so that every rank plans the same step count)."""
    if world()[1] == 1:
        return values
    x = torch.tensor(values, dtype=torch.float64, device=device)
    dist.broadcast(x, src=0)
    return x.tolist()


def any_rank_max(value: float, device: torch.device) -> float:
    """The largest of every rank's ``value`` (``value`` itself in one process)."""
    if world()[1] == 1:
        return value
    x = torch.tensor([value], dtype=torch.float64, device=device)
    dist.all_reduce(x, op=dist.ReduceOp.MAX)
    return float(x.item())


def wrap_ddp(model: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    """``model`` under DistributedDataParallel in a multi-process run, else ``model`` itself."""
    if world()[1] == 1:
        return model
    from torch.nn.parallel import DistributedDataParallel as DDP

    return DDP(model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=False)


def barrier() -> None:
    """Wait for every rank (a no-op in one process)."""
    if world()[1] > 1:
        dist.barrier()


def rank0_flag(flag: bool, device: torch.device) -> bool:
    """Rank 0's ``flag`` on every rank: a decision taken on one clock, so that every rank
    stops (and validates) at the same step."""
    if world()[1] == 1:
        return flag
    return rank0_values([float(flag)], device)[0] > 0.5


def every_rank_object(obj: Any, device: torch.device) -> list[Any]:
    """Every rank's picklable ``obj``, in rank order, on every rank (``[obj]`` in one process);
    each rank's in turn, through ``device`` (NCCL's tensors must live on this rank's GPU)."""
    rank, size = world()
    if size == 1:
        return [obj]
    out = []
    for src in range(size):
        box = [obj if src == rank else None]
        dist.broadcast_object_list(box, src=src, device=device)
        out.append(box[0])
    return out


def rank0_object(obj: Any, device: torch.device) -> Any:
    """Rank 0's picklable ``obj`` on every rank (``obj`` of the other ranks is ignored)."""
    if world()[1] == 1:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0, device=device)
    return box[0]


def broadcast_buffers(module: torch.nn.Module) -> None:
    """Overwrite every buffer of ``module`` (BatchNorm statistics, ...) with rank 0's, in place."""
    if world()[1] == 1:
        return
    for buf in module.buffers():
        dist.broadcast(buf, src=0)
