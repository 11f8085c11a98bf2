"""Calibrate the success criterion (``hybridpoint.registration.confidence``) on synthetic data only.

Every pass of a full rotation search (``rotation_search="on"``) on held-out synthetic pairs, turned by known
rotations, is one labelled estimate: correct or not against the ground truth. Synthetic negatives (planes,
lines, spheres, non-overlapping halves, unrelated scenes; every estimate wrong) add the cases that must never
pass. ``collect`` writes one JSON line per estimate; ``fit`` prints how the shipped criterion
(``confidence.confidence_from_features``, the single-pass scale) separates them at 0.5 (a first pass) and at
``confidence.SEARCH_BAR`` (a search pass), how each feature separates them, and a monotone logistic fit for
comparison.

    python benchmarks/calibrate_confidence.py collect --kind indoor --pairs 6 --out runs/calib/indoor.jsonl
    python benchmarks/calibrate_confidence.py fit runs/calib/indoor.jsonl runs/calib/outdoor.jsonl

``--overlap 0.1 0.3 --pair-seed 9300`` draws 3DLoMatch-like indoor pairs instead of the held-out set (0.3-1.0).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

import hybridpoint
from hybridpoint.data.synthetic import SyntheticPairDataset
from hybridpoint.registration.confidence import SEARCH_BAR, confidence_from_features
from hybridpoint.registration.metrics import isotropic_transform_error, rmse_src
from hybridpoint.registration.rotation_search import rotation_about
from hybridpoint.training.shipped import held_out_pairs

FEATURES = ("inlier_ratio", "log_inliers", "log_cells", "overlap", "constraint")


def correct(kind: str, src: np.ndarray, T_gt: np.ndarray, T: np.ndarray) -> bool:
    if kind == "outdoor":
        rre, rte = isotropic_transform_error(T_gt, T)
        return bool(rre < 5.0 and rte < 2.0)
    return rmse_src(src, T_gt, T) < 0.2


def turn(kind: str, angle: float, rng: np.random.Generator) -> np.ndarray:
    if kind == "outdoor":
        return Rotation.from_euler("z", angle * rng.choice([-1, 1]), degrees=True).as_matrix()
    axis = rng.normal(size=3)
    return Rotation.from_rotvec(np.deg2rad(angle) * axis / np.linalg.norm(axis)).as_matrix()


def collect(args: argparse.Namespace) -> None:
    model = hybridpoint.load_model(weights=args.weights, config=None if args.weights else args.kind)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = set()
    if out.exists():
        done = {(r["case"], r["angle"]) for r in map(json.loads, out.read_text().splitlines()) if r}
    cases = []
    if args.overlap is None:
        pairs = held_out_pairs(args.kind, args.pairs, cache_root=args.cache)
    else:
        lo, hi = args.overlap
        pairs = SyntheticPairDataset("indoor", args.pairs, seed=args.pair_seed, overlap_range=(lo, hi),
                                     cache_dir=Path(args.cache) / f"indoor_overlap_{lo}_{hi}_{args.pair_seed}")
    for i in range(args.pairs):
        cases += [(f"pair{i}", a, i) for a in args.angles]
    if args.negatives:
        from hybridpoint.data.synthetic.negatives import negative_pairs

        negatives = list(negative_pairs(args.kind, args.negatives, seed=args.seed))
        cases += [(f"neg-{n['name']}-{j}", 0.0, n) for j, n in enumerate(negatives)]
    with out.open("a") as f:
        for case, angle, item in cases:
            if (case, angle) in done:
                continue
            rng = np.random.default_rng([args.seed, len(case), int(angle)])
            if isinstance(item, int):
                pair = pairs[item]
                ref, src, T_gt = pair["ref_points"], pair["src_points"], np.asarray(pair["transform"], float)
            else:
                ref, src, T_gt = item["ref_points"], item["src_points"], None
            src = np.asarray(src, dtype=np.float64)
            M = rotation_about(turn(args.kind, angle, rng), src.mean(axis=0))
            turned = src @ M[:3, :3].T + M[:3, 3]
            t0 = time.perf_counter()
            result = hybridpoint.register(turned, ref, model, rotation_search="on")
            seconds = time.perf_counter() - t0
            for entry in result.search_log:
                T = np.asarray(entry["transform"]) @ M  # the estimate for the unturned source
                ok = False if T_gt is None else correct(args.kind, src, T_gt, T)
                row = {k: entry[k] for k in ("role", "angle", "confidence", "inlier_ratio", "num_inliers",
                                              "inlier_cells", "overlap", "constraint")}
                row.update(kind=args.kind, case=case, turn=angle, hypothesis_angle=row.pop("angle"), correct=ok,
                           negative=T_gt is None, transform=np.round(T, 6).tolist(),
                           rmse=None if T_gt is None else float(rmse_src(src, T_gt, T)))
                row["angle"] = angle
                f.write(json.dumps(row) + "\n")
            f.flush()
            print(f"{case} turned {angle:.0f}°: {len(result.search_log)} passes in {seconds:.1f} s, "
                  f"{sum(1 for e in result.search_log)} logged", flush=True)


def design(rows: list[dict]) -> np.ndarray:
    return np.array([[r["inlier_ratio"], np.log1p(r["num_inliers"]), np.log1p(r["inlier_cells"]), r["overlap"],
                      r["constraint"]] for r in rows])


def fit(args: argparse.Namespace) -> None:
    rows = [json.loads(line) for p in args.files for line in Path(p).read_text().splitlines() if line.strip()]
    X, y = design(rows), np.array([r["correct"] for r in rows], dtype=float)
    neg = np.array([r["negative"] for r in rows])
    print(f"{len(rows)} estimates: {int(y.sum())} correct, {int((1 - y).sum())} wrong "
          f"({int(neg.sum())} from negative pairs)")
    shipped = np.array([confidence_from_features(r) for r in rows])
    for name, bar in (("first pass", 0.5), ("search pass", SEARCH_BAR)):
        print(f"shipped criterion >= {bar} ({name}): correct flagged {int(((shipped >= bar) & (y > 0)).sum())}/"
              f"{int(y.sum())}, wrong flagged {int(((shipped >= bar) & (y == 0)).sum())}, max wrong "
              f"{shipped[y == 0].max() if (y == 0).any() else 0.0:.3f}")
    mu, sd = X.mean(0), X.std(0) + 1e-12
    Z = (X - mu) / sd
    weight = np.where(y > 0, 1.0, args.negative_weight)

    def loss(w: np.ndarray) -> float:
        z = Z @ w[1:] + w[0]
        return float(np.sum(weight * (np.logaddexp(0, z) - y * z)) + args.l2 * np.sum(w[1:] ** 2))

    # Monotone by construction: more agreement, overlap or constraint never lowers the confidence.
    bounds = [(None, None)] + [(0.0, None)] * Z.shape[1]
    w = minimize(loss, np.zeros(Z.shape[1] + 1), method="L-BFGS-B", bounds=bounds).x
    weights = w[1:] / sd
    bias = w[0] - float(np.sum(w[1:] * mu / sd))
    z = X @ weights + bias
    conf = 1 / (1 + np.exp(-z))
    wrong_max = float(conf[y == 0].max()) if (y == 0).any() else 0.0
    print("max confidence of a wrong estimate:", round(wrong_max, 4))
    for thr in (0.5, 0.7, 0.9, wrong_max):
        tp = int(((conf >= thr) & (y > 0)).sum())
        fp = int(((conf >= thr) & (y == 0)).sum())
        print(f"threshold {thr:.3f}: correct flagged {tp}/{int(y.sum())}, wrong flagged {fp}")
    for name, col in zip(FEATURES, X.T):
        print(f"{name:>13}: correct min {col[y > 0].min():.4f} p5 {np.percentile(col[y > 0], 5):.4f} | "
              f"wrong max {col[y == 0].max():.4f} p99 {np.percentile(col[y == 0], 99):.4f}")
    print(json.dumps({"bias": round(bias, 4), "weights": dict(zip(FEATURES, np.round(weights, 4).tolist()))}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--kind", choices=["indoor", "outdoor"], required=True)
    c.add_argument("--weights", default=None, help="default: the shipped model of --kind")
    c.add_argument("--pairs", type=int, default=6)
    c.add_argument("--overlap", type=float, nargs=2, metavar=("LO", "HI"), default=None,
                   help="indoor pairs of this overlap instead of the held-out set (e.g. 0.1 0.3: 3DLoMatch-like)")
    c.add_argument("--pair-seed", type=int, default=9300, help="seed of the --overlap pairs (not a training seed)")
    c.add_argument("--angles", type=float, nargs="+", default=[0.0, 120.0])
    c.add_argument("--negatives", type=int, default=6, help="synthetic negative pairs (0: none)")
    c.add_argument("--seed", type=int, default=5)
    c.add_argument("--cache", default="runs/cache")
    c.add_argument("--out", required=True)
    f = sub.add_parser("fit")
    f.add_argument("files", nargs="+")
    f.add_argument("--negative-weight", type=float, default=3.0)
    f.add_argument("--l2", type=float, default=0.1, help="ridge penalty on the standardised weights")
    args = p.parse_args()
    if args.command == "collect" and args.overlap is not None and args.kind != "indoor":
        p.error("--overlap applies to indoor pairs (outdoor pairs are set by their distance)")
    collect(args) if args.command == "collect" else fit(args)


if __name__ == "__main__":
    main()
