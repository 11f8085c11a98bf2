"""Multi-process data-parallel training (PyTorch DDP): gloo on CPU, nccl on CUDA.

Launch with ``torchrun`` (one process per GPU or CPU worker)::

    torchrun --nproc_per_node 2 -m hybridpoint.training.distributed --dataset 3dmatch --root DATA --out runs/x

Every rank trains on its shard of the trainer's own seeded permutation (:func:`shard_indices`, like
``DistributedSampler``); only rank 0 writes checkpoints, history and TensorBoard logs. :class:`Trainer` detects
an initialised process group and wraps the model itself. The model's unused ``in_project`` layer is frozen
(``requires_grad=False``, as it never gets a gradient in the reference either), so DDP runs with
``find_unused_parameters=False``; steps that some rank cannot compute are skipped on all ranks together
(:func:`all_true`), so the collectives always line up.
"""

from __future__ import annotations

import argparse
import os
import socket
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch
import torch.distributed as dist

__all__ = ["DistContext", "setup", "cleanup", "dist_info", "is_main_process", "shard_indices", "all_true",
           "all_reduce_sum", "barrier", "spawn", "free_port", "main"]


@dataclass(frozen=True)
class DistContext:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    backend: str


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
    if world > 1 and not dist.is_initialized():  # one process: no process group (and no port to collide on)
        os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
        os.environ.setdefault("MASTER_PORT", "29500")
        dist.init_process_group(backend, rank=rank, world_size=world)
    return DistContext(rank, world, local, dev, backend)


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


DATASETS = ("3dmatch", "kitti", "csv", "synthetic-indoor", "synthetic-outdoor")


def main(argv: Sequence[str] | None = None) -> None:
    """torchrun entry point: train on a 3DMatch / KITTI / pairs-CSV dataset (see ``--help``)."""
    parser = argparse.ArgumentParser(prog="python -m hybridpoint.training.distributed",
                                     description="Data-parallel HybridPoint training (launch with torchrun).")
    parser.add_argument("--dataset", choices=DATASETS, required=True)
    parser.add_argument("--root", required=True, help="dataset root, the pairs CSV for --dataset csv, or the "
                        "cache folder of the synthetic-* datasets")
    parser.add_argument("--num-pairs", type=int, default=2000, help="synthetic-*: training pairs")
    parser.add_argument("--pair-distance", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                        help="synthetic-outdoor: metres between the two scans of a pair (default 10 12)")
    parser.add_argument("--train-metadata", default="train", help="pair pickle or split name")
    parser.add_argument("--val-metadata", default=None, help="pair pickle or split name (default: none)")
    parser.add_argument("--config", default=None, help="preset or config.json (default: the dataset's preset)")
    parser.add_argument("--out", required=True)
    parser.add_argument("--epochs", type=int, default=None)
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--accumulation-steps", type=int, default=None)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--checkpoint-every", type=int, default=None, help="steps between checkpoints")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--init", default=None, metavar="WEIGHTS",
                        help="start from these weights (ours or official) with a fresh optimiser and schedule, "
                             "e.g. after changing the augmentation; ignored with --resume")
    parser.add_argument("--deterministic", action="store_true")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--device", default=None, help="cpu to force gloo on a CUDA machine")
    parser.add_argument("--max-steps", type=int, default=None, help="stop (with a checkpoint) after N steps")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads per process")
    args = parser.parse_args(argv)

    from ..config import get_config
    from ..data.datasets import KittiDataset, PairsCSVDataset, ThreeDMatchDataset
    from ..model.checkpoint import create_model, load_state_dict_strict, read_state_dict
    from .trainer import Trainer

    ctx = setup(device=args.device)
    try:
        if args.threads:
            torch.set_num_threads(args.threads)
        outdoor = args.dataset in ("kitti", "synthetic-outdoor")
        cfg = get_config(args.config or ("kitti" if outdoor else "3dmatch"))
        if args.dataset == "3dmatch":
            train = ThreeDMatchDataset(args.root, args.train_metadata, "train", cfg, augment=True)
            val = ThreeDMatchDataset(args.root, args.val_metadata, "val", cfg) if args.val_metadata else None
        elif args.dataset == "kitti":
            train = KittiDataset(args.root, args.train_metadata, cfg, augment=True)
            val = KittiDataset(args.root, args.val_metadata, cfg) if args.val_metadata else None
        elif args.dataset == "csv":
            train, val = PairsCSVDataset(args.root, cfg, augment=True), None
        else:
            from .shipped import training_sets

            train, val = training_sets(args.dataset.split("-")[1], args.root, args.num_pairs, cfg,
                                       pair_distance=args.pair_distance)
        seed = cfg.train.seed if args.seed is None else args.seed
        model = create_model(cfg, seed)
        if args.init and not args.resume:
            state, embedded = read_state_dict(args.init)
            load_state_dict_strict(model, state, source=str(args.init))
            if embedded is not None and embedded.pyramid.neighbor_limits and not cfg.pyramid.neighbor_limits:
                cfg.pyramid.neighbor_limits = list(embedded.pyramid.neighbor_limits)
        trainer = Trainer(cfg, model, train, val, out_dir=args.out, device=ctx.device,
                          batch_size=args.batch_size, accumulation_steps=args.accumulation_steps, seed=seed,
                          deterministic=args.deterministic, checkpoint_every_steps=args.checkpoint_every,
                          num_workers=args.workers, max_epochs=args.epochs, max_steps=args.max_steps)
        trainer.fit(resume=args.resume)
    finally:
        cleanup()


if __name__ == "__main__":
    main()
