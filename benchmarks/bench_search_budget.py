"""How the rotation search's pass budget trades answers for time: run the default call once with a large budget,
log every pass, then replay the search's choice for smaller budgets.

A search's k-th pass does not depend on the budget (the budget only stops the plan), so the answer, flag and time
with a budget N are those of the first N passes of the logged run, through the same choice of the most confident
pass and the same rival cap (``search.against_rivals``). The replay is checked against the logged run itself.

Lists: ``synthetic-indoor`` (held-out rooms, seed 9000, 30-100 % overlap), ``synthetic-lo`` (held-out rooms of
10-30 % overlap, seed 9300, never trained on), ``negatives`` (the indoor synthetic negatives), and, to evaluate
only, ``3DMatch`` / ``3DLoMatch``. Choose budgets on the synthetic lists.

Usage: python benchmarks/bench_search_budget.py --lists synthetic-indoor negatives [--budget 48]
       [--budgets 8 16 24 32 48] [--angles 0 45 90 135 180] [--pairs 10] [--log runs/search_budget.jsonl]
       python benchmarks/bench_search_budget.py --replay runs/search_budget.jsonl   # the table again
Cells: right / right and flagged / wrong and flagged, then the mean seconds to the budget's last pass.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_rotation as B  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LISTS = ("synthetic-indoor", "synthetic-lo", "negatives", "3DMatch", "3DLoMatch")
LOW_OVERLAP_SEED, LOW_OVERLAP = 9300, (0.1, 0.3)


def cases(name: str, angles: list[float], pairs: int, cache: Path):
    """(meta, src, ref, T_gt or None) of one list."""
    if name == "negatives":
        from hybridpoint.data.synthetic.negatives import INDOOR_CASES, negative_pairs

        for i, pair in enumerate(negative_pairs("indoor", 2 * len(INDOOR_CASES), 0)):
            yield {"list": name, "index": i, "angle": None, "name": pair["name"]}, pair["src_points"], \
                pair["ref_points"], None
        return
    if name == "synthetic-lo":
        from hybridpoint.data.synthetic.dataset import SyntheticPairDataset
        from hybridpoint.training.shipped import generator_config

        ds = SyntheticPairDataset("indoor", pairs, seed=LOW_OVERLAP_SEED, overlap_range=LOW_OVERLAP,
                                  cache_dir=cache / "indoor_lo", config=generator_config("indoor"))
        for i in range(len(ds)):
            item = ds[i]
            src, ref = item["src_points"].astype(np.float64), item["ref_points"].astype(np.float64)
            axis = B.pair_axis(0, "synthetic-indoor", i + 100)
            for angle in angles:
                turned, T = B.turn_source(src, np.asarray(item["transform"], np.float64), axis, angle)
                yield {"list": name, "index": i, "angle": angle}, turned, ref, T
        return
    for c in B.cases(name, angles, None, pairs, cache, 0):
        yield {"list": name, "index": c.index, "angle": c.angle}, c.src, c.ref, c.T_gt


def run(args) -> list[dict]:
    """Every case through ``hybridpoint.register`` with the larger budget; one record per case, appended to the
    log as it completes."""
    import hybridpoint
    from hybridpoint import api, search
    from hybridpoint.registration import rotation_search as rs
    from hybridpoint.registration.confidence import confidence_from_features

    rs.PLANE_MAX_PASSES = args.budget
    rs.MAX_PASSES = max(rs.MAX_PASSES, args.budget)
    logged = search.log_entry

    def log_entry(R, estimate, verdict, role):  # what the replay needs, in the model frame
        entry = logged(R, estimate, verdict, role)
        centroid = estimate.src_corr.mean(axis=0) if len(estimate.src_corr) else np.zeros(3)
        return {**entry, "raw": confidence_from_features(verdict.features) if verdict.features else 0.0,
                "model_transform": estimate.transform.tolist(), "centroid": centroid.tolist(),
                "clock": time.perf_counter()}

    search.log_entry = log_entry
    success = {**B.SUCCESS, "synthetic-lo": B._rmse_ok}
    records = []
    with open(args.log, "a") as log:
        for name in args.lists:
            for meta, src, ref, T_gt in cases(name, args.angles, args.pairs, Path(args.cache)):
                t0 = time.perf_counter()
                result = hybridpoint.register(src, ref)
                seconds = time.perf_counter() - t0
                radius = float(api.shipped_model(api.choose_model(src, ref)).cfg.fine.acceptance_radius)
                passes = [{"confidence": e["confidence"], "success": e["success"], "raw": e["raw"],
                           "model_transform": e["model_transform"], "centroid": e["centroid"],
                           "seconds": e["clock"] - t0, "features": {k: e[k] for k in FEATURES if k in e},
                           "correct": T_gt is not None and bool(success[name](T_gt, np.asarray(e["transform"]), src))}
                          for e in result.search_log]
                rec = {**meta, "seconds": seconds, "flag": bool(result.success),
                       "confidence": float(result.confidence), "acceptance_radius": radius, "passes": passes}
                log.write(json.dumps(rec) + "\n")
                log.flush()
                records.append(rec)
                print(f"{meta} {seconds:.1f} s, {len(passes)} passes, flagged {result.success}", file=sys.stderr,
                      flush=True)
    return records


FEATURES = ("inlier_ratio", "num_inliers", "inlier_cells", "overlap", "constraint")


def replay(passes: list[dict], budget: int, radius: float):
    """(index of the chosen pass, its Assessment) when the search stops after ``budget`` passes."""
    from hybridpoint.search import against_rivals
    from hybridpoint.registration.confidence import Assessment

    kept = passes[:budget]
    best = 0
    for i in range(1, len(kept)):
        if kept[i]["confidence"] > kept[best]["confidence"]:
            best = i
    b = kept[best]
    verdict = Assessment(b["confidence"], b["success"], "" if b["success"] else "not a success", b["features"])
    if len(passes) == 1:  # no search: the first pass's verdict as it is
        return best, verdict
    estimates = [_Logged(p) for p in kept]
    candidates = [(e, None, p["raw"]) for e, p in zip(estimates, kept)]
    return best, against_rivals(estimates[best], verdict, b["raw"], candidates, radius)


class _Logged:
    """A logged pass as ``against_rivals`` reads an estimate: its transform and correspondences' centroid."""

    def __init__(self, entry: dict):
        self.transform = np.asarray(entry["model_transform"])
        self.src_corr = np.asarray(entry["centroid"])[None]


