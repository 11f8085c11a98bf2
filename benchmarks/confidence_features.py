"""Calibration data for the success flag (issue #12): candidate features of synthetic positives and negatives.

Jobs, in a fixed order per kind (indoor, outdoor):

* ``positive``: held-out synthetic pairs (``training.shipped.held_out_pairs``, never trained on; not the
  training cache) with the source turned about its centroid by each ``--angles`` value (random axis per pair,
  about the vertical outdoors, as ``bench_rotation.py``); correct = RMSE over src < 0.2 m indoor, RRE < 5° and
  RTE < 2 m outdoor;
* ``negative``: the pairs of ``data.synthetic.negatives`` that cannot be registered (always wrong).

Each job runs ``hybridpoint.register(src, ref, **register_kwargs)`` and appends one JSON line: the job
(``key``, kind, sample, name, index, angle), whether the estimate is correct (with RRE / RTE / RMSE on
positives), and every candidate feature on the result: fitness, inlier_rmse, num_corr (``len(corr_scores)``),
num_inliers (``inlier_mask.sum()``), inlier_share, inlier_spread (normalised covariance eigenvalues of the inlier
src points: degenerate support shows as ~0 ones), mean / median corr score, num_node_corr, nodes and salient
nodes, the share of src points within the model's acceptance radius of ref under the estimate
(point_fitness, point_rmse), seconds, ``success`` / ``confidence`` / ``failure_reason`` (when the result has
them) and the entries of ``result.diagnostics`` (small arrays as lists, larger ones summarised).

With ``--wrong-rotations`` each positive also gives ``wrong-rotation`` lines: the transform-dependent features
(fitness, inlier_rmse, num_inliers, inlier_share, inlier_spread, point_fitness, point_rmse) of the same
correspondences under a deliberately wrong estimate, the ground truth turned by that many degrees about the src centroid (random
axis; about the vertical outdoors). They cover "confident-looking wrong rotation" for the criterion; the
result's own confidence does not exist for them (null).

Chunks and resuming: ``--start`` / ``--count`` select a slice of the job list (``--list`` prints it); jobs whose
key (with the same register kwargs) is already in ``--out`` are skipped, so rerunning a chunk appends only what
is missing. Lines are appended one ``write`` each, so several chunks may share one file.

Usage: python benchmarks/confidence_features.py --out features.jsonl [--kinds indoor outdoor] [--positives 20]
           [--angles 0 45 90 135 180] [--negatives-per-case 3] [--wrong-rotations 30 90 180]
           [--start 0 --count 50] [--register-kwargs '{"rotation_search": false}'] [--seed 0] [--list]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_rotation import (  # noqa: E402
    REPO,
    Recorder,
    axis_angle,
    check_out,
    errors,
    fail,
    pair_axis,
    parse_register_kwargs,
    result_fields,
    run_ours,
    turn_source,
)

KINDS = ("indoor", "outdoor")
SUCCESS = {"indoor": lambda e: e["rmse"] < 0.2, "outdoor": lambda e: e["rre"] < 5.0 and e["rte"] < 2.0}
LIST_NAME = {"indoor": "synthetic-indoor", "outdoor": "synthetic-outdoor"}  # bench_rotation's axes per pair
MAX_LIST = 64  # diagnostics arrays up to this size are kept whole


def job_list(kinds: list[str], positives: int, angles: list[float], negatives_per_case: int) -> list[dict[str, Any]]:
    """The jobs in their fixed order: dicts with ``key``, ``kind``, ``sample`` and ``index`` / ``angle``."""
    from hybridpoint.data.synthetic.negatives import INDOOR_CASES, OUTDOOR_CASES

    jobs = []
    for kind in kinds:
        for i in range(positives):
            for a in angles:
                jobs.append({"key": f"{kind}/positive/{i}/{a:g}", "kind": kind, "sample": "positive", "index": i,
                             "angle": a})
        cases = INDOOR_CASES if kind == "indoor" else OUTDOOR_CASES
        for i in range(negatives_per_case * len(cases)):
            jobs.append({"key": f"{kind}/negative/{i}", "kind": kind, "sample": "negative", "index": i, "angle": 0.0})
    return jobs


def done_keys(path: Path | None, kwargs: dict[str, Any]) -> set[str]:
    """Keys of the jobs already in ``path`` for these register kwargs (unreadable lines are ignored)."""
    if path is None or not path.exists():
        return set()
    keys = set()
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict) and rec.get("register_kwargs") == kwargs and rec.get("sample") != "wrong-rotation":
                keys.add(rec.get("key"))
    return keys


def point_features(src: np.ndarray, ref_tree: cKDTree, T: np.ndarray, radius: float) -> dict[str, float]:
    """Share of src points (N, 3) within ``radius`` of ref under ``T`` (4, 4), and their RMSE."""
    d, _ = ref_tree.query(src @ T[:3, :3].T + T[:3, 3], distance_upper_bound=radius)
    hit = np.isfinite(d)
    return {"point_fitness": float(hit.mean()) if len(d) else 0.0,
            "point_rmse": float(np.sqrt(np.mean(d[hit] ** 2))) if hit.any() else 0.0}


def spread(points: np.ndarray) -> list[float] | None:
    """Eigenvalues (descending) of the (K, 3) points' covariance over their sum: ~(1, 0, 0) on a line,
    ~(a, 1 - a, 0) on a plane (degenerate support); None under 3 points."""
    if len(points) < 3:
        return None
    eig = np.linalg.eigvalsh(np.cov(points.T))[::-1].clip(min=0.0)
    return (eig / max(eig.sum(), 1e-12)).tolist()


def corr_features(result: Any, T: np.ndarray, radius: float) -> dict[str, Any]:
    """The result's correspondences judged under ``T`` (4, 4): as ``result.fitness`` / ``inlier_rmse`` /
    ``inlier_mask`` are under its own transform."""
    n = 0 if result is None else len(result.corr_scores)
    if n == 0:
        return {"fitness": 0.0, "inlier_rmse": 0.0, "num_inliers": 0, "inlier_share": 0.0, "inlier_spread": None}
    res = np.linalg.norm(result.ref_corr_points - (result.src_corr_points @ T[:3, :3].T + T[:3, 3]), axis=1)
    inl = res < radius
    return {"fitness": float(inl.mean()), "inlier_rmse": float(np.sqrt(np.mean(res[inl] ** 2))) if inl.any() else 0.0,
            "num_inliers": int(inl.sum()), "inlier_share": float(inl.mean()),
            "inlier_spread": spread(result.src_corr_points[inl])}


def result_features(result: Any) -> dict[str, Any]:
    """Transform-independent and reported features of a result (None: register raised)."""
    if result is None:
        return {"num_corr": 0}
    scores = np.asarray(result.corr_scores, np.float64)
    mask = np.asarray(getattr(result, "inlier_mask", np.zeros(0, bool)), bool)
    n = len(scores)
    feats = {
        "fitness": float(result.fitness), "inlier_rmse": float(result.inlier_rmse), "num_corr": n,
        "num_inliers": int(mask.sum()), "inlier_share": float(mask.sum() / n) if n else 0.0,
        "inlier_spread": spread(np.asarray(result.src_corr_points)[mask]) if len(mask) == n else None,
        "mean_corr_score": float(scores.mean()) if n else 0.0,
        "median_corr_score": float(np.median(scores)) if n else 0.0,
        "num_node_corr": int(len(result.node_corr)),
        "num_nodes": [int(len(result.ref_nodes)), int(len(result.src_nodes))],
        "num_salient": [int(v) for v in result.num_salient],
        "timings": {k: float(v) for k, v in getattr(result, "timings", {}).items()},
    }
    diag = getattr(result, "diagnostics", None)
    if isinstance(diag, dict):
        feats["diagnostics"] = {str(k): _plain(v) for k, v in diag.items()}
    return feats


def _plain(x: Any) -> Any:
    """A JSON-friendly copy: NumPy scalars as Python numbers, small arrays as lists, large ones summarised."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        if x.size <= MAX_LIST:
            return x.tolist()
        flat = x.astype(np.float64).ravel()
        return {"shape": list(x.shape), "mean": float(flat.mean()), "min": float(flat.min()), "max": float(flat.max())}
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x] if len(x) <= MAX_LIST else {"len": len(x)}
    if isinstance(x, (bool, int, float, str)) or x is None:
        return x
    return str(x)


