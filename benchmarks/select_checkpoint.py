"""Choose among a training run's checkpoints on synthetic pairs only: each one registers the same held-out pairs
turned by known rotations, in one pass (``--mode off``, the model alone) or with the default search (``auto``).

The pairs come from a selection seed of their own (indoor 9600, overlap 0.3-1.0; outdoor 9500), never trained
on and apart from the benchmarks' sets; indoors the source turns about a random axis per pair, outdoors about
the vertical (up or down at random). Per checkpoint and angle it prints how many were right (indoor RMSE
< 0.2 m, outdoor RRE < 5° and RTE < 2 m), how many of those were flagged successful, how many wrong ones were
flagged, the median confidence, passes per pair and seconds per pair.

Usage: python benchmarks/select_checkpoint.py --kind indoor shipped runs/indoor-180/snapshots/*.safetensors
       [--mode off|auto] [--pairs 8] [--angles 0 45 90 135 180] [--log runs/select_indoor.jsonl]
       [--overlap 0.1 0.3 --pair-seed 9900]
``shipped`` stands for the model inside the package. ``--negatives K`` also registers K synthetic negative pairs per
negative case of the kind (``data.synthetic.negatives``, seed ``--negative-seed``, 1 by default, apart from the
benchmark's 0) with the same mode and counts how many each checkpoint flags successful (should be none). With ``--log``, one JSON line per case (appended; cases
already there are not run again; each line names its pair set, so sets may share a log; the last line then ranks
every case of the log in hindsight: how many right answers score above every wrong one). ``--overlap LO HI``
(indoor) draws pairs of that overlap instead, of ``--pair-seed`` (default the selection seed): e.g. 0.3-0.6 for
3DMatch-like and 0.1-0.3 for 3DLoMatch-like pairs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_rotation import SUCCESS, turn_source  # noqa: E402

SELECTION_SEED = {"indoor": 9600, "outdoor": 9500}
PRESET = {"indoor": "indoor-small", "outdoor": "outdoor-small"}


def pair_set(kind: str, overlap: tuple[float, float] | None = None, seed: int | None = None
             ) -> tuple[int, tuple[float, float] | None, str]:
    """(seed, overlap range or None, name) of a selection set: by default the selection seed at the held-out
    overlap (indoor 0.3-1.0); the name tags log lines and cache folders."""
    from hybridpoint.training.shipped import HELD_OUT_OVERLAP

    seed = SELECTION_SEED[kind] if seed is None else seed
    if kind == "indoor" and overlap is None:
        overlap = HELD_OUT_OVERLAP
    name = f"{seed}" if overlap is None or tuple(overlap) == HELD_OUT_OVERLAP else f"{seed}_{overlap[0]}_{overlap[1]}"
    return seed, overlap, name


def selection_pairs(kind: str, num: int, cache: Path, overlap: tuple[float, float] | None = None,
                    seed: int | None = None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(src, ref, T_gt) float64 of the first ``num`` pairs of a selection set (:func:`pair_set`)."""
    from hybridpoint.data.synthetic.dataset import SyntheticPairDataset
    from hybridpoint.training.shipped import generator_config

    seed, overlap, name = pair_set(kind, overlap, seed)
    kwargs = {"overlap_range": tuple(overlap)} if overlap else {}
    ds = SyntheticPairDataset(kind, num, seed=seed, cache_dir=cache / f"{kind}_select_{name}",
                              config=generator_config(kind), **kwargs)
    return [(ds[i]["src_points"].astype(np.float64), ds[i]["ref_points"].astype(np.float64),
             np.asarray(ds[i]["transform"], np.float64)) for i in range(len(ds))]


def axes(kind: str, num: int) -> list[np.ndarray]:
    """One unit rotation axis per pair (seeded): random indoors, up or down outdoors."""
    rng = np.random.default_rng(SELECTION_SEED[kind])
    out = []
    for _ in range(num):
        v = np.array([0.0, 0.0, rng.choice([-1.0, 1.0])]) if kind == "outdoor" else rng.normal(size=3)
        out.append(v / np.linalg.norm(v))
    return out


