"""Local refinement after our model: RRE / RTE before and after, and the added time, on the real pairs.

Lists: ``room`` (samples/room_*.ply and its ground truth), 3DMatch / 3DLoMatch mini pairs and KITTI (frames 1-5
into 0 against the ICP pseudo ground truth; pairs loaded as ``compare_baselines.load_pairs``, frame 1 added).
Each pair runs ``hybridpoint.register(src, ref, refine=None)`` once (the default call otherwise: shipped model
chosen by extent, default max_correspondence_distance d); every refiner then starts from that transform on the
same input clouds at the same d and grid as ``register(refine=...)``:

* ``gicp`` / ``icp``: :func:`hybridpoint.registration.refine.refine` (two stages: 4 d on a 2-voxel grid, then
  d on the model's input grid) with small_gicp (when installed) and with the NumPy fallback; ``o3d-p2l``:
  Open3D's point-to-plane ICP at d on the input grid (one stage), for reference.

Columns: n; RMSE<0.2: share of pairs whose mean src displacement under inv(T_gt) T is < 0.2 m (the per-pair
3DMatch criterion of compare_baselines; KITTI: RRE < 5° and RTE < 2 m); RRE / RTE: median over all pairs and
mean over the pairs that succeed before refinement; kept: share of pairs where the refined transform was kept
(not worse at d); s/pair: seconds per pair (model: the whole unrefined register call; refiners: added time).

Usage: python benchmarks/bench_refine.py [--lists room 3DMatch 3DLoMatch KITTI] [--max-pairs N]
           [--cache DIR] [--distances]
``--cache`` keeps the unrefined transforms (rerun refiners without the model); ``--distances`` also prints the
fitness under the ground truth against d (the default d's justification).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import hybridpoint
from hybridpoint.api import default_max_correspondence_distance, shipped_model
from hybridpoint.data.io import read_points
from hybridpoint.registration import metrics as M
from hybridpoint.registration.refine import have_small_gicp, refine

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare_baselines import DATA, SETTINGS, load_pairs  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def pairs_for(name: str, max_pairs: int | None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    if name == "room":
        return [(read_points(ROOT / "samples/room_src.ply"), read_points(ROOT / "samples/room_ref.ply"),
                 np.loadtxt(ROOT / "samples/room_gt.txt"))]
    pairs = load_pairs(name, max_pairs)
    if name == "KITTI":  # compare_baselines starts at frame 2; the issue asks for frames 1-5
        root = DATA / "kitti_scans"
        rows = np.loadtxt(root / "pseudo_gt_icp_to_frame0.txt", comments="#")
        row = rows[rows[:, 1] == 1][0]
        pairs.insert(0, (read_points(root / "000001.bin"), pairs[0][1], row[2:].reshape(4, 4)))
    return pairs[:max_pairs]


def o3d_point_to_plane(src, ref, T, d, grid):
    import open3d as o3d

    reg = o3d.pipelines.registration
    s, r = (o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(grid) for p in (src, ref))
    r.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    out = reg.registration_icp(s, r, d, T, reg.TransformationEstimationPointToPlane(),
                               reg.ICPConvergenceCriteria(max_iteration=30))
    return np.asarray(out.transformation).copy()


def refiners(grid: float) -> dict:
    out = {}
    backends = (["small_gicp"] if have_small_gicp() else []) + ["numpy"]
    for method in ("gicp", "icp"):
        for backend in backends:
            out[f"{method}-{backend}"] = (lambda s, r, T, d, m=method, b=backend:
                                          refine(s, r, T, d, m, voxel_size=grid, backend=b))
    try:
        import open3d  # noqa: F401

        out["o3d-p2l"] = lambda s, r, T, d: o3d_point_to_plane(s, r, T, d, grid)
    except ImportError:
        pass
    return out


def success_fn(name: str):
    return SETTINGS["3DMatch"][2] if name == "room" else SETTINGS[name][2]


def run_list(name: str, max_pairs: int | None, cache: Path | None, distances: bool,
             methods: list[str] | None = None) -> list[tuple]:
    pairs = pairs_for(name, max_pairs)
    cfg = shipped_model("outdoor" if name == "KITTI" else "indoor").cfg
    d, grid = default_max_correspondence_distance(cfg), cfg.pyramid.init_voxel_size
    ok = success_fn(name)
    records: dict[str, list] = {"model": []}
    base_ok = []
    for i, (src, ref, T_gt) in enumerate(pairs):
        path = cache / f"{name}_{i}.npz" if cache else None
        if path is not None and path.exists():
            z = np.load(path)
            T0, secs = z["T"], float(z["s"])
        else:
            t0 = time.perf_counter()
            T0 = hybridpoint.register(src, ref, refine=None).transform
            secs = time.perf_counter() - t0
            if path is not None:
                np.savez(path, T=T0, s=secs)
        base_ok.append(bool(ok(T_gt, T0, src)))
        records["model"].append((T0, secs, True))
        for label, fn in refiners(grid).items():
            if methods and label not in methods:
                continue
            t0 = time.perf_counter()
            out = fn(src, ref, T0, d)
            secs = time.perf_counter() - t0
            T, kept = (out.transform, out.accepted) if hasattr(out, "accepted") else (out, True)
            records.setdefault(label, []).append((T, secs, kept))
        if distances:
            fits = [M.evaluate_registration(src, ref, f * grid, T_gt)[0] for f in (0.5, 1, 1.5, 2, 3, 4, 8)]
            print(f"  {name} {i}: fitness under GT at (0.5,1,1.5,2,3,4,8)x{grid:g} m: "
                  + " ".join(f"{v:.3f}" for v in fits), flush=True)
        print(f"  done {name} pair {i}", flush=True)
    rows = []
    for label, recs in records.items():
        errs = np.array([M.isotropic_transform_error(T_gt, T) for (T, _, _), (_, _, T_gt) in zip(recs, pairs)])
        succ = [bool(ok(T_gt, T, src)) for (T, _, _), (src, _, T_gt) in zip(recs, pairs)]
        base = np.asarray(base_ok)
        rows.append((name, label, dict(n=len(pairs), RR=float(np.mean(succ)), RRE_med=float(np.median(errs[:, 0])),
                                       RTE_med=float(np.median(errs[:, 1])),
                                       RRE=float(errs[base, 0].mean()) if base.any() else float("nan"),
                                       RTE=float(errs[base, 1].mean()) if base.any() else float("nan"),
                                       kept=float(np.mean([k for _, _, k in recs])),
                                       s=float(np.mean([s for _, s, _ in recs])))))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--lists", nargs="+", default=["room", "3DMatch", "3DLoMatch", "KITTI"],
                   choices=["room", *SETTINGS])
    p.add_argument("--max-pairs", type=int, default=None)
    p.add_argument("--cache", type=Path, default=None, help="folder for the unrefined transforms")
    p.add_argument("--distances", action="store_true", help="print fitness under the ground truth against d")
    p.add_argument("--methods", nargs="+", default=None,
                   help="only these refiners (gicp-small_gicp gicp-numpy icp-small_gicp icp-numpy o3d-p2l)")
    args = p.parse_args()
    if args.cache:
        args.cache.mkdir(parents=True, exist_ok=True)
    rows = [r for name in args.lists for r in run_list(name, args.max_pairs, args.cache, args.distances,
                                                              args.methods)]
    cols = ["n", "RMSE<0.2", "RRE med", "RTE med", "RRE", "RTE", "kept", "s/pair"]
    print(f"\n{'list':<10}{'method':<17}" + "".join(f"{c:>10}" for c in cols))
    for name, label, r in rows:
        cells = [f"{r['n']:>10d}", f"{100 * r['RR']:>9.1f}%", f"{r['RRE_med']:>9.3f}°",
                 f"{100 * r['RTE_med']:>8.2f}cm",
                 f"{r['RRE']:>9.3f}°", f"{100 * r['RTE']:>8.2f}cm", f"{100 * r['kept']:>9.0f}%", f"{r['s']:>10.2f}"]
        print(f"{name:<10}{label:<17}" + "".join(cells))
    print("RRE/RTE med: median over all pairs; RRE/RTE: mean over the pairs the model alone gets right; "
          "s/pair: model = whole register(refine=None), refiners = added seconds; KITTI GT is ICP pseudo GT.")


if __name__ == "__main__":
    main()
