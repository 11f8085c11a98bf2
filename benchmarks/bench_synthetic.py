"""Throughput and statistics of the synthetic pair generator at default settings.

    .venv/bin/python benchmarks/bench_synthetic.py [--pairs 10] [--lo-pairs 5] [--outdoor-pairs 10] [--compare]

Prints pairs per second (single process, NumPy threads as configured), point counts and overlaps for
indoor 3DMatch-range (> 0.3) and 3DLoMatch-range (0.1-0.3) pairs and outdoor pairs. ``--compare`` also
prints the same fragment statistics for the real clouds in ``../shared/data`` (looked at, never used for
training): nearest-neighbour spacing, local plane residual (thickness/noise), range percentiles.
"""

from __future__ import annotations

import argparse
import glob
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from hybridpoint.data.synthetic import make_indoor_pair, make_outdoor_pair
from hybridpoint.data.synthetic.scenes import grid_barycentre
from hybridpoint.utils.unpickle import load_torch_array

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def cloud_stats(points: np.ndarray) -> dict[str, float]:
    """NN spacing (cm), median local plane residual (mm, 7.5 cm neighbourhoods of every 10th point) and
    median range (m) of one (N, 3) cloud."""
    p = np.asarray(points, np.float64)
    tree = cKDTree(p)
    nn = tree.query(p, k=2)[0][:, 1]
    res = []
    for idx in tree.query_ball_point(p[::10], 0.075):
        if len(idx) >= 8:
            q = p[idx] - p[idx].mean(0)
            res.append(np.sqrt(max(np.linalg.eigvalsh(q.T @ q / len(idx))[0], 0.0)))
    return {"nn_cm": 100 * float(np.median(nn)), "plane_mm": 1000 * float(np.median(res)),
            "range_m": float(np.median(np.linalg.norm(p, axis=1)))}


def run(name: str, make, n: int, stats: bool) -> None:
    counts, overlaps, times, extra = [], [], [], []
    for seed in range(n):
        t = time.perf_counter()
        pair = make(seed)
        times.append(time.perf_counter() - t)
        counts += [len(pair.ref_points), len(pair.src_points)]
        overlaps.append(pair.overlap)
        if stats and seed < 3:
            extra.append(cloud_stats(pair.ref_points))
        if "distance" in pair.meta:
            extra.append({"distance_m": pair.meta["distance"]})
    total = sum(times)
    print(f"{name:22s} {n / total:5.2f} pairs/s  ({total / n:.2f} s/pair, max {max(times):.2f} s)  points "
          f"{int(np.min(counts))}-{int(np.max(counts))} (median {int(np.median(counts))})  overlap "
          f"{np.min(overlaps):.2f}-{np.max(overlaps):.2f} (median {np.median(overlaps):.2f})")
    if extra:
        keys = sorted({k for e in extra for k in e})
        print(" " * 23 + "  ".join(f"{k}={np.median([e[k] for e in extra if k in e]):.2f}" for k in keys))


def compare_real() -> None:
    frags = sorted(glob.glob(str(SHARED / "3dmatch_mini" / "data" / "test" / "*" / "*.pth")))
    if frags:
        st = [cloud_stats(load_torch_array(f)) for f in frags[:5]]
        n = [len(load_torch_array(f)) for f in frags]
        print(f"{'real 3DMatch (test)':22s} points {min(n)}-{max(n)}  " + "  ".join(
            f"{k}={np.median([s[k] for s in st]):.2f}" for k in st[0]))
    scans = sorted(glob.glob(str(SHARED / "kitti_scans" / "*.bin")))
    if scans:
        clouds = [np.fromfile(f, np.float32).reshape(-1, 4)[:, :3].astype(np.float64) for f in scans]
        n = [len(grid_barycentre(c, 0.3)) for c in clouds]
        print(f"{'real KITTI (0.3 m)':22s} points {min(n)}-{max(n)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=10, help="indoor 3DMatch-range pairs")
    ap.add_argument("--lo-pairs", type=int, default=5, help="indoor 3DLoMatch-range pairs")
    ap.add_argument("--outdoor-pairs", type=int, default=10)
    ap.add_argument("--compare", action="store_true", help="also print statistics of the real data")
    args = ap.parse_args()
    run("indoor (0.3-1.0)", lambda s: make_indoor_pair(s), args.pairs, args.compare)
    if args.lo_pairs:
        run("indoor (0.1-0.3)", lambda s: make_indoor_pair(s, overlap_range=(0.1, 0.3)), args.lo_pairs, False)
    run("outdoor", lambda s: make_outdoor_pair(s), args.outdoor_pairs, False)
    if args.compare:
        compare_real()


if __name__ == "__main__":
    main()
