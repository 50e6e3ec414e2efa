"""torch.distributed for training: the process group of a torchrun launch, the DDP wrapper whose
gradients are summed, and the few collectives training needs; in one process each is a no-op.

>>> with distributed("cpu") as device:  # no torchrun: no process group, the device unchanged
...     device, rank_world()
('cpu', (0, 1))
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from typing import Any

import torch
import torch.distributed as dist
from torch import nn


def check_device(device: str) -> str:
    """`device` if this machine has it, else a ValueError that says what it can use.

    >>> check_device("cpu")
    'cpu'
    >>> check_device("gpu")
    Traceback (most recent call last):
    ...
    ValueError: unknown device 'gpu'; valid: cpu, cuda or cuda:N (a GPU's index)
    """
    try:
        kind = torch.device(device).type
    except RuntimeError:
        raise ValueError(
            f"unknown device {device!r}; valid: cpu, cuda or cuda:N (a GPU's index)"
        ) from None
    if kind not in ("cpu", "cuda"):
        raise ValueError(f"device {device!r} is not supported here; valid: cpu, cuda or cuda:N")
    if kind == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"--device {device}: torch {torch.__version__} sees no CUDA device on this machine; "
            "use --device cpu"
        )
    index = torch.device(device).index
    if kind == "cuda" and index is not None and index >= torch.cuda.device_count():
        raise ValueError(
            f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s), "
            f"cuda:0 to cuda:{torch.cuda.device_count() - 1}"
        )
    return device


@contextlib.contextmanager
def distributed(device: str) -> Iterator[str]:
    """Under torchrun (WORLD_SIZE > 1): a process group for the block, gloo on CPU and NCCL on
    GPUs (each rank on GPU LOCAL_RANK); yields the device this rank uses.

    >>> with distributed("cuda") as device:  # one process: nothing is set up or changed
    ...     device
    'cuda'
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        yield device
        return
    if device.startswith("cuda"):
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device, backend = f"cuda:{local}", "nccl"
    else:
        backend = "gloo"
    dist.init_process_group(backend)
    try:
        yield device
    finally:
        dist.destroy_process_group()


def rank_world() -> tuple[int, int]:
    """(rank, world size) under torch.distributed, (0, 1) without it.

    >>> rank_world()
    (0, 1)
    """
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def barrier(world: int) -> None:
    """Wait for every rank (with more than one).

    >>> barrier(1)  # one process: returns at once
    """
    if world > 1:
        dist.barrier()


def wrap_ddp(model: nn.Module) -> nn.Module:
    """`model` in DistributedDataParallel with gradients summed over ranks, not averaged.

    Each rank's loss is already divided by the *global* batch's counts, so the sum of the
    ranks' gradients is the single-process gradient. Needs a process group (see `distributed`).
    """
    from torch.nn.parallel import DistributedDataParallel

    net = DistributedDataParallel(model)

    def sum_hook(_state, bucket):  # no annotations: DDP checks them against its own types
        fut = dist.all_reduce(bucket.buffer(), async_op=True).get_future()
        return fut.then(lambda f: f.value()[0])

    net.register_comm_hook(None, sum_hook)
    return net


def all_ranks(ok: bool, world: int) -> bool:
    """Whether `ok` holds on every rank: all ranks get the same answer, so they take the same
    branch (every rank skips an update, or none does).

    >>> all_ranks(True, world=1)
    True
    """
    if world == 1:
        return ok
    flag = torch.tensor([1.0 if ok else 0.0])
    dist.all_reduce(flag, op=dist.ReduceOp.MIN)
    return bool(flag.item())


def gather(obj: Any, world: int) -> list[Any]:
    """Every rank's `obj` (any picklable object), in rank order, on every rank.

    >>> gather({"step": 3}, world=1)
    [{'step': 3}]
    """
    if world == 1:
        return [obj]
    out: list[Any] = [None] * world
    dist.all_gather_object(out, obj)
    return out


def global_sum(value: float, world: int) -> float:
    """The sum of `value` over ranks (in float64).

    >>> global_sum(0.25, world=1)
    0.25
    """
    if world == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t)
    return float(t.item())
