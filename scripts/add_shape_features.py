"""Continue a training run with the shape-feature inputs (backbone.shape_features): a new run folder starting
exactly where the old one stopped.

The first KPConv gains zero weights (and zero Adam moments) for the three new input channels, so the new run's
first step sees the old model's outputs; resume it like any run:

    python scripts/add_shape_features.py checkpoints/indoor-lrf runs/indoor-lrf-shape
    python scripts/train_shipped.py --kind indoor --config runs/indoor-lrf-shape/config.json --num-pairs 1500 \
        --out runs/indoor-lrf-shape --resume
"""

from __future__ import annotations

import argparse
import sys

from hybridpoint.errors import HybridPointError
from hybridpoint.training.extend import add_shape_features


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="a run folder with last/ (model.safetensors, trainer_state.pt)")
    p.add_argument("out", help="the new run folder")
    args = p.parse_args()
    try:
        cfg = add_shape_features(args.run, args.out)
    except HybridPointError as exc:
        print(f"add_shape_features.py: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"wrote {args.out} ({cfg.name}); resume it with --config {args.out}/config.json --resume")


if __name__ == "__main__":
    main()