def acceptance_radius(kind: str) -> float:
    """The shipped ``kind`` model's acceptance radius (the radius ``result.fitness`` uses)."""
    from hybridpoint.api import shipped_model

    return float(shipped_model(kind).cfg.fine.acceptance_radius)


class Pairs:
    """The held-out pairs and negatives, each made (or read from the cache) only when a job needs it."""

    def __init__(self, positives: int, cache: Path, seed: int) -> None:
        self.positives, self.cache, self.seed = positives, cache, seed

    def positive(self, kind: str, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(src, ref, T_gt) float64 of held-out pair ``index``."""
        from hybridpoint.training.shipped import held_out_pairs

        item = held_out_pairs(kind, self.positives, cache_root=self.cache)[index]
        return (item["src_points"].astype(np.float64), item["ref_points"].astype(np.float64),
                np.asarray(item["transform"], np.float64))

    def negative(self, kind: str, index: int) -> dict[str, Any]:
        from hybridpoint.data.synthetic.negatives import negative_pair

        return negative_pair(kind, index, self.seed)


def run_job(job: dict[str, Any], pairs: Pairs, kwargs: dict[str, Any], wrong: list[float], seed: int,
            rec: Recorder) -> str:
    """Run one job, record its line(s); returns a one-line progress note."""
    kind = job["kind"]
    T_gt = None
    if job["sample"] == "positive":
        src, ref, T0 = pairs.positive(kind, job["index"])
        axis = pair_axis(seed, LIST_NAME[kind], job["index"])
        src, T_gt = turn_source(src, T0, axis, job["angle"])
        name = f"{kind}-{job['index']:03d}"
    else:
        pair = pairs.negative(kind, job["index"])
        src, ref, name = pair["src_points"], pair["ref_points"], pair["name"]
    result, error, secs = run_ours(src, ref, kwargs)
    T = result.transform if result is not None else np.eye(4)
    radius = acceptance_radius(kind)
    tree = cKDTree(ref)
    line = {**job, "name": name, "seconds": secs, "error": error or None, "acceptance_radius": radius,
            **result_fields(result), **result_features(result), **point_features(src, tree, T, radius)}
    if T_gt is not None:
        e = errors(T_gt, T, src)
        line.update(e, correct=bool(result is not None and SUCCESS[kind](e)))
    else:
        line.update(correct=False, rre=None, rte=None, rmse=None)
    rec.add(line)
    note = f"{job['key']}: {'correct' if line['correct'] else 'wrong'}, flag {line['flag']}, {secs:.1f}s"
    if T_gt is None:
        return note
    rng = np.random.default_rng([seed, 7, job["index"], int(round(job["angle"] * 10))])
    c = src.mean(axis=0)
    shared = {k: v for k, v in result_features(result).items() if k not in ("fitness", "inlier_rmse", "num_inliers",
                                                                             "inlier_share", "inlier_spread",
                                                                             "timings")}
    for deg in wrong:
        axis = np.array([0.0, 0.0, 1.0]) if kind == "outdoor" else rng.normal(size=3)
        D = np.eye(4)
        D[:3, :3] = axis_angle(axis / np.linalg.norm(axis), deg)
        D[:3, 3] = c - D[:3, :3] @ c
        T_w = T_gt @ D  # first turn src by deg about its centroid, then the ground truth: wrong by deg
        rec.add({**job, "key": f"{job['key']}/wrong/{deg:g}", "sample": "wrong-rotation", "name": name,
                 "wrong_degrees": deg, "correct": False, "acceptance_radius": radius, "confidence": None, **shared,
                 **corr_features(result, T_w, radius), **point_features(src, tree, T_w, radius),
                 **errors(T_gt, T_w, src)})
    return note


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=None, help="append one JSON line per run here (required unless --list)")
    p.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    p.add_argument("--positives", type=int, default=20, help="held-out pairs per kind (20)")
    p.add_argument("--angles", nargs="+", type=float, default=[0.0, 45.0, 90.0, 135.0, 180.0])
    p.add_argument("--negatives-per-case", type=int, default=3, help="negative pairs per case and kind (3)")
    p.add_argument("--wrong-rotations", nargs="*", type=float, default=[30.0, 90.0, 180.0],
                   help="degrees of the deliberately wrong estimates per positive (none: skip)")
    p.add_argument("--start", type=int, default=0, help="first job of the chunk")
    p.add_argument("--count", type=int, default=None, help="jobs in the chunk (default: all from --start)")
    p.add_argument("--cache", default=str(REPO / "runs" / "cache"), help="synthetic pair cache (runs/cache)")
    p.add_argument("--register-kwargs", default="{}", help="JSON object of extra hybridpoint.register keywords")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--list", action="store_true", help="print the job list and exit")
    args = p.parse_args(argv)
    for flag, value, low in (("--positives", args.positives, 0), ("--negatives-per-case", args.negatives_per_case, 0),
                             ("--start", args.start, 0), ("--count", args.count, 1)):
        if value is not None and value < low:
            fail(f"{flag} must be >= {low}, got {value}")
    if any(not 0.0 <= a <= 180.0 for a in args.angles + args.wrong_rotations):
        fail("--angles and --wrong-rotations must lie in [0, 180] degrees")
    jobs = job_list(args.kinds, args.positives, args.angles, args.negatives_per_case)
    chunk = jobs[args.start: None if args.count is None else args.start + args.count]
    if args.list:
        for j, job in enumerate(chunk, start=args.start):
            print(j, job["key"])
        return
    if args.out is None:
        fail("--out is required (the JSON-lines file to append to)")
    kwargs = parse_register_kwargs(args.register_kwargs)
    out = check_out(args.out)
    done = done_keys(out, kwargs)
    todo = [job for job in chunk if job["key"] not in done]
    print(f"{len(chunk)} jobs in the chunk ({len(jobs)} in all), {len(chunk) - len(todo)} already in {out}", flush=True)

    from hybridpoint.errors import ConfigError

    pairs = Pairs(args.positives, Path(args.cache), args.seed)
    rec = Recorder(out, {"run": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "register_kwargs": kwargs,
                         "seed": args.seed})
    try:
        for job in todo:
            print("  " + run_job(job, pairs, kwargs, args.wrong_rotations, args.seed, rec), flush=True)
    except ConfigError as exc:
        fail(f"hybridpoint.register rejected --register-kwargs {json.dumps(kwargs)}: {exc}")
    finally:
        rec.close()
    print(f"appended {len(rec.records)} lines to {out}")


if __name__ == "__main__":
    main()
