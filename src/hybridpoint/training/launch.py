"""The training launcher: ``python -m hybridpoint.training.launch`` (``hybridpoint train`` calls it too).

Launch with ``torchrun`` for data-parallel training (one process per GPU or CPU worker)::

    torchrun --nproc_per_node 2 -m hybridpoint.training.launch --dataset 3dmatch --root DATA --out runs/x

(``-m hybridpoint.training.distributed`` still works, for older command lines.) The process-group helpers are in
:mod:`hybridpoint.utils.distributed`.
"""

from __future__ import annotations

import argparse
from typing import Sequence

import torch

from ..utils.distributed import cleanup, setup

DATASETS = ("3dmatch", "kitti", "csv", "synthetic-indoor", "synthetic-outdoor")


def main(argv: Sequence[str] | None = None) -> None:
    """torchrun entry point: train on a 3DMatch / KITTI / pairs-CSV dataset (see ``--help``)."""
    parser = argparse.ArgumentParser(prog="python -m hybridpoint.training.launch",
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