def load(kind: str, spec: str):
    """The shipped model, or a weights file with its embedded config (the kind's preset for one without)."""
    import hybridpoint
    from hybridpoint.api import shipped_model
    from hybridpoint.model.checkpoint import read_state_dict

    if spec == "shipped":
        return shipped_model(kind)
    return hybridpoint.load_model(weights=spec, config=None if read_state_dict(spec)[1] else PRESET[kind])


def logged(log: Path | None, name: str, kind: str) -> list[dict]:
    """The records of pair set ``name`` already in ``log`` (lines without a set name are the kind's default set's,
    from before sets were named)."""
    if not log or not log.exists():
        return []
    default = pair_set(kind)[2]
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    return [r for r in records if r.get("pairs", default) == name]


def append(log: Path | None, record: dict) -> None:
    if log:
        with open(log, "a") as f:
            f.write(json.dumps(record) + "\n")


def run(args) -> list[dict]:
    import hybridpoint

    pairs = selection_pairs(args.kind, args.pairs, Path(args.cache), args.overlap, args.pair_seed)
    name = pair_set(args.kind, args.overlap, args.pair_seed)[2]
    pair_axes = axes(args.kind, args.pairs)
    success = SUCCESS["synthetic-" + args.kind]
    log = Path(args.log) if args.log else None
    records = logged(log, name, args.kind)
    done = {(r["checkpoint"], r["mode"], r["index"], r["angle"]) for r in records}
    for spec in args.checkpoints:
        model = load(args.kind, spec)
        for i, ((src, ref, T_gt), axis) in enumerate(zip(pairs, pair_axes)):
            for angle in args.angles:
                if (spec, args.mode, i, angle) in done:
                    continue
                turned, T = turn_source(src, T_gt, axis, float(angle))
                t0 = time.perf_counter()
                r = hybridpoint.register(turned, ref, model, rotation_search=args.mode)
                rec = {"checkpoint": spec, "mode": args.mode, "pairs": name, "index": i, "angle": angle,
                       "right": bool(success(T, r.transformation, turned)), "flag": bool(r.success),
                       "confidence": float(r.confidence), "passes": len(r.search_log or [None]),
                       "seconds": time.perf_counter() - t0}
                records.append(rec)
                append(log, rec)
    return records


def run_negatives(args) -> list[dict]:
    """One record per checkpoint and negative pair (``right`` is False: nothing can be right), logged like
    :func:`run` under the pair-set name ``negatives_<seed>``."""
    import hybridpoint
    from hybridpoint.data.synthetic.negatives import INDOOR_CASES, OUTDOOR_CASES, negative_pairs

    if not args.negatives:
        return []
    name = f"negatives_{args.negative_seed}"
    log = Path(args.log) if args.log else None
    records = logged(log, name, args.kind)
    done = {(r["checkpoint"], r["mode"], r["index"]) for r in records}
    count = args.negatives * len(INDOOR_CASES if args.kind == "indoor" else OUTDOOR_CASES)
    pairs = list(negative_pairs(args.kind, count, args.negative_seed))
    for spec in args.checkpoints:
        model = load(args.kind, spec)
        for i, pair in enumerate(pairs):
            if (spec, args.mode, i) in done:
                continue
            t0 = time.perf_counter()
            r = hybridpoint.register(pair["src_points"], pair["ref_points"], model, rotation_search=args.mode)
            rec = {"checkpoint": spec, "mode": args.mode, "pairs": name, "index": i, "name": pair["name"],
                   "right": False, "flag": bool(r.success), "confidence": float(r.confidence),
                   "passes": len(r.search_log or [None]), "seconds": time.perf_counter() - t0}
            records.append(rec)
            append(log, rec)
    return records


def negatives_table(records: list[dict], checkpoints: list[str], mode: str) -> None:
    for spec in checkpoints:
        rows = [r for r in records if r["checkpoint"] == spec and r["mode"] == mode]
        if rows:
            worst = max(rows, key=lambda r: r["confidence"])
            print(f"{spec[-44:]:44s} {mode:4s} negatives: {sum(r['flag'] for r in rows)} of {len(rows)} flagged "
                  f"(should be 0); highest confidence {worst['confidence']:.2f} ({worst['name']})")


