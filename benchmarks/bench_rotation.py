"""Rotation benchmark (issue #12): our default call against Open3D FPFH + RANSAC, with the source turned.

Each pair's source is rotated about its centroid by an extra rotation (one random axis per pair, seeded; about
the vertical for LiDAR) and the ground truth composed accordingly:

* 3DMatch / 3DLoMatch mini (shared/data/3dmatch_mini), 0/45/90/135/180°, success RMSE over src < 0.2 m
  (``metrics.rmse_src``);
* KITTI: the six real scans, frames 1-5 into 0 against the ICP pseudo GT, 0/90/180° about the vertical,
  success RRE < 1° and RTE < 0.3 m (issue #12's target);
* synthetic-indoor / synthetic-outdoor: the held-out synthetic pairs (``training.shipped.held_out_pairs``,
  never trained on), 0/45/90/135/180° (outdoor about the vertical), success RMSE < 0.2 m / RRE < 5°, RTE < 2 m.

Ours is ``hybridpoint.register(src, ref, **register_kwargs)`` on the clouds as they are (the shipped model it
picks, or the ``--weights`` checkpoint, with its embedded config or ``--config``, on every list given: pick the
lists of its kind); FPFH + RANSAC is ``compare_baselines.fpfh_methods`` (5 cm voxel indoor, 0.3 m for LiDAR, 100k
iterations). Rows per (list, rotation, method): n, RR, median RRE / RTE over the successes, s/pair (mean, max)
and, for ours, how the results' ``success`` flag did: flagged and correct (ok), flagged and wrong (wrong),
not flagged though correct (missed); network passes per pair (mean/max). ``--negatives`` adds the synthetic pairs
that cannot be registered (``data.synthetic.negatives``): how many of them ours flags successful (should be none).

Usage: python benchmarks/bench_rotation.py [--lists 3DMatch 3DLoMatch KITTI synthetic-indoor synthetic-outdoor]
           [--angles 0 90 180] [--limit N] [--first I] [--synthetic-pairs N] [--no-baseline] [--negatives
           [--negatives-per-case K]] [--register-kwargs '{"rotation_search": false}'] [--weights W.safetensors
           [--config PRESET]] [--seed S] [--out runs.jsonl]
Real pairs are for evaluation only: choose checkpoints and thresholds on the synthetic sets.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare_baselines import DATA, SETTINGS, fpfh_methods, load_pairs  # noqa: E402

from hybridpoint.data.io import read_points  # noqa: E402
from hybridpoint.registration import metrics as M  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LISTS = ("3DMatch", "3DLoMatch", "KITTI", "synthetic-indoor", "synthetic-outdoor")
ANGLES = (0.0, 45.0, 90.0, 135.0, 180.0)
DEFAULT_ANGLES = {"KITTI": (0.0, 90.0, 180.0)}
VERTICAL = {"KITTI", "synthetic-outdoor"}  # gravity-aligned LiDAR: turned about the up axis
OUTDOOR = VERTICAL
FPFH_VOXEL = {name: SETTINGS["KITTI" if name in OUTDOOR else "3DMatch"][0] for name in LISTS}
BASELINE = "FPFH+RANSAC"


def _rmse_ok(T_gt: np.ndarray, T: np.ndarray, src: np.ndarray) -> bool:
    return M.rmse_src(src, T_gt, T) < 0.2


SUCCESS: dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray], bool]] = {
    "3DMatch": _rmse_ok,
    "3DLoMatch": _rmse_ok,
    "KITTI": lambda T_gt, T, src: M.kitti_success(T_gt, T, 1.0, 0.3),
    "synthetic-indoor": _rmse_ok,
    "synthetic-outdoor": lambda T_gt, T, src: M.kitti_success(T_gt, T, 5.0, 2.0),
}


@dataclass
class Case:
    """One benchmark case: ``src`` (N, 3) already turned by ``angle`` about ``axis``; ``T_gt`` (4, 4) maps it into
    ``ref`` (M, 3)."""

    list_name: str
    index: int
    angle: float
    axis: np.ndarray
    src: np.ndarray
    ref: np.ndarray
    T_gt: np.ndarray


# ----------------------------------------------------------------------------------------------- pairs


def kitti_pairs(limit: int | None = None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(src, ref, T_gt) of the real scans: frames 1-5 into frame 0, pseudo GT from ICP."""
    root = DATA / "kitti_scans"
    rows = np.loadtxt(root / "pseudo_gt_icp_to_frame0.txt", comments="#")
    ref = read_points(root / "000000.bin")
    pairs = [(read_points(root / f"{int(r[1]):06d}.bin"), ref, r[2:].reshape(4, 4)) for r in rows if r[1] >= 1]
    return pairs[:limit]


