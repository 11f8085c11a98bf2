"""Training throughput on CPU: iterations/second of :class:`hybridpoint.training.trainer.Trainer`.

Two variants on synthetic 3DMatch-format pairs (``hybridpoint.data.synthetic.export_3dmatch``: simulated RGB-D
fragments of 15k-30k points, on a 2.5 cm grid, written to a temporary folder, never the real data):

* ``full``: the ``3dmatch`` preset (HybridPoint, 10.1 M parameters, 128 sampled patches of 64 points,
  100 Sinkhorn iterations), training augmentation on, batch 1;
* ``small``: the same pipeline with an 8-channel backbone, a 32-d transformer, 32 patches of 32 points and
  10 Sinkhorn iterations (the unit tests' model).

Per variant: ``--steps`` iterations after one warm-up iteration; ``it/s`` is iterations over wall time of the
whole loop (data loading, pyramid and hybrid sampling included, ``--workers`` DataLoader processes), ``step s``
the mean model forward + backward + optimiser time, ``data s`` the rest.

Usage: ``.venv/bin/python benchmarks/bench_training.py [--steps 3] [--pairs 2] [--workers 0] [--threads 2]``
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from hybridpoint.config import get_config
from hybridpoint.data.datasets import ThreeDMatchDataset
from hybridpoint.data.synthetic import export_3dmatch
from hybridpoint.model.checkpoint import create_model
from hybridpoint.training.trainer import Trainer, read_history

VARIANTS = {
    "full": {},
    "small": {
        "backbone": {"init_dim": 8, "output_dim": 32, "group_norm": 4},
        "transformer": {"input_dim": 128, "hidden_dim": 32, "output_dim": 32},
        "coarse": {"num_targets": 32},
        "fine": {"num_points_in_patch": 32, "num_sinkhorn_iterations": 10},
    },
}


def run(name: str, root: Path, steps: int, workers: int, device: str) -> dict:
    cfg = get_config("3dmatch", **VARIANTS[name])
    ds = ThreeDMatchDataset(root, split="train", config=cfg, augment=True)
    out = Path(tempfile.mkdtemp(prefix=f"bench-train-{name}-"))
    model = create_model(cfg, seed=0)
    trainer = Trainer(cfg, model, ds, out_dir=out, device=device, num_workers=workers, max_steps=1,
                      progress=False, tensorboard=False, keep_epoch_checkpoints=False)
    trainer.fit()  # warm-up step (allocator, lazy imports)
    trainer.max_steps = 1 + steps
    start = time.perf_counter()
    trainer.fit(resume=True)
    wall = time.perf_counter() - start
    records = read_history(out)[1:]
    step = sum(r["seconds"] for r in records) / len(records)
    return {"variant": name, "params": sum(p.numel() for p in model.parameters()), "it/s": len(records) / wall,
            "step s": step, "data s": wall / len(records) - step}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--pairs", type=int, default=2)
    parser.add_argument("--workers", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    root = Path(tempfile.mkdtemp(prefix="bench-train-data-"))
    t0 = time.perf_counter()
    export_3dmatch(root, args.pairs, seed=0)
    ds = ThreeDMatchDataset(root, split="train")
    sizes = [len(ds[i]["ref_points"]) for i in range(len(ds))] + [len(ds[i]["src_points"]) for i in range(len(ds))]
    print(f"{args.pairs} synthetic pairs, {min(sizes)}-{max(sizes)} points per cloud "
          f"(generated in {time.perf_counter() - t0:.1f} s); {args.threads} threads, {args.workers} workers, "
          f"device {args.device}")
    print(f"{'variant':8} {'params':>10} {'it/s':>7} {'step s':>7} {'data s':>7}")
    for name in args.variants:
        r = run(name, root, args.steps, args.workers, args.device)
        print(f"{r['variant']:8} {r['params']:>10,} {r['it/s']:>7.3f} {r['step s']:>7.2f} {r['data s']:>7.2f}")


if __name__ == "__main__":
    main()
