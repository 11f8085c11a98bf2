"""Preprocessing pyramid speed and memory (grid subsampling, node sampling, radius neighbours).

    .venv/bin/python benchmarks/bench_preprocess.py --repeats 5
    .venv/bin/python benchmarks/bench_preprocess.py --sections scaling --sizes 10000 100000 1000000

Sections:
  demo     the GeoTransformer demo pair (parity input.npz), full ``3dmatch`` preset; hybrid nodes when
           ``hybridpoint.data.hybrid`` is importable, else superpoint mode (printed).
  kitti    two real HDL-64 scans (shared/data/kitti_scans 000000/000001), each first reduced to a 0.3 m grid by
           barycentre ``grid_subsample`` (the KITTI pipeline uses open3d's voxel_down_sample, also a barycentre,
           with another cell origin), ``kitti`` preset with neighbour limits calibrated on that pair.
  scaling  synthetic pairs of N points per cloud on box surfaces at a 3DMatch-like raw density (4 points per
           2.5 cm cell of surface), 2.5 cm grid first; one subprocess per size for an honest peak RSS.

Times are wall-clock (median / min over the repeats); on a shared machine they are contended, so the load
average is printed before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from hybridpoint.config import Config, get_config
from hybridpoint.data.grid import grid_subsample
from hybridpoint.data.pyramid import build_pyramid, calibrate_neighbor_limits

SHARED = Path(os.environ.get("HYBRIDPOINT_SHARED", Path(__file__).resolve().parents[2] / "shared"))
DEMO = SHARED / "parity" / "hybridpoint_3dmatch" / "input.npz"
KITTI = SHARED / "data" / "kitti_scans"
RAW_DENSITY = 4 / 0.025**2  # points per m² of surface: ~4 raw points per 2.5 cm cell, as a 3DMatch fragment


def hybrid_config(name: str) -> tuple[Config, str]:
    try:
        import hybridpoint.data.hybrid  # noqa: F401
    except ImportError:
        return get_config(f"{name}-superpoint"), "superpoint nodes (hybridpoint.data.hybrid not importable)"
    return get_config(name), "hybrid nodes (ISS + NMS + non-salient)"


def timed_runs(clouds, config, repeats: int, **kwargs) -> dict[str, list[float]]:
    runs: dict[str, list[float]] = {"grid": [], "nodes": [], "neighbors": [], "total": []}
    for _ in range(repeats):
        stages: dict[str, float] = {}
        start = time.perf_counter()
        build_pyramid(clouds, config, timings=stages, **kwargs)
        runs["total"].append(time.perf_counter() - start)
        for key in ("grid", "nodes", "neighbors"):
            runs[key].append(stages[key])
    return runs


def report(title: str, runs: dict[str, list[float]]) -> None:
    print(f"  {title}")
    for key, values in runs.items():
        print(f"    {key:<10} median {np.median(values) * 1e3:8.1f} ms   min {np.min(values) * 1e3:8.1f} ms")


def levels_line(clouds, config, **kwargs) -> str:
    pyr = build_pyramid(clouds, config, **kwargs)
    return "levels " + " / ".join(str(len(p)) for p in pyr.points) + f"; salient per cloud {pyr.num_salient.tolist()}"


def bench_demo(repeats: int, grid_order: str) -> None:
    if not DEMO.exists():
        print(f"demo: {DEMO} absent, skipped")
        return
    z = np.load(DEMO)
    clouds = [z["ref_points"], z["src_points"]]
    config, mode = hybrid_config("3dmatch")
    print(f"demo pair ({len(clouds[0])} + {len(clouds[1])} points), preset 3dmatch, {mode}, grid order {grid_order}")
    print("  " + levels_line(clouds, config, grid_order=grid_order))
    report("all searches (as the reference)", timed_runs(clouds, config, repeats, grid_order=grid_order))
    report("without upsampling[0] (never read by the decoder)",
           timed_runs(clouds, config, repeats, grid_order=grid_order, full_upsampling=False))


def read_scan(path: Path) -> np.ndarray:
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3]


def bench_kitti(repeats: int, grid_order: str) -> None:
    paths = [KITTI / "000000.bin", KITTI / "000001.bin"]
    if not all(p.exists() for p in paths):
        print(f"kitti: {KITTI} absent, skipped")
        return
    raw = [read_scan(p) for p in paths]
    start = time.perf_counter()
    clouds = [grid_subsample(r, np.array([len(r)]), 0.3)[0] for r in raw]
    voxel_time = time.perf_counter() - start
    config, mode = hybrid_config("kitti")
    start = time.perf_counter()
    limits = calibrate_neighbor_limits([clouds], config)
    calib_time = time.perf_counter() - start
    config.pyramid.neighbor_limits = limits
    print(f"KITTI-size pair: {len(raw[0])} + {len(raw[1])} raw points -> 0.3 m barycentre grid "
          f"{len(clouds[0])} + {len(clouds[1])} ({voxel_time * 1e3:.0f} ms); preset kitti, {mode}")
    print(f"  neighbour limits calibrated on the pair: {limits} ({calib_time * 1e3:.0f} ms)")
    print("  " + levels_line(clouds, config, grid_order=grid_order))
    report("all searches", timed_runs(clouds, config, repeats, grid_order=grid_order))


def box_surface_cloud(n: int, seed: int) -> np.ndarray:
    """n points on the surfaces of a fixed arrangement of boxes, scaled to RAW_DENSITY; (n, 3) float32."""
    layout = np.random.default_rng(0)  # the same scene for every cloud
    boxes = layout.uniform([0, 0, 0, 0.3, 0.3, 0.3], [8, 8, 0.5, 2.5, 2.5, 2.5], (12, 6))  # corner, size
    faces = []  # (origin, u, v) of each face
    for corner, size in zip(boxes[:, :3], boxes[:, 3:]):
        for axis in range(3):
            u, v = (np.eye(3)[(axis + 1) % 3] * size, np.eye(3)[(axis + 2) % 3] * size)
            for side in (0, 1):
                faces.append((corner + side * np.eye(3)[axis] * size, u, v))
    areas = np.array([np.linalg.norm(np.cross(u, v)) for _, u, v in faces])
    scale = np.sqrt(n / RAW_DENSITY / areas.sum())
    rng = np.random.default_rng(seed)
    face = rng.choice(len(faces), size=n, p=areas / areas.sum())
    origin, u, v = (np.stack(parts) for parts in zip(*faces))
    st = rng.random((n, 2))
    pts = origin[face] + st[:, :1] * u[face] + st[:, 1:] * v[face]
    pts = pts * scale + rng.normal(0, 0.002, (n, 3))
    return (pts - pts.mean(0)).astype(np.float32)


def scaling_child(n: int, repeats: int, grid_order: str) -> dict:
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    raw = [box_surface_cloud(n, seed) for seed in (1, 2)]
    start = time.perf_counter()
    clouds = [grid_subsample(r, np.array([len(r)]), 0.025)[0] for r in raw]
    grid0 = time.perf_counter() - start
    config, mode = hybrid_config("3dmatch")
    runs = timed_runs(clouds, config, repeats, grid_order=grid_order)
    return {"n": n, "level0": [len(c) for c in clouds], "grid_2.5cm_s": grid0, "mode": mode,
            "median": {k: float(np.median(v)) for k, v in runs.items()},
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "rss_after_imports_mb": base_rss / 1024}


def bench_scaling(sizes: list[int], repeats: int, grid_order: str) -> None:
    print("scaling (synthetic box surfaces, N raw points per cloud, 2 clouds; one subprocess per size)")
    print(f"  {'N':>9} {'level 0':>17} {'2.5cm grid':>10} {'grid':>8} {'nodes':>8} {'neigh':>8} {'total':>8} "
          f"{'ms/1k L0':>8} {'peak RSS':>9}")
    for n in sizes:
        out = subprocess.run([sys.executable, __file__, "--child", str(n), "--repeats", str(repeats),
                              "--grid-order", grid_order], capture_output=True, text=True)
        if out.returncode:
            print(f"  {n:>9} failed: {out.stderr.strip().splitlines()[-1] if out.stderr else out.returncode}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        m = r["median"]
        l0 = sum(r["level0"])
        print(f"  {n:>9} {'+'.join(map(str, r['level0'])):>17} {r['grid_2.5cm_s'] * 1e3:8.0f}ms "
              f"{m['grid'] * 1e3:6.0f}ms {m['nodes'] * 1e3:6.0f}ms {m['neighbors'] * 1e3:6.0f}ms "
              f"{m['total'] * 1e3:6.0f}ms {m['total'] * 1e6 / l0:8.2f} {r['peak_rss_mb']:7.0f}MB")
    print(f"  (medians; RSS after imports alone: {r['rss_after_imports_mb']:.0f} MB; {r['mode']})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--sections", nargs="+", default=["demo", "kitti", "scaling"],
                        choices=["demo", "kitti", "scaling"])
    parser.add_argument("--sizes", nargs="+", type=int, default=[10_000, 30_000, 100_000, 300_000, 1_000_000])
    parser.add_argument("--grid-order", default="sorted", choices=["sorted", "reference"])
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(scaling_child(args.child, args.repeats, args.grid_order)))
        return
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    if "demo" in args.sections:
        bench_demo(args.repeats, args.grid_order)
    if "kitti" in args.sections:
        bench_kitti(args.repeats, args.grid_order)
    if "scaling" in args.sections:
        bench_scaling(args.sizes, max(1, min(args.repeats, 3)), args.grid_order)
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