def table(records: list[dict], budgets: list[int]) -> None:
    mismatched = sum(1 for r in records
                     if (v := replay(r["passes"], len(r["passes"]), r["acceptance_radius"])[1]).success != r["flag"]
                     or abs(v.confidence - r["confidence"]) > 1e-9)
    print(f"{len(records)} cases; the replay of the full log differs from the run on {mismatched}")
    groups: dict = {}
    for r in records:
        groups.setdefault((r["list"], r["angle"]), []).append(r)
    print(f"{'list':17s} {'angle':>5s}" + "".join(f"{'N=' + str(n):>19s}" for n in budgets))
    totals = {n: np.zeros(4) for n in budgets}
    for key in sorted(groups, key=lambda k: (LISTS.index(k[0]), k[1] or 0.0)):
        row = []
        for n in budgets:
            cell = np.zeros(4)
            for r in groups[key]:
                i, verdict = replay(r["passes"], n, r["acceptance_radius"])
                right = r["passes"][i]["correct"]
                cell += (right, right and verdict.success, verdict.success and not right,
                         r["passes"][min(n, len(r["passes"])) - 1]["seconds"])
            totals[n] += cell
            row.append(f"{int(cell[0]):3d}/{int(cell[1]):3d}/{int(cell[2])}w {cell[3] / len(groups[key]):5.1f}s")
        angle = "-" if key[1] is None else f"{key[1]:.0f}°"
        print(f"{key[0]:17s} {angle:>5s}" + "".join(f"{c:>19s}" for c in row))
    print(f"{'all':23s}" + "".join(f"{int(t[0]):3d}/{int(t[1]):3d}/{int(t[2])}w {t[3] / len(records):5.1f}s".rjust(19)
                                   for t in totals.values()))
    print("cells: right / right and flagged / wrong and flagged, mean seconds to the budget's last pass")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lists", nargs="*", default=["synthetic-indoor", "negatives"], choices=LISTS)
    p.add_argument("--angles", nargs="*", type=float, default=[0, 45, 90, 135, 180])
    p.add_argument("--pairs", type=int, default=10, help="synthetic pairs per list (10)")
    p.add_argument("--budget", type=int, default=48, help="passes the logged run may take (48)")
    p.add_argument("--budgets", nargs="*", type=int, default=[8, 16, 24, 32, 48], help="budgets to replay")
    p.add_argument("--log", default=str(REPO / "runs" / "search_budget.jsonl"), help="per-case log (appended)")
    p.add_argument("--replay", nargs="*", help="only print the table of these logs")
    p.add_argument("--cache", default=str(REPO / "runs" / "cache"), help="synthetic pair cache")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = p.parse_args()
    if args.replay:
        records = [json.loads(line) for path in args.replay for line in open(path) if line.strip()]
    else:
        if args.threads:
            import torch

            torch.set_num_threads(args.threads)
        Path(args.log).parent.mkdir(parents=True, exist_ok=True)
        records = run(args)
    table(records, args.budgets)


if __name__ == "__main__":
    main()
