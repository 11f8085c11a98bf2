"""Install a trained checkpoint as a shipped model inside the package, and check the installed copy.

Compares the checkpoint and the installed copy (fp32 by default; ``--half`` stores fp16) on the bundled sample
pair and on held-out synthetic pairs (seed 9000): the largest difference of the estimated transforms and whether
each pair's success agrees. fp16 moved one outdoor pair's transform by 0.3 m (an LGR tie flipping), so the shipped
models are fp32: 3.4 MB (indoor) and 7.2 MB (outdoor).

Usage: python scripts/ship_weights.py runs/indoor/last/model.safetensors indoor [--pairs 6] [--half]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import hybridpoint
from hybridpoint.data.io import read_points
from hybridpoint.registration import metrics as M
from hybridpoint.training.shipped import held_out_pairs
from hybridpoint.weights import install_weights

SAMPLES = Path(__file__).resolve().parents[1] / "samples"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("name", choices=["indoor", "outdoor"])
    p.add_argument("--pairs", type=int, default=6)
    p.add_argument("--half", action="store_true", help="store fp16")
    p.add_argument("--cache", type=Path, default=Path("runs/cache"), help="synthetic pair cache root")
    args = p.parse_args()

    from safetensors import safe_open

    with safe_open(str(args.checkpoint), framework="pt") as f:
        meta = f.metadata() or {}
    extra = {"global_step": json.loads(meta.get("global_step", "null")),
             "trained_on": f"synthetic-{args.name} (hybridpoint.data.synthetic)"}
    full = hybridpoint.load_model(weights=args.checkpoint, device="cpu")
    path = install_weights(full, args.name, half=args.half, extra=extra)
    half = hybridpoint.load_model(config=args.name, device="cpu")
    print(f"installed {path} ({path.stat().st_size / 2**20:.2f} MB, {'fp16' if args.half else 'fp32'}, step "
          f"{extra['global_step']}, {sum(q.numel() for q in half.parameters()):,} parameters)")

    pairs = []
    if args.name == "indoor":
        pairs.append(("sample", read_points(SAMPLES / "room_src.ply"), read_points(SAMPLES / "room_ref.ply"),
                      np.loadtxt(SAMPLES / "room_gt.txt")))
    for i, pair in enumerate(held_out_pairs(args.name, args.pairs, args.cache)):
        pairs.append((f"val{i}", pair["src_points"], pair["ref_points"], pair["transform"]))
    worst, agree = 0.0, 0
    for label, src, ref, T_gt in pairs:
        a = hybridpoint.register(src, ref, full, rotation_search=False)
        b = hybridpoint.register(src, ref, half, rotation_search=False)
        diff = float(np.abs(a.transform - b.transform).max())
        worst = max(worst, diff)
        ok = [bool(M.rmse_src(src, T_gt, r.transform) < 0.2) if args.name == "indoor"
              else bool(M.kitti_success(T_gt, r.transform, 5.0, 2.0)) for r in (a, b)]
        agree += ok[0] == ok[1]
        print(f"{label:7s} checkpoint ok {ok[0]!s:5s} installed ok {ok[1]!s:5s} max |dT| {diff:.2e}  "
              f"RRE {M.relative_rotation_error(T_gt, b.transform):.2f} deg  "
              f"RTE {M.relative_translation_error(T_gt, b.transform):.3f} m")
    print(f"installed vs checkpoint: success agrees on {agree}/{len(pairs)} pairs, largest transform difference "
          f"{worst:.2e}")


if __name__ == "__main__":
    main()
