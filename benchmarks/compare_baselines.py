"""Our model against Open3D FPFH + RANSAC (and + point-to-plane ICP), in one process, on the same real pairs.

Lists: 3DMatch / 3DLoMatch (shared/data/3dmatch_mini) and KITTI (shared/data/kitti_scans, frame 0 vs 2-5 against
the ICP pseudo ground truth; a smoke test, not an accuracy claim).
Per method and list:
* RR, the official criterion only: 3DMatch / 3DLoMatch the gt.info error < 0.2² on the non-consecutive pairs of the
  list, per scene then over scenes (``hybridpoint evaluate``'s RR restricted to these pairs, ``evaluate_poses``
  with ``present_only``; "RR pairs" says how many entered it); KITTI RRE < 5° and RTE < 2 m over every pair.
* RMSE recall (3DMatch / 3DLoMatch): share of all pairs whose mean src displacement under inv(T_gt) T_est (the
  reference Evaluator's RMSE) is < 0.2 m, as the data README's FPFH figures.
* mean RRE / RTE over the pairs that succeed by RMSE recall (KITTI: by RR), IR / FMR (IR ≥ 5 %) where the method
  has correspondences (ours: the dense correspondences; FPFH: the nearest-neighbour feature matches RANSAC
  samples from, mutual filter off) and seconds per pair.

Usage: python benchmarks/compare_baselines.py [--weights W --config C] [--kitti-weights W --kitti-config C]
           [--lists 3DMatch 3DLoMatch KITTI] [--max-pairs N] [--ransac-iterations 100000]
Our model defaults to the shipped indoor / outdoor models and is skipped with a note when they are absent.
The baselines need Open3D: pip install open3d-cpu (and apt-get install libusb-1.0-0).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from hybridpoint.data.grid import grid_subsample
from hybridpoint.data.io import read_points
from hybridpoint.evaluation.logs import evaluate_poses
from hybridpoint.registration import metrics as M
from hybridpoint.utils.unpickle import load_pickle

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
# list -> (FPFH voxel, IR radius of the correspondences, per-pair success test on (T_gt, T_est, src points):
# RMSE recall's for 3DMatch / 3DLoMatch, RR's for KITTI).
SETTINGS = {
    "3DMatch": (0.05, 0.1, lambda T_gt, T, src: M.rmse_src(src, T_gt, T) < 0.2),
    "3DLoMatch": (0.05, 0.1, lambda T_gt, T, src: M.rmse_src(src, T_gt, T) < 0.2),
    "KITTI": (0.3, 1.0, lambda T_gt, T, src: M.kitti_success(T_gt, T, 5.0, 2.0)),
}
FMR_THRESHOLD = 0.05
KITTI_INPUT_VOXEL = 0.3  # the KITTI benchmark feeds 0.3 m voxel-downsampled scans to the model

# A method maps (src, ref) (N, 3) float64 to (T_est (4, 4) src -> ref, ref_corr (C, 3), src_corr (C, 3) or None).
Method = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]


class Pair(NamedTuple):
    """src (N, 3), ref (M, 3), T_gt (4, 4) src -> ref, float64; key (scene, frag_id0, frag_id1) for gt.log lists."""

    src: np.ndarray
    ref: np.ndarray
    T_gt: np.ndarray
    key: tuple[str, int, int] | None = None


def gt_dir(name: str) -> Path | None:
    """The official gt.log / gt.info folder of a 3DMatch-type list (None for KITTI)."""
    return None if name == "KITTI" else DATA / "3dmatch_mini" / "metadata" / "benchmarks" / name


def load_pairs(name: str, max_pairs: int | None) -> list[Pair]:
    """The pairs of one list."""
    pairs = []
    if name == "KITTI":
        root = DATA / "kitti_scans"
        rows = np.loadtxt(root / "pseudo_gt_icp_to_frame0.txt", comments="#")
        ref = read_points(root / "000000.bin")
        for row in rows[rows[:, 1] >= 2]:
            pairs.append(Pair(read_points(root / f"{int(row[1]):06d}.bin"), ref, row[2:].reshape(4, 4)))
    else:
        root = DATA / "3dmatch_mini"
        entries = load_pickle(root / "metadata" / f"{name}.pkl")
        for e in entries[:max_pairs]:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = e["rotation"], e["translation"]
            pairs.append(Pair(read_points(root / "data" / e["pcd1"]), read_points(root / "data" / e["pcd0"]), T,
                              (e["scene_name"], int(e["frag_id0"]), int(e["frag_id1"]))))
    return pairs[:max_pairs]


def our_method(weights: str | None, config: str | None, kitti: bool, **register_kwargs) -> tuple[Method | None, str]:
    """Our model as a Method (``hybridpoint.register`` with ``register_kwargs``; none: the default call), or None
    and the reason it is skipped."""
    import hybridpoint

    try:
        model = hybridpoint.load_model(weights=weights, config=config)
    except hybridpoint.HybridPointError as exc:
        return None, str(exc)

    def run(src: np.ndarray, ref: np.ndarray):
        if kitti:
            src, ref = (grid_subsample(p.astype(np.float32), np.array([len(p)]), KITTI_INPUT_VOXEL)[0].astype(np.float64)
                        for p in (src, ref))
        result = hybridpoint.register(src, ref, model, voxelize=False, **register_kwargs)
        return result.transform, result.ref_corr_points, result.src_corr_points

    return run, ""


def fpfh_methods(voxel: float, iterations: int) -> dict[str, Method]:
    """The standard Open3D global-registration pipeline, without and with point-to-plane ICP refinement."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(0)

    def prepare(points: np.ndarray):
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        fpfh = reg.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        return pcd, fpfh

    def ransac(src: np.ndarray, ref: np.ndarray, icp: bool = False):
        (src_pcd, src_f), (ref_pcd, ref_f) = prepare(src), prepare(ref)
        dist = 1.5 * voxel
        result = reg.registration_ransac_based_on_feature_matching(
            src_pcd, ref_pcd, src_f, ref_f, False, dist, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
            reg.RANSACConvergenceCriteria(iterations, 0.999))
        T = np.asarray(result.transformation).copy()
        if icp:
            # On the downsampled clouds (ref normals from above), correspondences within one voxel.
            T = np.asarray(reg.registration_icp(src_pcd, ref_pcd, voxel, T,
                                                reg.TransformationEstimationPointToPlane()).transformation).copy()
        # The candidate matches RANSAC samples from: each src point's nearest ref point in FPFH space.
        nn = cKDTree(np.asarray(ref_f.data).T).query(np.asarray(src_f.data).T)[1]
        return T, np.asarray(ref_pcd.points)[nn], np.asarray(src_pcd.points)

    return {"FPFH+RANSAC": ransac, "FPFH+RANSAC+ICP": lambda s, r: ransac(s, r, icp=True)}


