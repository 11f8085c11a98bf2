"""End-to-end speed and memory of ``hybridpoint.register``, per stage.

Cases (each in its own subprocess, so peak RSS is that case's alone):
  demo   the GeoTransformer demo pair (shared/parity/hybridpoint_3dmatch) with the full official 3DMatch model
         (the parity weights: same architecture and size as the released checkpoint).
  kitti  a KITTI-size pair (shared/data/kitti_scans 000000 vs 000001 after a 0.3 m voxel grid) with the full
         official KITTI architecture (random weights; neighbour limits calibrated on the pair).
  large  the bundled synthetic street pair (samples/street_*.ply) densified to --large-points points a cloud
         (every point repeated with 2 cm of seeded jitter), through the shipped default call
         ``hybridpoint.register(src, ref)``: the outdoor model, voxelised, refined and assessed, as a user's
         dense scans would go (not the parity path).

Usage: python benchmarks/bench_pipeline.py [--repeats 5] [--threads 2] [--cases demo kitti large] [--device cpu]
       [--allocator tuned|default|both] [--large-points 2000000]
``tuned`` (the default, as the CLI runs): ``hybridpoint.runtime.tune_allocator()`` first; ``both`` prints each.
Targets (issue 3, 2 threads): demo ≤ 1.5 s median (stretch 1.0 s), ≤ 1 GB; KITTI-size ≤ 6 s, ≤ 2 GB.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
STAGES = ["preprocess", "backbone", "transformer", "coarse_matching", "fine_matching", "registration", "refine",
          "evaluate", "total"]
REPO = Path(__file__).resolve().parents[1]


def densified(path: Path, points: int, rng):
    """The (N, 3) cloud at ``path`` with every point repeated to about ``points`` points, 2 cm of Gaussian jitter
    each (float32)."""
    from hybridpoint.data.io import read_points

    base = read_points(path)
    k = max(1, round(points / len(base)))
    return (base.repeat(k, axis=0) + rng.normal(0.0, 0.02, (len(base) * k, 3))).astype("float32")


def run_case(name: str, repeats: int, threads: int, device: str, allocator: str = "tuned",
             large_points: int = 2_000_000) -> dict:
    import numpy as np
    import torch

    if allocator == "tuned":
        from hybridpoint.runtime import tune_allocator

        tune_allocator()

    import hybridpoint
    from hybridpoint.data.grid import grid_subsample
    from hybridpoint.data.pyramid import calibrate_neighbor_limits
    from hybridpoint.model.checkpoint import create_model, load_checkpoint

    torch.set_num_threads(threads)
    call = dict(voxelize=False, rotation_search=False)
    if name == "large":
        rng = np.random.default_rng(0)
        ref, src = (densified(REPO / "samples" / f"street_{which}.ply", large_points, rng) for which in ("ref", "src"))
        model, call = None, {}  # the shipped default call
    elif name == "demo":
        case = SHARED / "parity" / "hybridpoint_3dmatch"
        model = load_checkpoint(case / "weights.pth.tar", config=case / "config.json")
        inp = np.load(case / "input.npz")
        src, ref = inp["src_points"], inp["ref_points"]
    else:
        scans = SHARED / "data" / "kitti_scans"
        clouds = []
        for frame in ("000000", "000001"):
            raw = np.fromfile(scans / f"{frame}.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
            pts, _ = grid_subsample(np.ascontiguousarray(raw), np.array([len(raw)]), 0.3)
            clouds.append(pts)
        ref, src = clouds
        cfg = hybridpoint.get_config("kitti")
        cfg.pyramid.neighbor_limits = calibrate_neighbor_limits([[ref, src]], cfg)
        model = create_model(cfg, seed=0)
    if model is not None:
        model = model.to(device).eval()
    else:
        call["device"] = device
    records = []
    for _ in range(repeats + 1):  # the first run warms up
        start = time.perf_counter()
        # demo, kitti: one pass, as the reference (random-weight models are never confident, so "auto" would search)
        result = hybridpoint.register(src, ref, model, **call)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        result.timings["total"] = time.perf_counter() - start
        records.append(result.timings)
    records = records[1:]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    med = {k: statistics.median(r.get(k, 0.0) for r in records) for k in STAGES}
    return {"case": name, "points": [len(ref), len(src)], "median_s": med,
            "min_total_s": min(r["total"] for r in records), "peak_rss_mb": peak_mb, "threads": threads,
            "repeats": repeats, "num_correspondences": int(len(result.corr_scores)),
            "success": bool(result.success)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cases", nargs="+", default=["demo", "kitti"])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--allocator", choices=["tuned", "default", "both"], default="tuned")
    parser.add_argument("--large-points", type=int, default=2_000_000, help="points a cloud in the large case")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(run_case(args.child, args.repeats, args.threads, args.device, args.allocator,
                                  args.large_points)))
        return
    allocators = ["tuned", "default"] if args.allocator == "both" else [args.allocator]
    print(f"{'case':6s} {'alloc':7s} {'points':>15s} " + " ".join(f"{s[:11]:>11s}" for s in STAGES)
          + "   min   peak MB")
    for name in args.cases:
        for alloc in allocators:
            proc = subprocess.run([sys.executable, __file__, "--child", name, "--repeats", str(args.repeats),
                                   "--threads", str(args.threads), "--device", args.device, "--allocator", alloc,
                                   "--large-points", str(args.large_points)],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                print(f"{name}: failed\n{proc.stderr}", file=sys.stderr)
                continue
            r = json.loads(proc.stdout.strip().splitlines()[-1])
            pts = f"{r['points'][0]}+{r['points'][1]}"
            print(f"{name:6s} {alloc:7s} {pts:>15s} " + " ".join(f"{r['median_s'][s]:11.3f}" for s in STAGES)
                  + f" {r['min_total_s']:5.2f} {r['peak_rss_mb']:8.0f}")
    print(f"(median of {args.repeats} runs after one warm-up, {args.threads} threads, device {args.device}; seconds)")


if __name__ == "__main__":
    main()
