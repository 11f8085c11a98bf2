"""Markdown tables in the layout of the paper from benchmark summaries (:func:`evaluate_benchmark`).

* Table 1 (3DMatch / 3DLoMatch): rows RR, IR, FMR, RRE, RTE, RMSE recall; one column per benchmark and estimator.
* Table 4 (KITTI): RTE (cm), RRE (°), RR (%) per estimator.
* Table 5 (runtime): mean seconds per pair of data, model, pose1 (LGR) and pose2 (RANSAC).

Recalls and ratios are stored as fractions and printed in percent; a missing value prints as ``–``.

Names: "RR" is only ever the official criterion (3DMatch / 3DLoMatch: ``gt.info`` error on the non-consecutive
pairs, per scene then over scenes; KITTI: RRE < 5° and RTE < 2 m). The share of all pairs whose reference-Evaluator
RMSE is below 0.2 m is "RMSE recall" (``rmse_recall`` in ``summary.json``).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any, Callable, Sequence

ORDER = ("3DMatch", "3DLoMatch", "KITTI")
DASH = "–"


def _fmt(value: float | None, scale: float = 1.0, digits: int = 1) -> str:
    return DASH if value is None else f"{scale * value:.{digits}f}"


def _markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join([" --- "] * len(header)) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _samples(summary: dict) -> str:
    n = summary.get("num_correspondences")
    return "all corr." if n is None else f"{n} corr."


def _rr_pairs(summary: dict, name: str) -> str:
    est = summary["metrics"][name]
    return str(est["counted_pairs"]) if est.get("registration_recall") is not None else DASH


def format_table1(summaries: Sequence[dict]) -> str:
    """Table 1: RR / IR / FMR (%), RRE (°), RTE (m) of 3DMatch-type summaries, one column per estimator.

    RR is the official ``gt.info`` recall (``–`` without ground truth) over the non-consecutive pairs; RMSE recall
    (the reference Evaluator's RMSE < 0.2 m, over every pair) follows as an extra row. The first two rows say how
    many pairs entered each, and a note under the table says it in words.
    """
    columns = [(s, name) for s in summaries for name in s["estimators"]]
    header = [""] + [f"{s['benchmark']} {name} ({_samples(s)})" for s, name in columns]
    rows: list[tuple[str, Callable[[dict, str], str]]] = [
        ("pairs (IR, FMR, RMSE recall)", lambda s, n: str(s["num_pairs"])),
        ("RR pairs (j > i + 1)", _rr_pairs),
        ("RR (%)", lambda s, n: _fmt(s["metrics"][n]["registration_recall"], 100)),
        ("IR (%)", lambda s, n: _fmt(s["metrics"]["inlier_ratio"], 100)),
        ("FMR (%)", lambda s, n: _fmt(s["metrics"]["feature_matching_recall"], 100)),
        ("RRE (°)", lambda s, n: _fmt(s["metrics"][n]["rre"], 1, 3)),
        ("RTE (m)", lambda s, n: _fmt(s["metrics"][n]["rte"], 1, 3)),
        ("RMSE recall (%)", lambda s, n: _fmt(s["metrics"][n]["rmse_recall"], 100)),
    ]
    table = _markdown(header, [[label] + [cell(s, n) for s, n in columns] for label, cell in rows])
    return table + "\n" + "".join(f"{line}\n" for line in pair_counts(summaries)) + _NAMES


_NAMES = ("\nRR: official gt.info criterion (error < 0.2² m²) on the non-consecutive pairs, per scene then over "
          "scenes; RRE / RTE over its successes. RMSE recall: share of all pairs with the reference Evaluator's "
          "RMSE < 0.2 m.\n")


def pair_counts(summaries: Sequence[dict]) -> list[str]:
    """One line per 3DMatch-type summary: how many pairs entered RR and how many the other metrics."""
    lines = []
    for s in summaries:
        m = s["metrics"][s["estimators"][0]]
        if m.get("registration_recall") is None:
            rr = "RR not computed (no gt.log / gt.info: --gt-dir)"
        else:
            rr = f"RR over {m['counted_pairs']} of {s['num_pairs']} pairs (non-consecutive, gt.info)"
        lines.append(f"{s['benchmark']}: {rr}; IR, FMR and RMSE recall over all {s['num_pairs']} pairs")
    return lines


def format_table4(summaries: Sequence[dict]) -> str:
    """Table 4 (KITTI): RTE (cm) and RRE (°) over the successful pairs, RR (%), per estimator."""
    rows = [[f"{s['benchmark']} {name} ({_samples(s)}, {s['num_pairs']} pairs)",
             _fmt(s["metrics"][name]["rte_cm"], 1, 1), _fmt(s["metrics"][name]["rre"], 1, 2),
             _fmt(s["metrics"][name]["registration_recall"], 100)]
            for s in summaries for name in s["estimators"]]
    th = summaries[0].get("thresholds", {}) if summaries else {}
    note = f"\nRR: RRE < {th.get('rre_threshold', 5.0):g}° and RTE < {th.get('rte_threshold', 2.0):g} m, over every pair.\n"
    return _markdown(["", "RTE (cm)", "RRE (°)", "RR (%)"], rows) + note


def format_table5(summaries: Sequence[dict]) -> str:
    """Table 5: mean seconds per pair — data (read + preprocess), model, pose1 (LGR), pose2 (RANSAC), total."""
    rows = [[s["benchmark"]] + [_fmt(s["runtime"].get(k), 1, 3) for k in ("data", "model", "lgr", "ransac", "total")]
            for s in summaries]
    return _markdown(["", "data (s)", "model (s)", "pose1 LGR (s)", "pose2 RANSAC (s)", "total (s)"], rows)


def format_tables(summaries: Sequence[dict]) -> str:
    """Every table that applies to ``summaries`` (in benchmark order), with titles."""
    summaries = sorted(summaries, key=lambda s: ORDER.index(s["benchmark"]) if s["benchmark"] in ORDER else 99)
    indoor = [s for s in summaries if s["benchmark"] != "KITTI"]
    kitti = [s for s in summaries if s["benchmark"] == "KITTI"]
    model = summaries[0].get("model", "") if summaries else ""
    parts = []
    if indoor:
        parts.append(f"### Table 1: 3DMatch / 3DLoMatch ({model})\n\n" + format_table1(indoor))
    if kitti:
        parts.append(f"### Table 4: KITTI ({model})\n\n" + format_table4(kitti))
    if summaries:
        parts.append("### Table 5: runtime per pair\n\n" + format_table5(summaries))
    return "\n".join(parts)


def _read_summary(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        warnings.warn(f"{path}: skipped, not a readable summary ({exc})", stacklevel=3)
        return None


def write_combined_tables(output_dir: Path) -> Path:
    """``output_dir/table.md`` from every ``output_dir/<benchmark>/summary.json`` present."""
    from ..utils.files import atomic_write

    summaries = [s for b in ORDER if (Path(output_dir) / b / "summary.json").is_file()
                 for s in [_read_summary(Path(output_dir) / b / "summary.json")] if s is not None]
    path = Path(output_dir) / "table.md"
    with atomic_write(path, "w") as f:
        f.write(format_tables(summaries))
    return path
