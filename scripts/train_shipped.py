"""Train (or continue) a shipped model on its synthetic pairs: ``hybridpoint.training.launch`` with the
shipped model's preset, training set and pair distances filled in.

Usage: python scripts/train_shipped.py --kind indoor --out runs/indoor2 --init runs/indoor/last/model.safetensors
       python scripts/train_shipped.py --kind indoor --out runs/indoor2 --resume        # after an interruption
Another stage's settings: --config checkpoints/indoor-180/config.json --num-pairs 1500 --out checkpoints/indoor-180
"""

from __future__ import annotations

import argparse

from hybridpoint.training import launch
from hybridpoint.training.shipped import NUM_TRAIN_PAIRS, OUTDOOR_PAIR_DISTANCE, PRESETS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kind", choices=["indoor", "outdoor"], required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--cache", default="runs/cache")
    p.add_argument("--num-pairs", type=int, default=None, help="default 500 indoor / 600 outdoor")
    p.add_argument("--config", default=None, help="preset or config.json (default: the shipped model's preset)")
    p.add_argument("--init", default=None, help="start from these weights (fresh optimiser and schedule)")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers (default 0: data in the training "
                   "process, as the shipped models were trained on 2 cores)")
    p.add_argument("--checkpoint-every", type=int, default=100)
    p.add_argument("--max-steps", type=int, default=None)
    args = p.parse_args()
    argv = ["--dataset", f"synthetic-{args.kind}", "--root", args.cache, "--config", args.config or PRESETS[args.kind],
            "--num-pairs", str(args.num_pairs or NUM_TRAIN_PAIRS[args.kind]), "--out", args.out,
            "--workers", str(args.workers), "--threads", str(args.threads),
            "--checkpoint-every", str(args.checkpoint_every)]
    if args.kind == "outdoor":
        argv += ["--pair-distance", *map(str, OUTDOOR_PAIR_DISTANCE)]
    if args.init:
        argv += ["--init", args.init]
    if args.resume:
        argv.append("--resume")
    if args.max_steps is not None:
        argv += ["--max-steps", str(args.max_steps)]
    launch.main(argv)


if __name__ == "__main__":
    main()
