"""Train (or continue) a shipped model on synthetic pairs, optionally warm-started from earlier weights.

The same run as ``python -m hybridpoint.training.distributed --dataset synthetic-<kind> ...`` plus ``--init``:
start from a checkpoint's weights (a new optimiser and schedule), e.g. after changing the augmentation.

Usage: python scripts/train_shipped.py --kind indoor --out runs/indoor2 --init runs/indoor/last/model.safetensors
       python scripts/train_shipped.py --kind indoor --out runs/indoor2 --resume        # after an interruption
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from hybridpoint.config import get_config
from hybridpoint.model.checkpoint import create_model, load_state_dict_strict, read_state_dict
from hybridpoint.training.shipped import PRESETS, training_sets
from hybridpoint.training.trainer import Trainer


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kind", choices=["indoor", "outdoor"], required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--cache", type=Path, default=Path("runs/cache"))
    p.add_argument("--num-pairs", type=int, default=None, help="default 320 indoor / 600 outdoor")
    p.add_argument("--init", type=Path, default=None, help="start from these weights")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--checkpoint-every", type=int, default=100)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    cfg = get_config(PRESETS[args.kind])
    train, val = training_sets(args.kind, args.cache, args.num_pairs, cfg)
    model = create_model(cfg, cfg.train.seed)
    if args.init is not None and not args.resume:
        state, embedded = read_state_dict(args.init)
        load_state_dict_strict(model, state, source=str(args.init))
        if embedded is not None and embedded.pyramid.neighbor_limits:
            cfg.pyramid.neighbor_limits = list(embedded.pyramid.neighbor_limits)
    trainer = Trainer(cfg, model, train, val, out_dir=args.out, checkpoint_every_steps=args.checkpoint_every)
    trainer.fit(resume=args.resume)


if __name__ == "__main__":
    main()
