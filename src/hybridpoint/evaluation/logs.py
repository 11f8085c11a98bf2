"""The official 3DMatch / 3DLoMatch benchmark files and registration recall (ARCHITECTURE.md §8).

* ``gt.log`` / result ``.log``: blocks of a header line ``i j n`` and a 4x4 pose that maps fragment ``j`` into
  fragment ``i`` (``n`` = number of fragments of the scene). In the metadata pkl files, ``i = frag_id0`` is the
  reference cloud and ``j = frag_id1`` the source, so the pose is the usual src -> ref transform.
* ``gt.info``: the same headers, each followed by the 6x6 information matrix of the pair in (t, q) order.

Registration recall counts only pairs with ``j > i + 1`` (1,279 of 1,623 3DMatch pairs, 1,726 of 1,781
3DLoMatch pairs); a pair succeeds when :func:`~hybridpoint.registration.metrics.registration_error_3dmatch`
is below ``rmse_threshold ** 2``. Recall, RRE and RTE are averaged per scene, then over scenes.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal, NamedTuple, Sequence

import numpy as np

from ..utils.files import atomic_write
from ..errors import FileFormatError
from ..registration.metrics import registration_error_3dmatch, relative_rotation_error, relative_translation_error

LogStyle = Literal["matlab", "predator"]


class LogEntry(NamedTuple):
    """One ``.log`` block: pose (4, 4) float64 mapping fragment ``j`` into fragment ``i`` of ``n``."""

    i: int
    j: int
    n: int
    transform: np.ndarray


def _parse_line(path: Path, line: tuple[int, list[str]], count: int, cast: type, what: str) -> list:
    number, fields = line
    try:
        if len(fields) != count:
            raise ValueError
        return [cast(f) for f in fields]
    except ValueError:
        raise FileFormatError(f"{path}:{number}: expected {what}, got {' '.join(fields)!r}") from None


def _read_blocks(path: str | os.PathLike, rows: int) -> tuple[list[tuple[int, int, int]], np.ndarray]:
    """Parse ``header + rows x rows`` blocks; returns the headers and a (P, rows, rows) float64 array."""
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(f"{path}: not a file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"{path}: cannot be read as text ({exc})") from None
    lines = [(number, line.split()) for number, line in enumerate(text.splitlines(), 1) if line.strip()]
    headers, values = [], []
    for start in range(0, len(lines), rows + 1):
        if start + rows >= len(lines):
            raise FileFormatError(f"{path}:{lines[-1][0]}: truncated block (a header needs {rows} rows after it)")
        headers.append(tuple(_parse_line(path, lines[start], 3, int, "a header 'i j n'")))
        body = lines[start + 1 : start + 1 + rows]
        values.append([_parse_line(path, line, rows, float, f"{rows} numbers") for line in body])
    return headers, np.array(values, dtype=np.float64).reshape(-1, rows, rows)


def read_log(path: str | os.PathLike) -> list[LogEntry]:
    """Read a trajectory ``.log`` file (``gt.log`` or a result) into entries in file order."""
    headers, transforms = _read_blocks(path, 4)
    return [LogEntry(i, j, n, T) for (i, j, n), T in zip(headers, transforms)]


def read_info(path: str | os.PathLike) -> dict[tuple[int, int], np.ndarray]:
    """Read ``gt.info``: ``{(i, j): (6, 6) float64 information matrix}``."""
    headers, infos = _read_blocks(path, 6)
    return {(i, j): info for (i, j, _), info in zip(headers, infos)}


def _format_log(entries: Sequence[LogEntry | tuple], style: LogStyle) -> str:
    if style == "matlab":  # the official Matlab layout (3DMatch gt.log): "%d\t %d\t %d\t" / "%15.8e\t ..."
        header, row = "{}\t {}\t {}\t\n", "\t ".join(["{:15.8e}"] * 4) + "\t\n"
    elif style == "predator":  # the layout of the 3DLoMatch gt.log files: tabs, "%.12f"
        header, row = "{}\t{}\t{}\n", "\t".join(["{:.12f}"] * 4) + "\n"
    else:
        raise ValueError(f"unknown log style {style!r} (expected 'matlab' or 'predator')")
    parts = []
    for i, j, n, transform in entries:
        transform = np.asarray(transform, dtype=np.float64)
        if transform.shape != (4, 4):
            raise ValueError(f"log entry ({i}, {j}) has a transform of shape {transform.shape}, expected (4, 4)")
        parts.append(header.format(int(i), int(j), int(n)))
        parts.extend(row.format(*r) for r in transform)
    return "".join(parts)


def write_log(path: str | os.PathLike, entries: Sequence[LogEntry | tuple], style: LogStyle = "matlab") -> None:
    """Write entries ``(i, j, n, T (4, 4))`` as a ``.log`` file, atomically (temp file + ``os.replace``).

    ``style="matlab"`` reproduces the 3DMatch ``gt.log`` files byte for byte, ``"predator"`` the 3DLoMatch ones.
    """
    path = Path(path)
    text = _format_log(entries, style)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "w") as f:
        f.write(text)


def _est_log_path(est_dir: Path, scene: str) -> Path | None:
    for candidate in (est_dir / f"{scene}.log", est_dir / scene / "est.log"):
        if candidate.is_file():
            return candidate
    return None


def _mean_or_none(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def _read_est(est_log: Path | None) -> dict[tuple[int, int], np.ndarray]:
    est: dict[tuple[int, int], np.ndarray] = {}
    if est_log is not None:
        for e in read_log(est_log):
            if (e.i, e.j) in est:
                raise FileFormatError(f"{est_log}: pair ({e.i}, {e.j}) appears twice")
            est[(e.i, e.j)] = e.transform
    return est


def _score_scene(gt_root: Path, est: dict[tuple[int, int], np.ndarray], rmse_threshold: float,
                 present_only: bool) -> dict:
    """One scene: the counted ``gt.log`` pairs (``j > i + 1``; with ``present_only`` only those in ``est``)."""
    gt = [e for e in read_log(gt_root / "gt.log") if e.j > e.i + 1]
    infos = read_info(gt_root / "gt.info")
    missing_info = [(e.i, e.j) for e in gt if (e.i, e.j) not in infos]
    if missing_info:
        raise FileFormatError(f"{gt_root / 'gt.info'}: no information matrix for pair {missing_info[0]}")
    found = [e for e in gt if (e.i, e.j) in est]
    missing = [[e.i, e.j] for e in gt if (e.i, e.j) not in est]
    scored = found if present_only else gt
    if found:
        T_gt = np.stack([e.transform for e in found])
        T_est = np.stack([est[(e.i, e.j)] for e in found])
        info = np.stack([infos[(e.i, e.j)] for e in found])
        errors = np.atleast_1d(registration_error_3dmatch(T_gt, T_est, info))
        success = errors < rmse_threshold**2
        rre = np.atleast_1d(relative_rotation_error(T_gt, T_est))[success]
        rte = np.atleast_1d(relative_translation_error(T_gt, T_est))[success]
    else:
        success, rre, rte = np.zeros(0, bool), [], []
    return {
        "registration_recall": float(success.sum() / len(scored)) if scored else None,
        "pairs": len(scored),
        "counted_pairs": len(gt),
        "successes": int(success.sum()),
        "missing": len(missing),
        "missing_pairs": missing,
        "rre": _mean_or_none(list(rre)),
        "rte": _mean_or_none(list(rte)),
    }


def _benchmark_scenes(gt_dir: Path) -> list[str]:
    scenes = sorted(p.name for p in gt_dir.iterdir() if (p / "gt.log").is_file()) if gt_dir.is_dir() else []
    if not scenes:
        raise FileFormatError(f"{gt_dir}: no <scene>/gt.log found")
    return scenes


def _combine(per_scene: dict[str, dict], present_only: bool) -> dict:
    scored = [s for s in per_scene.values() if s["pairs"]]
    pairs = sum(s["pairs"] for s in scored)
    successes = sum(s["successes"] for s in scored)
    return {
        "registration_recall": _mean_or_none([s["registration_recall"] for s in scored]),
        "rre": _mean_or_none([s["rre"] for s in scored if s["rre"] is not None]),
        "rte": _mean_or_none([s["rte"] for s in scored if s["rte"] is not None]),
        "pairs": pairs,
        "counted_pairs": sum(s["counted_pairs"] for s in per_scene.values()),
        "successes": successes,
        "missing": sum(s["missing"] for s in per_scene.values()),
        "present_only": present_only,
        "pair_recall": successes / pairs if pairs else None,
        "per_scene": per_scene,
    }


def evaluate_poses(gt_dir: str | os.PathLike, poses: dict[str, dict[tuple[int, int], np.ndarray]],
                   rmse_threshold: float = 0.2, present_only: bool = False) -> dict:
    """Official registration recall of estimated poses held in memory, scored like :func:`evaluate_logs`.

    ``poses``: ``{scene: {(i, j): T (4, 4) fragment j -> fragment i}}``; scenes of ``gt_dir`` absent from it have
    no estimate. With ``present_only`` only the counted pairs that have an estimate are scored (scenes without
    any are left out): a recall over a subset, not the benchmark's.
    """
    gt_dir = Path(gt_dir)
    scenes = _benchmark_scenes(gt_dir)
    unknown = sorted(set(poses) - set(scenes))
    if unknown:
        raise FileFormatError(f"{gt_dir}: no ground truth for scene '{unknown[0]}'")
    per_scene = {scene: _score_scene(gt_dir / scene, poses.get(scene, {}), rmse_threshold, present_only)
                 for scene in scenes}
    return _combine(per_scene, present_only)


def evaluate_logs(gt_dir: str | os.PathLike, est_dir: str | os.PathLike, rmse_threshold: float = 0.2,
                  present_only: bool = False) -> dict:
    """Official registration recall of result logs against a benchmark folder.

    Args:
        gt_dir: folder with ``<scene>/gt.log`` and ``<scene>/gt.info`` (e.g. ``.../benchmarks/3DMatch``).
        est_dir: folder with one result log per scene, ``<scene>.log`` or ``<scene>/est.log``. A scene
            without a log, or a counted pair absent from its log, counts as failed and is reported as missing.
        rmse_threshold: success if the benchmark error is below ``rmse_threshold ** 2``.
        present_only: score only the counted pairs that have an estimate (scenes without any are left out):
            the recall of a subset, not the benchmark's; ``missing`` still says how many were left out.

    Returns:
        ``{"registration_recall", "rre", "rte"}`` (per-scene means averaged over scenes; RRE in degrees and
        RTE in metres over successful pairs only, scenes without a success left out, None if there is none),
        ``"pairs"`` (pairs scored), ``"counted_pairs"`` (pairs the benchmark counts, ``j > i + 1``),
        ``"successes", "missing"`` (counted pairs without an estimate), ``"present_only"``, ``"pair_recall"``
        (successes / pairs, pooled) and ``"per_scene": {scene: {registration_recall, pairs, counted_pairs,
        successes, missing, missing_pairs, rre, rte, est_log}}``.
    """
    gt_dir, est_dir = Path(gt_dir), Path(est_dir)
    if not est_dir.is_dir():
        raise FileFormatError(f"{est_dir}: result folder does not exist")
    scenes = _benchmark_scenes(gt_dir)
    est_logs = {scene: _est_log_path(est_dir, scene) for scene in scenes}
    if all(log is None for log in est_logs.values()):
        raise FileFormatError(f"{est_dir}: no result log for any scene (expected <scene>.log or <scene>/est.log)")
    per_scene = {}
    for scene in scenes:
        rec = _score_scene(gt_dir / scene, _read_est(est_logs[scene]), rmse_threshold, present_only)
        per_scene[scene] = {**rec, "est_log": None if est_logs[scene] is None else str(est_logs[scene])}
    return _combine(per_scene, present_only)


def _pct(value: float | None) -> str:
    return "     –" if value is None else f"{100 * value:6.2f}"


def format_logs_summary(summary: dict) -> str:
    """The text ``hybridpoint evaluate-logs`` prints: one line per scene, the mean, and what was scored."""
    label = "RR(present)" if summary["present_only"] else "RR"
    lines = []
    for scene, rec in summary["per_scene"].items():
        if summary["present_only"] and not rec["pairs"]:
            lines.append(f"{scene:45s} {label} {_pct(None)} %  (no pair present, left out)")
            continue
        extra = f", {rec['missing']} missing" if rec["missing"] else ""
        lines.append(f"{scene:45s} {label} {_pct(rec['registration_recall'])} %  ({rec['pairs']} pairs{extra})")
    lines.append(f"{'mean over scenes':45s} {label} {_pct(summary['registration_recall'])} %")
    scored, counted, missing = summary["pairs"], summary["counted_pairs"], summary["missing"]
    if summary["present_only"]:
        lines.append(f"present pairs only: {scored} of {counted} counted pairs (j > i + 1) scored, {missing} without "
                     "an estimate left out; this is not the benchmark's RR")
    else:
        lines.append(f"RR over {counted} counted pairs (j > i + 1, gt.info criterion): {counted - missing} estimated, "
                     f"{missing} missing (counted as failures)")
    return "\n".join(lines) + "\n"


def missing_warning(summary: dict) -> str | None:
    """A warning when counted pairs have no estimate and count as failures (None when nothing is missing)."""
    if not summary["missing"] or summary["present_only"]:
        return None
    counted, missing = summary["counted_pairs"], summary["missing"]
    return (f"{missing} of {counted} counted pairs have no estimate and count as failed; "
            f"--present-only scores only the {counted - missing} present (not the benchmark's RR)")