def ranking_table(records: list[dict], checkpoints: list[str], mode: str) -> None:
    """Over every case of the log (all its pair sets and negatives): how many right answers score above every
    wrong answer and negative, i.e. what a threshold chosen on these very cases could flag without a wrong flag
    (in hindsight: a bound on how the checkpoint's confidence ranks them, not a calibration)."""
    for spec in checkpoints:
        rows = [r for r in records if r["checkpoint"] == spec and r["mode"] == mode]
        right = [r["confidence"] for r in rows if r["right"]]
        wrong = [r["confidence"] for r in rows if not r["right"]]
        if not right or not wrong:
            continue
        sets = len({r.get("pairs") for r in rows})
        print(f"{spec[-44:]:44s} {mode:4s} ranked in hindsight over the log's {len(rows)} cases ({sets} sets): "
              f"{sum(c > max(wrong) for c in right)} of {len(right)} right answers above every wrong one "
              f"(highest wrong {max(wrong):.2f}); {sum(r['flag'] for r in rows if r['right'])} flagged")


def table(records: list[dict], checkpoints: list[str], mode: str, angles: list[float]) -> None:
    print(f"{'checkpoint':44s} {'mode':4s} {'angle':>5s} {'right':>7s} {'flagged':>7s} {'wrong-flag':>10s} "
          f"{'conf':>5s} {'passes':>6s} {'s/pair':>6s}")
    for spec in checkpoints:
        totals = np.zeros(4)
        for angle in angles:
            rows = [r for r in records if r["checkpoint"] == spec and r["mode"] == mode and r["angle"] == angle]
            if not rows:
                continue
            right = sum(r["right"] for r in rows)
            ok = sum(r["right"] and r["flag"] for r in rows)
            wrong = sum(r["flag"] and not r["right"] for r in rows)
            totals += (right, ok, wrong, len(rows))
            print(f"{spec[-44:]:44s} {mode:4s} {angle:4.0f}° {right:3d}/{len(rows):<3d} {ok:7d} {wrong:10d} "
                  f"{np.median([r['confidence'] for r in rows]):5.2f} {np.mean([r['passes'] for r in rows]):6.1f} "
                  f"{np.mean([r['seconds'] for r in rows]):6.1f}")
        if not totals[3]:
            continue
        print(f"{spec[-44:]:44s} {mode:4s} {'all':>5s} {int(totals[0]):3d}/{int(totals[3]):<3d} {int(totals[1]):7d} "
              f"{int(totals[2]):10d}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="+", help="weights files (safetensors), or 'shipped'")
    p.add_argument("--kind", choices=["indoor", "outdoor"], required=True)
    p.add_argument("--mode", choices=["off", "auto"], default="off", help="rotation search (default off)")
    p.add_argument("--pairs", type=int, default=8)
    p.add_argument("--angles", nargs="*", type=float, default=[0, 45, 90, 135, 180])
    p.add_argument("--overlap", nargs=2, type=float, metavar=("LO", "HI"), default=None,
                   help="indoor pairs of this overlap (default the held-out range, 0.3-1.0)")
    p.add_argument("--pair-seed", type=int, default=None, help="seed of the pairs (default the selection seed)")
    p.add_argument("--cache", default=str(Path(__file__).resolve().parents[1] / "runs" / "cache"))
    p.add_argument("--log", default=None, help="per-case JSON lines (appended; done cases skipped)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--negatives", type=int, default=0, metavar="K",
                   help="also K synthetic negative pairs per negative case (default 0: none)")
    p.add_argument("--negative-seed", type=int, default=1, help="seed of the negatives (default 1)")
    args = p.parse_args()
    if args.overlap is not None and (args.kind != "indoor" or not 0.0 <= args.overlap[0] < args.overlap[1] <= 1.0):
        p.error("--overlap LO HI takes indoor pairs and 0 <= LO < HI <= 1")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    if args.negatives < 0:
        p.error("--negatives K takes K >= 0")
    table(run(args), args.checkpoints, args.mode, args.angles)
    negatives_table(run_negatives(args), args.checkpoints, args.mode)
    if args.log and Path(args.log).exists():
        records = [json.loads(line) for line in Path(args.log).read_text().splitlines() if line.strip()]
        ranking_table(records, args.checkpoints, args.mode)


if __name__ == "__main__":
    main()