def official_recall(name: str, poses: dict[tuple[str, int, int], np.ndarray]) -> tuple[float, int]:
    """RR of a 3DMatch-type list (gt.info, non-consecutive pairs, per scene then over scenes) and its pair count."""
    by_scene: dict[str, dict[tuple[int, int], np.ndarray]] = {}
    for (scene, i, j), T in poses.items():
        by_scene.setdefault(scene, {})[(i, j)] = T
    scored = evaluate_poses(gt_dir(name), by_scene, present_only=True)
    rr = scored["registration_recall"]
    return (float("nan") if rr is None else rr), scored["pairs"]


def evaluate(method: Method, pairs: list, ir_radius: float, success, name: str | None = None) -> dict[str, float]:
    """RR and RMSE recall (see the module docstring), mean RRE/RTE over ``success``-ful pairs, mean IR, FMR (NaN
    without correspondences) and seconds per pair. ``success`` is the per-pair test of SETTINGS; RR is the
    official gt.info recall when the pairs carry keys (``name`` names their list), else the share of successes."""
    ok, rre, rte, ir, secs, poses = [], [], [], [], [], {}
    for pair in pairs:
        src, ref, T_gt = pair[:3]
        t0 = time.perf_counter()
        T, ref_corr, src_corr = method(src, ref)
        secs.append(time.perf_counter() - t0)
        ok.append(bool(success(T_gt, T, src)))
        if len(pair) > 3 and pair[3] is not None:
            poses[pair[3]] = T
        if ok[-1]:
            rre.append(M.relative_rotation_error(T_gt, T))
            rte.append(M.relative_translation_error(T_gt, T))
        if ref_corr is not None:
            ir.append(M.inlier_ratio(ref_corr, src_corr, T_gt, ir_radius))
    mean = lambda x: float(np.mean(x)) if len(x) else float("nan")  # noqa: E731
    if poses and name is not None:
        rr, rr_pairs = official_recall(name, poses)
        rmse_recall = mean(ok)
    else:
        rr, rr_pairs, rmse_recall = mean(ok), len(pairs), float("nan")
    return {"RR": rr, "RR_pairs": rr_pairs, "rmse_recall": rmse_recall, "RRE": mean(rre), "RTE": mean(rte),
            "IR": mean(ir), "FMR": mean(np.asarray(ir) >= FMR_THRESHOLD) if ir else float("nan"),
            "s/pair": mean(secs), "n": len(pairs)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", default=None, help="indoor weights (default: the shipped indoor model)")
    p.add_argument("--config", default=None, help="indoor config: preset name or config.json")
    p.add_argument("--kitti-weights", default=None, help="outdoor weights (default: the shipped outdoor model)")
    p.add_argument("--kitti-config", default=None, help="outdoor config: preset name or config.json")
    p.add_argument("--lists", nargs="+", default=["3DMatch", "3DLoMatch", "KITTI"], choices=list(SETTINGS))
    p.add_argument("--max-pairs", type=int, default=None)
    p.add_argument("--ransac-iterations", type=int, default=100000)
    args = p.parse_args()

    try:
        import open3d  # noqa: F401
        have_o3d = True
    except ImportError:
        have_o3d = False
        print("note: Open3D is missing, FPFH baselines skipped: pip install open3d-cpu (plus apt-get install libusb-1.0-0)")
    models: dict[bool, Method | None] = {}
    rows = []
    for name in args.lists:
        voxel, ir_radius, success = SETTINGS[name]
        kitti = name == "KITTI"
        pairs = load_pairs(name, args.max_pairs)
        if kitti not in models:
            w, c = (args.kitti_weights, args.kitti_config) if kitti else (args.weights, args.config)
            if w is None and c is None:
                c = "outdoor" if kitti else "indoor"  # the shipped model for the list
            models[kitti], why = our_method(w, c, kitti)
            if models[kitti] is None:
                print(f"note: our model skipped for {'KITTI' if kitti else '3DMatch/3DLoMatch'}: {why}")
        methods = {"ours": models[kitti]} if models[kitti] is not None else {}
        if have_o3d:
            methods.update(fpfh_methods(voxel, args.ransac_iterations))
        for label, method in methods.items():
            rows.append((name, label, evaluate(method, pairs, ir_radius, success, name)))
            print(f"  done {name} {label}", flush=True)

    print("\n" + format_rows(rows))


COLUMNS = ["n", "RR", "RR pairs", "RMSE recall", "RRE", "RTE", "IR", "FMR", "s/pair"]


def format_rows(rows: list[tuple[str, str, dict]]) -> str:
    """The comparison table (fixed-width text) and its legend."""
    width = {c: max(9, len(c) + 2) for c in COLUMNS}
    lines = [f"{'list':<10}{'method':<17}" + "".join(f"{c:>{width[c]}}" for c in COLUMNS)]
    for name, label, r in rows:
        def fmt(key: str, column: str, scale: float, spec: str, unit: str) -> str:
            v, w = r[key], width[column]
            return f"{'-':>{w}}" if np.isnan(v) else f"{scale * v:>{w - len(unit)}{spec}}{unit}"

        cells = [f"{r['n']:>{width['n']}d}", fmt("RR", "RR", 100, ".1f", "%"),
                 f"{r['RR_pairs']:>{width['RR pairs']}d}", fmt("rmse_recall", "RMSE recall", 100, ".1f", "%"),
                 fmt("RRE", "RRE", 1, ".2f", "°"), fmt("RTE", "RTE", 1, ".3f", "m"), fmt("IR", "IR", 100, ".1f", "%"),
                 fmt("FMR", "FMR", 100, ".1f", "%"), f"{r['s/pair']:>{width['s/pair']}.2f}"]
        lines.append(f"{name:<10}{label:<17}" + "".join(cells))
    lines.append("RR: official criterion (3DMatch/3DLoMatch: gt.info on the non-consecutive pairs, per scene; KITTI: "
                 "RRE < 5° and RTE < 2 m). RMSE recall: share of all pairs with RMSE < 0.2 m. RRE/RTE: mean over "
                 "the RMSE-recall successes (KITTI: RR successes); IR at 0.1 m (KITTI 1.0 m), FMR: IR ≥ 5 %; FPFH "
                 "IR/FMR: the NN feature matches RANSAC samples from (same for +ICP); KITTI GT is ICP pseudo GT.")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