def synthetic_pairs(kind: str, num: int, cache: Path) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(src, ref, T_gt) float64 of the first ``num`` held-out synthetic pairs of ``kind``."""
    from hybridpoint.training.shipped import held_out_pairs

    ds = held_out_pairs(kind, num, cache_root=cache)
    out = []
    for i in range(len(ds)):
        item = ds[i]
        out.append((item["src_points"].astype(np.float64), item["ref_points"].astype(np.float64),
                    np.asarray(item["transform"], np.float64)))
    return out


def list_pairs(name: str, limit: int | None, synthetic_num: int, cache: Path):
    """The (src, ref, T_gt) pairs of one benchmark list."""
    if name in ("3DMatch", "3DLoMatch"):
        return [(p.src, p.ref, p.T_gt) for p in load_pairs(name, limit)]
    if name == "KITTI":
        return kitti_pairs(limit)
    num = synthetic_num if limit is None else min(limit, synthetic_num)
    return synthetic_pairs(name.split("-")[1], num, cache)


def axis_angle(axis: np.ndarray, degrees: float) -> np.ndarray:
    """(3, 3) rotation by ``degrees`` about unit ``axis`` (Rodrigues)."""
    a = np.radians(degrees)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(a) * k + (1.0 - np.cos(a)) * k @ k


def pair_axis(seed: int, list_name: str, index: int) -> np.ndarray:
    """The pair's rotation axis: random (seeded per list and pair) or, for LiDAR, up or down at random."""
    rng = np.random.default_rng([seed, LISTS.index(list_name), index])
    if list_name in VERTICAL:
        return np.array([0.0, 0.0, rng.choice([-1.0, 1.0])])
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def turn_source(src: np.ndarray, T_gt: np.ndarray, axis: np.ndarray, degrees: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """``src`` (N, 3) rotated about its centroid and the ground truth (4, 4) that maps the turned source into ref."""
    if degrees == 0.0:
        return src, T_gt
    R = axis_angle(axis, degrees)
    c = src.mean(axis=0)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, c - R @ c  # turned = A @ src
    return src @ R.T + A[:3, 3], T_gt @ np.linalg.inv(A)


def cases(name: str, angles: list[float], limit: int | None, synthetic_num: int, cache: Path, seed: int
          ) -> Iterator[Case]:
    for i, (src, ref, T_gt) in enumerate(list_pairs(name, limit, synthetic_num, cache)):
        axis = pair_axis(seed, name, i)
        for angle in angles:
            turned, T = turn_source(src, T_gt, axis, angle)
            yield Case(name, i, angle, axis, turned, ref, T)


# --------------------------------------------------------------------------------------------- methods


def run_ours(src: np.ndarray, ref: np.ndarray, kwargs: dict[str, Any]) -> tuple[Any, str, float]:
    """(result or None, error message, seconds) of ``hybridpoint.register(src, ref, **kwargs)``; a
    ConfigError (a wrong option) is re-raised, any other HybridPointError is a failed run."""
    import hybridpoint
    from hybridpoint.errors import ConfigError

    t0 = time.perf_counter()
    try:
        result = hybridpoint.register(src, ref, **kwargs)
    except ConfigError:
        raise
    except hybridpoint.HybridPointError as exc:
        return None, str(exc), time.perf_counter() - t0
    return result, "", time.perf_counter() - t0


def result_fields(result: Any) -> dict[str, Any]:
    """The flag and what explains it, from a result before or after issue #12's fields exist."""
    if result is None:
        return {"flag": False, "confidence": None, "failure_reason": None, "fitness": None, "message": None,
                "passes": None}
    confidence = getattr(result, "confidence", None)
    return {"flag": bool(getattr(result, "success", True)), "passes": getattr(result, "num_hypotheses", 1),
            "confidence": None if confidence is None else float(confidence),
            "failure_reason": getattr(result, "failure_reason", None) or None,
            "fitness": float(getattr(result, "fitness", float("nan"))),
            "message": getattr(result, "message", "") or None}


def warm_up(lists: list[str], negative_kinds: list[str]) -> None:
    """Load the shipped models the default call will pick, so no pair's time includes loading them."""
    try:
        from hybridpoint.api import shipped_model
    except ImportError:
        return
    kinds = {"outdoor" if name in OUTDOOR else "indoor" for name in lists} | set(negative_kinds)
    for kind in sorted(kinds):
        shipped_model(kind)


def errors(T_gt: np.ndarray, T: np.ndarray, src: np.ndarray) -> dict[str, float]:
    return {"rre": float(M.relative_rotation_error(T_gt, T)), "rte": float(M.relative_translation_error(T_gt, T)),
            "rmse": float(M.rmse_src(src, T_gt, T))}


# ------------------------------------------------------------------------------------------- reporting


class Recorder:
    """Collects run records; with a path, appends each as one JSON line as soon as it exists (one ``write`` on
    an ``O_APPEND`` descriptor per line, so an interrupted run, or several runs on one file, leave whole lines)."""

    def __init__(self, path: Path | None, header: dict[str, Any] | None = None) -> None:
        self.records: list[dict[str, Any]] = []
        self.header = header or {}
        self.fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644) if path is not None else None

    def add(self, record: dict[str, Any]) -> None:
        record = {**self.header, **record}
        self.records.append(record)
        if self.fd is not None:
            os.write(self.fd, (json.dumps(record, default=_json_default) + "\n").encode())

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _json_default(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return str(x)


def _variant(record: dict[str, Any]) -> str:
    """What ran as "ours": the ``--weights`` (or the shipped models) and the register keywords."""
    kwargs = record.get("register_kwargs") or {}
    return (f"weights {record['weights']}" if record.get("weights") else "shipped models") + (
        f", register kwargs {json.dumps(kwargs, sort_keys=True)}" if kwargs else "")


def _method_labels(records: list[dict[str, Any]]) -> tuple[dict[str, str], list[str]]:
    """A label per variant of "ours" ("ours" when there is one; "ours#1", "ours#2", ... and a legend when a
    summarised file mixes runs of several checkpoints or keywords)."""
    variants = list(dict.fromkeys(_variant(r) for r in records if r["method"] == "ours"))
    if len(variants) <= 1:
        return {v: "ours" for v in variants}, []
    labels = {v: f"ours#{k}" for k, v in enumerate(variants, 1)}
    return labels, [f"{labels[v]}: {v}" for v in variants]


def _method(record: dict[str, Any], labels: dict[str, str]) -> str:
    return labels[_variant(record)] if record["method"] == "ours" else record["method"]


def summarise(records: list[dict[str, Any]]) -> list[str]:
    """Table lines: one row per (list, rotation, method) in the order first seen; runs of different checkpoints
    or register keywords are separate methods."""
    labels, legend = _method_labels(records)
    groups: dict[tuple[str, float, str], list[dict[str, Any]]] = {}
    for r in records:
        if r["section"] == "rotation":
            groups.setdefault((r["list"], r["angle"], _method(r, labels)), []).append(r)
    head = (f"{'list':<18}{'rot':>5} {'method':<12}{'n':>4}{'succ':>8}{'RRE':>8}{'RTE':>8}{'s/pair':>8}{'max s':>8}"
            f"{'ok':>5}{'wrong':>6}{'missed':>7}{'passes':>8}")
    lines = [head]
    for (name, angle, method), rs in groups.items():
        ok = [r for r in rs if r["correct"]]
        secs = [r["seconds"] for r in rs]
        med = lambda k: f"{np.median([r[k] for r in ok]):.2f}" if ok else "-"  # noqa: E731
        rte = f"{np.median([r['rte'] for r in ok]):.3f}" if ok else "-"
        if method.startswith("ours"):
            flags = (sum(r["flag"] and r["correct"] for r in rs), sum(r["flag"] and not r["correct"] for r in rs),
                     sum(not r["flag"] and r["correct"] for r in rs))
            passes = [r["passes"] for r in rs if r.get("passes") is not None]
            flag_cells = f"{flags[0]:>5}{flags[1]:>6}{flags[2]:>7}" + (
                f"{np.mean(passes):>5.1f}/{max(passes):<2d}" if passes else f"{'-':>8}")
        else:
            flag_cells = f"{'-':>5}{'-':>6}{'-':>7}{'-':>8}"
        lines.append(f"{name:<18}{angle:>4g}° {method:<12}{len(rs):>4}{100 * len(ok) / len(rs):>7.1f}%{med('rre'):>8}"
                     f"{rte:>8}{np.mean(secs):>8.2f}{np.max(secs):>8.2f}" + flag_cells)
    return lines + legend if len(lines) > 1 else lines


def summarise_negatives(records: list[dict[str, Any]]) -> list[str]:
    negatives = [r for r in records if r["section"] == "negatives"]
    labels, legend = _method_labels(negatives)
    if not negatives:
        return []
    lines = []
    for method in dict.fromkeys(_method(r, labels) for r in negatives):
        groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for r in negatives:
            if _method(r, labels) == method:
                groups.setdefault((r["kind"], r["case"]), []).append(r)
        title = "negatives" + (f" ({method})" if legend else "")
        lines.append(f"{title:<28}{'n':>4}{'flagged':>9}{'conf max':>10}{'s/pair':>8}")
        total = flagged = 0
        for (kind, case), rs in groups.items():
            conf = [r["confidence"] for r in rs if r["confidence"] is not None]
            n_flag = sum(r["flag"] for r in rs)
            total, flagged = total + len(rs), flagged + n_flag
            lines.append(f"{kind + ' ' + case:<28}{len(rs):>4}{n_flag:>9}"
                         f"{(f'{max(conf):.3f}' if conf else '-'):>10}{np.mean([r['seconds'] for r in rs]):>8.2f}")
        lines.append(f"{'all':<28}{total:>4}{flagged:>9}  (flagged successful: should be 0)")
    return lines + legend


def summarise_ranking(records: list[dict[str, Any]]) -> list[str]:
    """How well ``confidence`` ranks right answers above wrong ones, in hindsight: per list, how many right answers
    score above every wrong answer of that list; over all, above every wrong answer and every negative. That is
    what a threshold chosen on these very results could flag without a wrong flag: a bound on the score, not a
    setting (the shipped thresholds are chosen on synthetic data only)."""
    labels, legend = _method_labels([r for r in records if r["method"] == "ours"])
    lines = []
    for method in dict.fromkeys(_method(r, labels) for r in records if r["method"] == "ours"):
        rs = [r for r in records if r["method"] == "ours" and _method(r, labels) == method
              and r.get("confidence") is not None]
        rows: dict[str, list[dict[str, Any]]] = {}
        for r in rs:
            if r["section"] == "rotation":
                rows.setdefault(r["list"], []).append(r)
        rows["all"] = [r for r in rs if r["section"] == "rotation"]
        if any(r["section"] == "negatives" for r in rs):
            rows["all + negatives"] = rs
        title = "confidence ranking, in hindsight" + (f" ({method})" if legend else "")
        lines.append(f"{title:<36}{'right':>6}{'flagged':>9}{'above every wrong':>19}{'highest wrong':>15}")
        for name, group in rows.items():
            right = [r["confidence"] for r in group if r["section"] == "rotation" and r["correct"]]
            wrong = [r for r in group if not r["correct"]]
            worst = max(wrong, key=lambda r: r["confidence"], default=None)
            top = -np.inf if worst is None else worst["confidence"]
            where = "" if worst is None else (f" ({worst['kind']} {worst['case']})" if worst["section"] == "negatives"
                                              else f" ({worst['list']} #{worst['index']} {worst['angle']:g}°)")
            flagged = sum(r["flag"] for r in group if r["section"] == "rotation" and r["correct"])
            lines.append(f"  {name:<34}{len(right):>6}{flagged:>9}{sum(c > top for c in right):>19}"
                         f"{(f'{top:.3f}' if worst is not None else '-'):>15}{where}")
    if lines:
        negatives = " (and of every negative in the last)" if any(r["section"] == "negatives" for r in records) else ""
        lines.append(f"above every wrong: right answers whose confidence exceeds that of every wrong answer in the row"
                     f"{negatives}: what a threshold chosen on these results could flag without a wrong flag; a bound "
                     "on the score's ranking, not a calibration.")
    return lines + legend


def summary(records: list[dict[str, Any]]) -> list[str]:
    """The three tables, a blank line between those that have rows."""
    lines: list[str] = []
    for section in (summarise(records), summarise_negatives(records), summarise_ranking(records)):
        if section:
            lines += ([""] if lines else []) + section
    return lines


# ------------------------------------------------------------------------------------------------ main


def fail(message: str) -> None:
    """A user mistake: one line on stderr, exit 2."""
    print(f"{Path(sys.argv[0]).name}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def parse_register_kwargs(text: str) -> dict[str, Any]:
    """The JSON object of extra ``register`` keywords, checked against its signature."""
    import hybridpoint

    try:
        kwargs = json.loads(text)
    except json.JSONDecodeError as exc:
        fail(f"--register-kwargs is not valid JSON: {exc}")
    if not isinstance(kwargs, dict):
        fail(f"--register-kwargs must be a JSON object, got {type(kwargs).__name__}")
    params = inspect.signature(hybridpoint.register).parameters
    if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
        unknown = sorted(set(kwargs) - set(params) | set(kwargs) & {"src", "ref", "model"})
        if unknown:
            fail(f"--register-kwargs: hybridpoint.register has no option {', '.join(map(repr, unknown))}")
    return kwargs


def load_weights(weights: str | None, config: str | None) -> Any:
    """The ``--weights`` model (None without it); a file that does not load is a one-line error."""
    if weights is None:
        if config is not None:
            fail("--config needs --weights")
        return None
    import hybridpoint

    try:
        return hybridpoint.load_model(weights=weights, config=config)
    except hybridpoint.HybridPointError as exc:
        fail(f"--weights {weights}: {exc}")


def check_out(path: str | None) -> Path | None:
    if path is None:
        return None
    out = Path(path)
    if out.is_dir():
        fail(f"--out {out} is a directory")
    if not out.parent.is_dir():
        fail(f"--out {out}: folder {out.parent} does not exist")
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--lists", nargs="*", default=list(LISTS), choices=LISTS, help="benchmark lists (none: only "
                   "--negatives)")
    p.add_argument("--angles", nargs="+", type=float, default=None,
                   help="extra rotations in degrees (default 0 45 90 135 180; KITTI 0 90 180)")
    p.add_argument("--limit", type=int, default=None, help="at most N pairs per list")
    p.add_argument("--first", type=int, default=0, help="skip each list's pairs before this index (to split a "
                   "list over processes; same axes as a whole run)")
    p.add_argument("--synthetic-pairs", type=int, default=10, help="held-out synthetic pairs per kind (10)")
    p.add_argument("--cache", default=str(REPO / "runs" / "cache"), help="synthetic pair cache (runs/cache)")
    p.add_argument("--no-baseline", action="store_true", help="skip Open3D FPFH + RANSAC")
    p.add_argument("--no-ours", action="store_true", help="only the baseline (e.g. to run it separately)")
    p.add_argument("--summarize", nargs="+", default=None, metavar="JSONL",
                   help="print the table of earlier --out files (runs of one machine) and exit")
    p.add_argument("--ransac-iterations", type=int, default=100000)
    p.add_argument("--negatives", action="store_true", help="also run ours on the synthetic negatives")
    p.add_argument("--negatives-per-case", type=int, default=2, help="negative pairs per case and kind (2)")
    p.add_argument("--negative-kinds", nargs="+", choices=["indoor", "outdoor"], default=["indoor", "outdoor"],
                   help="which negatives --negatives runs (both)")
    p.add_argument("--register-kwargs", default="{}", help="JSON object of extra hybridpoint.register keywords")
    p.add_argument("--weights", default=None, help="a checkpoint to run instead of the shipped models, on every "
                   "list given (and --negatives)")
    p.add_argument("--config", default=None, help="with --weights: a preset or config.json (default: the config "
                   "the checkpoint embeds)")
    p.add_argument("--seed", type=int, default=0, help="rotation axes and negatives (0)")
    p.add_argument("--out", default=None, help="append one JSON line per run to this file")
    return p


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    if args.summarize:
        records = [json.loads(line) for f in args.summarize for line in Path(f).read_text().splitlines()
                   if line.strip()]
        records.sort(key=lambda r: (r["section"], r.get("list", ""), r.get("angle", 0.0), r["method"] != "ours"))
        print("\n".join(summary(records)))
        return
    for flag, value in (("--limit", args.limit), ("--synthetic-pairs", args.synthetic_pairs),
                        ("--negatives-per-case", args.negatives_per_case), ("--ransac-iterations",
                                                                            args.ransac_iterations)):
        if value is not None and value < 1:
            fail(f"{flag} must be >= 1, got {value}")
    if args.first < 0:
        fail(f"--first must be >= 0, got {args.first}")
    if args.angles is not None and any(not 0.0 <= a <= 180.0 for a in args.angles):
        fail(f"--angles must lie in [0, 180] degrees, got {args.angles}")
    if not args.lists and not args.negatives:
        fail("nothing to run: give --lists or --negatives")
    kwargs = parse_register_kwargs(args.register_kwargs)
    out = check_out(args.out)
    model = load_weights(args.weights, args.config)
    have_o3d = not args.no_baseline
    if have_o3d:
        try:
            import open3d  # noqa: F401
        except ImportError:
            have_o3d = False
            print("note: Open3D is missing, FPFH + RANSAC skipped: pip install open3d-cpu")

    from hybridpoint.errors import ConfigError

    if model is None:
        warm_up(args.lists, args.negative_kinds if args.negatives else [])
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    rec = Recorder(out, {"run": started, "register_kwargs": kwargs, "seed": args.seed,
                         **({"weights": args.weights} if args.weights else {})})
    call = {**kwargs, "model": model} if model is not None else kwargs
    try:
        for name in args.lists:
            angles = args.angles or list(DEFAULT_ANGLES.get(name, ANGLES))
            baseline = fpfh_methods(FPFH_VOXEL[name], args.ransac_iterations)[BASELINE] if have_o3d else None
            for case in cases(name, angles, args.limit, args.synthetic_pairs, Path(args.cache), args.seed):
                if case.index < args.first:
                    continue
                base = {"section": "rotation", "list": name, "index": case.index, "angle": case.angle,
                        "axis": case.axis.tolist()}
                line = f"  {name} #{case.index} {case.angle:g}°:"
                if not args.no_ours:
                    result, error, secs = run_ours(case.src, case.ref, call)
                    T = result.transform if result is not None else np.eye(4)
                    correct = result is not None and bool(SUCCESS[name](case.T_gt, T, case.src))
                    rec.add({**base, "method": "ours", "correct": correct, "seconds": secs, "error": error or None,
                             **errors(case.T_gt, T, case.src), **result_fields(result)})
                    line += f" ours {'ok' if correct else 'wrong'} {secs:.1f}s"
                if baseline is not None:
                    t0 = time.perf_counter()
                    T_b = baseline(case.src, case.ref)[0]
                    secs_b = time.perf_counter() - t0
                    ok_b = bool(SUCCESS[name](case.T_gt, T_b, case.src))
                    rec.add({**base, "method": BASELINE, "correct": ok_b, "seconds": secs_b,
                             **errors(case.T_gt, T_b, case.src)})
                    line += f", {BASELINE} {'ok' if ok_b else 'wrong'} {secs_b:.1f}s"
                print(line, file=sys.stderr, flush=True)
        if args.negatives:
            from hybridpoint.data.synthetic.negatives import INDOOR_CASES, OUTDOOR_CASES, negative_pairs

            for kind, names in (("indoor", INDOOR_CASES), ("outdoor", OUTDOOR_CASES)):
                if kind not in args.negative_kinds:
                    continue
                for pair in negative_pairs(kind, args.negatives_per_case * len(names), args.seed):
                    result, error, secs = run_ours(pair["src_points"], pair["ref_points"], call)
                    rec.add({"section": "negatives", "kind": kind, "case": pair["case"], "name": pair["name"],
                             "method": "ours", "correct": False, "seconds": secs, "error": error or None,
                             **result_fields(result)})
                    flag = result_fields(result)["flag"]
                    print(f"  negative {kind} {pair['name']}: {'FLAGGED' if flag else 'not flagged'} {secs:.1f}s",
                          file=sys.stderr, flush=True)
    except ConfigError as exc:
        fail(f"hybridpoint.register rejected --register-kwargs {json.dumps(kwargs)}: {exc}")
    finally:
        rec.close()

    weights = f"; weights {args.weights}" if args.weights else ""
    print(f"\nregister kwargs: {json.dumps(kwargs)}{weights}; seed {args.seed}; RR success: 3DMatch-like RMSE(src) "
          "< 0.2 m, KITTI RRE < 1° & RTE < 0.3 m, synthetic-outdoor RRE < 5° & RTE < 2 m")
    for line in summary(rec.records):
        print(line)
    print("RRE (°) / RTE (m): median over successes; ok / wrong / missed: flagged successful and correct / flagged "
          "but wrong / correct but not flagged; KITTI GT is ICP pseudo GT.")
    if out is not None:
        print(f"wrote {len(rec.records)} runs to {out}")


if __name__ == "__main__":
    main()
