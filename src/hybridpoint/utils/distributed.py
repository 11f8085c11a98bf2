"""Multi-process helpers (PyTorch distributed): gloo on CPU, nccl on CUDA; used by the trainer and the evaluation
runner. Every function is a local no-op (or the identity) when no process group is initialised.

Training (the launcher is :mod:`hybridpoint.training.launch`): every rank trains on its shard of the trainer's
own seeded permutation (:func:`shard_indices`, like
``DistributedSampler``); only rank 0 writes checkpoints, history and TensorBoard logs. :class:`Trainer` detects
an initialised process group and wraps the model itself. The model's unused ``in_project`` layer is frozen
(``requires_grad=False``, as it never gets a gradient in the reference either), so DDP runs with
``find_unused_parameters=False``; steps that some rank cannot compute are skipped on all ranks together
(:func:`all_true`), so the collectives always line up.
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch
import torch.distributed as dist

__all__ = ["DistContext", "setup", "cleanup", "dist_info", "is_main_process", "shard_indices", "all_true",
           "all_reduce_sum", "gather_objects", "barrier", "spawn", "free_port"]


@dataclass(frozen=True)
class DistContext:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    backend: str
    owns_group: bool = False  # True when ``setup`` initialised the process group (so the caller cleans it up)


def dist_info() -> tuple[int, int]:
    """``(rank, world_size)`` of the current process group, ``(0, 1)`` when not distributed."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def is_main_process() -> bool:
    return dist_info()[0] == 0


def setup(backend: str | None = None, device: str | None = None) -> DistContext:
    """Initialise the process group from torchrun's environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
    ``MASTER_ADDR``, ``MASTER_PORT``). Backend: nccl when CUDA is available and ``device`` is not ``cpu``, else gloo.
    """
    rank = int(os.environ.get("RANK", 0))
    world = int(os.environ.get("WORLD_SIZE", 1))
    local = int(os.environ.get("LOCAL_RANK", rank))
    use_cuda = torch.cuda.is_available() and device != "cpu"
    backend = backend or ("nccl" if use_cuda else "gloo")
    if use_cuda:
        torch.cuda.set_device(local)
    dev = torch.device(f"cuda:{local}") if use_cuda else torch.device("cpu")
    owns = world > 1 and not dist.is_initialized()  # one process: no process group (and no port to collide on)
    if owns:
        os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
        os.environ.setdefault("MASTER_PORT", "29500")
        dist.init_process_group(backend, rank=rank, world_size=world)
    return DistContext(rank, world, local, dev, backend, owns)


def cleanup() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def shard_indices(indices: np.ndarray, rank: int, world_size: int, pad: bool = True) -> np.ndarray:
    """Rank ``rank``'s share of ``indices`` (N,) int64, as ``DistributedSampler``: padded by wrapping around to a
    multiple of ``world_size`` (``pad``), then every ``world_size``-th element. Without ``pad`` (evaluation)
    the shards are disjoint and may differ in length by one."""
    indices = np.asarray(indices, dtype=np.int64)
    if world_size == 1:
        return indices
    if pad and len(indices) % world_size:
        extra = world_size - len(indices) % world_size
        indices = np.concatenate([indices, np.resize(indices, extra)])
    return indices[rank::world_size]


def _reduce_device() -> torch.device:
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def all_true(flag: bool) -> bool:
    """True when ``flag`` is true on every rank (a local no-op when not distributed)."""
    if dist_info()[1] == 1:
        return bool(flag)
    t = torch.tensor([1 if flag else 0], dtype=torch.int32, device=_reduce_device())
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item())


def all_reduce_sum(values: Sequence[float] | np.ndarray) -> np.ndarray:
    """Element-wise sum of a float vector over all ranks, as float64 (N,)."""
    arr = np.asarray(values, dtype=np.float64)
    if dist_info()[1] == 1:
        return arr
    t = torch.from_numpy(arr.copy()).to(_reduce_device())
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t.cpu().numpy()


def gather_objects(items: list[Any]) -> list[Any]:
    """All ranks' lists concatenated in rank order (picklable items; the list itself when not distributed)."""
    world = dist_info()[1]
    if world == 1:
        return items
    parts: list[Any] = [None] * world
    dist.all_gather_object(parts, items)
    return [item for part in parts for item in part]


def barrier() -> None:
    if dist_info()[1] > 1:
        dist.barrier()


def free_port() -> int:
    """An unused local TCP port for ``MASTER_PORT``."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _spawned(rank: int, fn: Callable[..., Any], world_size: int, port: int, backend: str, args: tuple) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world_size),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    dist.init_process_group(backend, rank=rank, world_size=world_size)
    try:
        fn(rank, world_size, *args)
    finally:
        cleanup()


def spawn(fn: Callable[..., Any], world_size: int, *args: Any, backend: str = "gloo") -> None:
    """Run ``fn(rank, world_size, *args)`` in ``world_size`` fresh processes with an initialised process group
    (``torch.multiprocessing.spawn``; ``fn`` must be importable, i.e. a module-level function)."""
    import torch.multiprocessing as mp

    mp.spawn(_spawned, args=(fn, world_size, free_port(), backend, args), nprocs=world_size, join=True)
