"""Learning curves of a training run: loss per step, and registration recall per checkpoint snapshot.

For every ``RUN/snapshots/*.safetensors`` (copies of ``RUN/last/model.safetensors`` taken while training; the
step is read from the file's metadata) and ``RUN/last``: recalls of the model's own single pass (no rotation
search, no refinement) on held-out synthetic pairs (``--val-pairs`` pairs of seed 9000, never trained on) and on
real data, evaluation only, as ``compare_baselines.py`` measures them — indoor: ``synthetic_val_rmse_recall``
(RMSE < 0.2 m; synthetic pairs have no gt.info) and for the 3DMatch / 3DLoMatch mini lists ``*_RR`` (the official
gt.info criterion on their non-consecutive pairs, per scene) and ``*_rmse_recall`` (RMSE < 0.2 m, all pairs);
outdoor: ``synthetic_val_RR`` and ``KITTI_RR`` (KITTI's RR: RRE < 5°, RTE < 2 m; the KITTI-format scans, frame 0
vs 2-5). Appends to ``OUT/curves.csv`` (steps already there
are not evaluated again; older files, whose ``*_RR`` columns held the RMSE recall, are renamed on reading) and
draws ``OUT/curves.png`` (smoothed training losses and the recalls). ``--replot`` only redraws the PNG from
``curves.csv`` and the runs' ``history.jsonl`` (no snapshot needed, nothing evaluated).

Several runs that continue one another (a warm start) are given as ``RUN:OFFSET``, OFFSET being the step the
later run started from: ``runs/indoor:0 runs/indoor2:400``.

Usage: python benchmarks/learning_curves.py runs/indoor --kind indoor --out docs/curves/indoor [--val-pairs 12]
       python benchmarks/learning_curves.py checkpoints/indoor --kind indoor --out docs/curves/indoor --replot
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare_baselines import DATA, SETTINGS, evaluate, load_pairs, our_method  # noqa: E402

LOSSES = ["train_loss", "coarse_loss", "fine_loss"]
RECALLS = {"indoor": ["synthetic_val_rmse_recall", "3DMatch_RR", "3DMatch_rmse_recall", "3DLoMatch_RR",
                      "3DLoMatch_rmse_recall"],
           "outdoor": ["synthetic_val_RR", "KITTI_RR"]}
# Before the names were fixed, the RMSE recall of the indoor lists was stored as "*_RR".
OLD_NAMES = {"indoor": {"synthetic_val_RR": "synthetic_val_rmse_recall", "3DMatch_RR": "3DMatch_rmse_recall",
                        "3DLoMatch_RR": "3DLoMatch_rmse_recall"}, "outdoor": {}}
LABELS = {"indoor": {"RR": "RR (gt.info)", "rmse_recall": "RMSE recall (RMSE < 0.2 m)"},
          "outdoor": {"RR": "RR (RRE < 5°, RTE < 2 m)"}}


def columns(kind: str) -> list[str]:
    return ["step", *LOSSES, *RECALLS[kind], "seconds"]


def read_table(path: Path, kind: str) -> dict[int, dict]:
    """Rows of an existing ``curves.csv`` by step, columns under their current names."""
    with open(path) as f:
        reader = csv.DictReader(f)
        old = "3DMatch_rmse_recall" not in (reader.fieldnames or []) and "synthetic_val_rmse_recall" not in (
            reader.fieldnames or [])
        rename = OLD_NAMES[kind] if old else {}
        return {int(r["step"]): {rename.get(k, k): v for k, v in r.items() if rename.get(k, k) in columns(kind)}
                for r in reader}


def label(key: str, kind: str) -> str:
    """Legend text of a recall column: which pairs, which criterion."""
    metric = "RR" if key.endswith("_RR") else "rmse_recall"
    return f"{key[: -len(metric) - 1].replace('_', ' ')}: {LABELS[kind][metric]}"


def snapshot_step(path: Path) -> int:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return int(json.loads((f.metadata() or {}).get("global_step", "-1")))


def parse_run(spec: str) -> tuple[Path, int]:
    path, _, offset = spec.rpartition(":") if ":" in spec else (spec, "", "0")
    return Path(path), int(offset)


def train_history(runs: list[tuple[Path, int]]) -> list[dict]:
    """Training records of all runs on one step axis (a later run's records replace an earlier run's from its
    offset on)."""
    rows: list[dict] = []
    for run, offset in runs:
        rows = [r for r in rows if r["step"] < offset]
        for line in (run / "history.jsonl").read_text().splitlines():
            r = json.loads(line) if line.strip() else {}
            if r.get("type") == "train" and r.get("loss") is not None:
                rows.append({**r, "step": r["step"] + offset})
    return rows


def smoothed_losses(history: list[dict], step: int, window: int = 100) -> list[float]:
    rows = [r for r in history if r["step"] < step]
    rows = rows[-window:]
    return [float(np.mean([r[k] for r in rows])) if rows else float("nan")
            for k in ("loss", "coarse_loss", "fine_loss")]


def synthetic_pairs(kind: str, n: int, cache: Path) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    from hybridpoint.training.shipped import held_out_pairs

    ds = held_out_pairs(kind, n, cache)
    return [(p["src_points"].astype(np.float64), p["ref_points"].astype(np.float64), p["transform"]) for p in ds]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="run folder(s), RUN or RUN:OFFSET")
    p.add_argument("--kind", choices=["indoor", "outdoor"], required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--val-pairs", type=int, default=12)
    p.add_argument("--cache", type=Path, default=Path("runs/cache"), help="synthetic pair cache root")
    p.add_argument("--every", type=int, default=1, help="evaluate every k-th snapshot (the last always)")
    p.add_argument("--replot", action="store_true", help="only rewrite curves.csv (current column names) and "
                   "redraw curves.png; evaluate nothing")
    args = p.parse_args()

    args.out.mkdir(parents=True, exist_ok=True)
    table = args.out / "curves.csv"
    done = read_table(table, args.kind) if table.is_file() else {}
    runs = [parse_run(r) for r in args.runs]
    history = train_history(runs)
    if not args.replot:
        evaluate_snapshots(args, runs, history, done)
    write_table(table, [done[s] for s in sorted(done)], args.kind)
    plot(history, [done[s] for s in sorted(done)], args.out / "curves.png", args.kind,
         [offset for _, offset in runs if offset > 0])
    print(f"wrote {table} and {args.out / 'curves.png'}")


def write_table(table: Path, rows: list[dict], kind: str) -> None:
    tmp = table.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns(kind), restval="")
        w.writeheader()
        w.writerows(rows)
    tmp.replace(table)


def evaluate_snapshots(args: argparse.Namespace, runs: list[tuple[Path, int]], history: list[dict],
                       done: dict[int, dict]) -> None:
    """Evaluate every chosen snapshot not in ``done`` yet; adds its row to ``done``."""
    snaps: dict[int, Path] = {}
    for run, offset in runs:
        snaps = {k: v for k, v in snaps.items() if k < offset}
        files = sorted((run / "snapshots").glob("*.safetensors")) + [run / "last" / "model.safetensors"]
        snaps.update({snapshot_step(f) + offset: f for f in files if f.is_file()})
    steps = sorted(snaps)
    chosen = [s for i, s in enumerate(steps) if i % args.every == 0 or s == steps[-1]]

    lists = ["3DMatch", "3DLoMatch"] if args.kind == "indoor" else ["KITTI"]
    have_real = (DATA / ("3dmatch_mini" if args.kind == "indoor" else "kitti_scans")).is_dir()
    real = {name: load_pairs(name, None) for name in lists} if have_real else {}
    val = synthetic_pairs(args.kind, args.val_pairs, args.cache)
    val_success = SETTINGS["KITTI" if args.kind == "outdoor" else "3DMatch"]
    for step in chosen:
        if step in done:
            continue
        t0 = time.perf_counter()
        # The model's own estimate, as the earliest snapshots were measured: one pass, no search, no refinement.
        method, why = our_method(str(snaps[step]), None, args.kind == "outdoor", rotation_search=False, refine=None)
        if method is None:
            print(f"step {step}: skipped ({why})")
            continue
        row = {"step": step}
        row.update(zip(LOSSES, smoothed_losses(history, step)))
        val_key = "synthetic_val_RR" if args.kind == "outdoor" else "synthetic_val_rmse_recall"
        row[val_key] = evaluate(method, val, val_success[1], val_success[2])["RR"]  # no keys: share of successes
        for name, pairs in real.items():
            scores = evaluate(method, pairs, SETTINGS[name][1], SETTINGS[name][2], name)
            row[f"{name}_RR"] = scores["RR"]
            if name != "KITTI":
                row[f"{name}_rmse_recall"] = scores["rmse_recall"]
        row["seconds"] = time.perf_counter() - t0
        done[step] = row
        print("  ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()), flush=True)


def plot(train: list[dict], rows: list[dict], path: Path, kind: str, starts: list[int] = ()) -> None:
    """Losses and recalls against the step; a dotted line where each continuing run (``starts``) begins."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for key in ("coarse_loss", "fine_loss"):
        x = np.array([r["step"] for r in train])
        y = np.array([r[key] for r in train])
        k = max(1, min(50, len(y) // 5))
        if len(y) >= k:
            a.plot(x[k - 1:], np.convolve(y, np.ones(k) / k, mode="valid"), label=f"{key} ({k}-step mean)")
    a.set_xlabel("step")
    a.set_title("training loss")
    a.legend()
    steps = [int(r["step"]) for r in rows]
    for key in RECALLS[kind]:
        vals = [float(r[key]) if r.get(key) not in (None, "") else np.nan for r in rows]
        if np.isfinite(vals).any():
            b.plot(steps, vals, marker="o", linestyle="-" if key.endswith("_RR") else "--", label=label(key, kind))
    for start in starts:
        for ax in (a, b):
            ax.axvline(start, color="grey", linestyle=":", linewidth=1)
        a.annotate("continued", (start, 1.0), xycoords=("data", "axes fraction"), xytext=(3, -12),
                   textcoords="offset points", fontsize=8, color="grey")
    b.set_ylim(-0.02, 1.02)
    b.set_xlabel("step")
    b.set_title("recall per checkpoint", fontsize=10)
    b.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)


if __name__ == "__main__":
    main()
