"""The paper's evaluation protocol (ARCHITECTURE.md §8) over a benchmark's metadata, and ``hybridpoint evaluate``.

    summary = evaluate_benchmark(model, "3DMatch", "data/3DMatch/data", "data/3DMatch/metadata/3DMatch.pkl", "out")

Every pair of the metadata is registered with :func:`hybridpoint.api.register` (``voxelize=False``: the benchmark
fragments are pre-voxelised and fed as is, like the reference) and scored:

* IR over the (optionally top-N) correspondences at ``cfg.eval.acceptance_radius``; FMR: IR ≥
  ``cfg.eval.inlier_ratio_threshold``; the reference Evaluator's RMSE (:func:`rmse_src`) with "RMSE recall" (key
  ``rmse_recall``) = share of pairs with RMSE < ``cfg.eval.rmse_threshold`` (not "RR", which is only ever the
  official criterion below); RRE / RTE against the metadata ground truth.
* 3DMatch / 3DLoMatch: the official registration recall with ``gt.info`` (pairs with ``frag_id1 > frag_id0 + 1``,
  error ``ξᵀΣξ/Σ00 < rmse_threshold²``, recall per scene then over scenes, RRE / RTE over the successful pairs
  per scene then over scenes, all against the ``gt.log`` poses exactly as :func:`evaluate_logs`); IR / FMR per scene
  then over scenes.
* KITTI: success = RRE < ``rre_threshold`` (5°) and RTE < ``rte_threshold`` (2 m); plain means over pairs, RRE /
  RTE over the successful pairs (``rre_all`` / ``rte_all``: over every pair).

With ``ransac=True`` RANSAC (``ransac_iterations`` hypotheses, threshold ``cfg.fine.acceptance_radius``, as
``register(estimator="ransac")``) also runs over the same correspondences: ``LGR`` is the paper's pose1,
``RANSAC`` its pose2.

Outputs under ``output_dir/<benchmark>/``: ``<scene>/est.log`` (``gt.log`` layout; RANSAC poses in
``RANSAC/<scene>/est.log``), ``summary.json`` and ``table.md``; ``output_dir/table.md`` gathers every benchmark
evaluated into that folder. Under ``torchrun`` rank ``r`` registers ``pairs[r::world]``; rank 0 writes.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Optional

import numpy as np
import torch
import typer

from ..api import register
from ..config import Config
from ..data.io import read_points
from ..errors import ConfigError, FileFormatError, RegistrationError
from ..registration.metrics import (inlier_ratio, kitti_success, registration_error_3dmatch,
                                    relative_rotation_error, relative_translation_error, rmse_src)
from ..registration.ransac import ransac_registration
from ..utils.distributed import cleanup, dist_info, gather_objects, setup
from ..utils.files import atomic_write
from ..utils.unpickle import load_pickle
from .logs import LogEntry, evaluate_logs, read_info, read_log, write_log
from .tables import format_tables, write_combined_tables

BENCHMARKS = ("3DMatch", "3DLoMatch", "KITTI")
MODEL_STAGES = ("backbone", "transformer", "coarse_matching", "fine_matching")
_KEYS = {"3DMatch": ("scene_name", "frag_id0", "frag_id1", "pcd0", "pcd1", "rotation", "translation"),
         "KITTI": ("seq_id", "frame0", "frame1", "pcd0", "pcd1", "transform")}


@dataclass
class Pair:
    """One benchmark pair: ``ref = pcd0`` (fragment ``frag_id0``), ``src = pcd1``; ``transform`` (4, 4) float64
    is the ground truth src -> ref from the metadata."""

    index: int
    scene: str
    frag_id0: int
    frag_id1: int
    ref_path: Path
    src_path: Path
    transform: np.ndarray


@dataclass
class SceneGT:
    """A scene's official ground truth: fragment count, ``gt.log`` poses and ``gt.info`` (6, 6) matrices."""

    num_fragments: int
    transforms: dict[tuple[int, int], np.ndarray]
    infos: dict[tuple[int, int], np.ndarray]


def canonical_benchmark(name: str) -> str:
    """``"3dmatch"`` -> ``"3DMatch"``; ConfigError for an unknown name."""
    for bench in BENCHMARKS:
        if str(name).lower() == bench.lower():
            return bench
    raise ConfigError(f"unknown benchmark '{name}' (choose from: {', '.join(BENCHMARKS)})")


def _is_kitti(benchmark: str) -> bool:
    return benchmark == "KITTI"


# ------------------------------------------------------------------------------------------------- inputs


def load_pairs(benchmark: str, data_root: str | os.PathLike, metadata_pkl: str | os.PathLike) -> list[Pair]:
    """Read a GeoTransformer-format metadata pickle (paths relative to ``data_root``) into pairs.

    3DMatch / 3DLoMatch entries hold ``scene_name, frag_id0, frag_id1, pcd0, pcd1, rotation, translation``
    (``pcd0 = R @ pcd1 + t``); KITTI entries ``seq_id, frame0, frame1, pcd0, pcd1, transform`` (pcd1 -> pcd0).
    """
    benchmark = canonical_benchmark(benchmark)
    data_root, metadata_pkl = Path(data_root), Path(metadata_pkl)
    if not data_root.is_dir():
        raise FileFormatError(f"{data_root}: data folder does not exist")
    if not metadata_pkl.is_file():
        raise FileFormatError(f"{metadata_pkl}: metadata file does not exist")
    entries = load_pickle(metadata_pkl, "metadata pickle")  # plain types and NumPy arrays only: runs no code
    keys = _KEYS["KITTI" if _is_kitti(benchmark) else "3DMatch"]
    if not isinstance(entries, list) or not entries:
        raise FileFormatError(f"{metadata_pkl}: expected a non-empty list of pair dicts")
    pairs = []
    for index, entry in enumerate(entries):
        missing = [k for k in keys if not isinstance(entry, dict) or k not in entry]
        if missing:
            raise FileFormatError(f"{metadata_pkl}: pair {index} lacks {', '.join(missing)} "
                                  f"(is it {benchmark} metadata?)")
        if _is_kitti(benchmark):
            scene, i, j = f"{int(entry['seq_id']):02d}", int(entry["frame0"]), int(entry["frame1"])
            transform = np.asarray(entry["transform"], dtype=np.float64)
        else:
            scene, i, j = str(entry["scene_name"]), int(entry["frag_id0"]), int(entry["frag_id1"])
            transform = np.eye(4)
            transform[:3, :3] = np.asarray(entry["rotation"], dtype=np.float64)
            transform[:3, 3] = np.asarray(entry["translation"], dtype=np.float64).reshape(3)
        pairs.append(Pair(index, scene, i, j, data_root / entry["pcd0"], data_root / entry["pcd1"], transform))
    return pairs


def load_gt(gt_dir: str | os.PathLike, scenes: list[str]) -> dict[str, SceneGT]:
    """``gt.log`` / ``gt.info`` of ``scenes`` under ``gt_dir/<scene>/``."""
    gt = {}
    for scene in scenes:
        root = Path(gt_dir) / scene
        if not (root / "gt.log").is_file():
            raise FileFormatError(f"{root / 'gt.log'}: ground truth of scene '{scene}' not found")
        log = read_log(root / "gt.log")
        gt[scene] = SceneGT(log[0].n if log else 0, {(e.i, e.j): e.transform for e in log},
                            read_info(root / "gt.info"))
    return gt


# ------------------------------------------------------------------------------------------------ one pair


def _pose_record(T_est: np.ndarray, T_gt: np.ndarray, src: np.ndarray, cfg: Config, kitti: bool) -> dict:
    rmse = rmse_src(src, T_gt, T_est)
    rec = {"transform": T_est.tolist(), "rre": relative_rotation_error(T_gt, T_est),
           "rte": relative_translation_error(T_gt, T_est), "rmse": rmse,
           "rmse_success": bool(rmse < cfg.eval.rmse_threshold)}
    # 3DMatch: "success" is the official criterion, filled in by the scene summary (None if not counted).
    rec["success"] = kitti_success(T_gt, T_est, cfg.eval.rre_threshold, cfg.eval.rte_threshold) if kitti else None
    return rec


def evaluate_pair(model: torch.nn.Module, pair: Pair, kitti: bool, num_correspondences: int | None = None,
                  ransac: bool = False, ransac_iterations: int = 1000) -> dict:
    """Register one pair and score it: a JSON-ready record (the model's own ``cfg`` gives the thresholds)."""
    cfg: Config = model.cfg
    start = time.perf_counter()
    ref, src = read_points(pair.ref_path), read_points(pair.src_path)
    read_s = time.perf_counter() - start
    # The paper's protocol: one pass (no rotation search), refine=None: pose1 (LGR) as the reference computes it.
    result = register(src, ref, model, voxelize=False, num_correspondences=num_correspondences, refine=None,
                      rotation_search=False)
    timings = {k: float(v) for k, v in result.timings.items()}
    timings["read"] = read_s
    ir = inlier_ratio(result.ref_corr_points, result.src_corr_points, pair.transform, cfg.eval.acceptance_radius)
    poses = {"LGR": result.transform}
    message = result.message
    if ransac:
        start = time.perf_counter()
        try:
            poses["RANSAC"], _ = ransac_registration(result.ref_corr_points, result.src_corr_points,
                                                     cfg.fine.acceptance_radius, ransac_iterations, seed=0)
        except RegistrationError as exc:  # fewer than 3 correspondences: the pair fails, as in the reference
            poses["RANSAC"], message = np.eye(4), message or str(exc)
        timings["ransac"] = time.perf_counter() - start
    return {
        "index": pair.index, "scene": pair.scene, "frag_id0": pair.frag_id0, "frag_id1": pair.frag_id1,
        "ref": str(pair.ref_path), "src": str(pair.src_path),
        "num_correspondences": int(len(result.corr_scores)), "inlier_ratio": ir,
        "fmr_success": bool(ir >= cfg.eval.inlier_ratio_threshold), "registered": result.success, "message": message,
        "estimators": {name: _pose_record(T, pair.transform, src, cfg, kitti) for name, T in poses.items()},
        "timings": timings,
    }


# --------------------------------------------------------------------------------------------- summaries


def _mean(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _by_scene(records: list[dict]) -> dict[str, list[dict]]:
    groups: dict[str, list[dict]] = {}
    for rec in records:
        groups.setdefault(rec["scene"], []).append(rec)
    return groups


def _official_scene(recs: list[dict], gt: SceneGT, name: str, threshold: float) -> dict:
    """Official criterion on one scene's counted pairs; writes ``official_error`` / ``success`` into the records."""
    counted = [r for r in recs if r["frag_id1"] > r["frag_id0"] + 1]
    if not counted:
        return {"pairs": 0, "successes": 0, "registration_recall": None, "rre": None, "rte": None}
    absent = [(r["frag_id0"], r["frag_id1"]) for r in counted if (r["frag_id0"], r["frag_id1"]) not in gt.infos]
    if absent:
        raise FileFormatError(f"scene '{counted[0]['scene']}': pair {absent[0]} is not in gt.log / gt.info")
    keys = [(r["frag_id0"], r["frag_id1"]) for r in counted]
    T_gt = np.stack([gt.transforms[k] for k in keys])
    T_est = np.stack([np.asarray(r["estimators"][name]["transform"]) for r in counted])
    errors = np.atleast_1d(registration_error_3dmatch(T_gt, T_est, np.stack([gt.infos[k] for k in keys])))
    success = errors < threshold**2
    for rec, err, ok in zip(counted, errors, success):
        rec["estimators"][name].update(official_error=float(err), success=bool(ok))
    rre = np.atleast_1d(relative_rotation_error(T_gt, T_est))[success]
    rte = np.atleast_1d(relative_translation_error(T_gt, T_est))[success]
    return {"pairs": len(counted), "successes": int(success.sum()), "registration_recall": float(success.mean()),
            "rre": _mean(list(rre)), "rte": _mean(list(rte))}


def _summarize_3dmatch(records: list[dict], estimators: list[str], cfg: Config,
                       gt: dict[str, SceneGT] | None) -> tuple[dict, dict]:
    per_scene: dict[str, dict] = {}
    for scene, recs in _by_scene(records).items():
        entry = {"pairs": len(recs), "inlier_ratio": _mean([r["inlier_ratio"] for r in recs]),
                 "feature_matching_recall": _mean([float(r["fmr_success"]) for r in recs])}
        for name in estimators:
            entry[name] = {"rmse_recall": _mean([float(r["estimators"][name]["rmse_success"]) for r in recs])}
            if gt is not None:
                entry[name].update(_official_scene(recs, gt[scene], name, cfg.eval.rmse_threshold))
        per_scene[scene] = entry
    scenes = list(per_scene.values())
    metrics: dict[str, Any] = {"inlier_ratio": _mean([s["inlier_ratio"] for s in scenes]),
                               "feature_matching_recall": _mean([s["feature_matching_recall"] for s in scenes])}
    for name in estimators:
        est = {"rmse_recall": _mean([float(r["estimators"][name]["rmse_success"]) for r in records]),
               "registration_recall": None, "rre": None, "rte": None, "counted_pairs": 0, "successes": 0}
        if gt is not None:
            scored = [s[name] for s in scenes if s[name]["pairs"]]
            est.update(registration_recall=_mean([s["registration_recall"] for s in scored]),
                       rre=_mean([s["rre"] for s in scored]), rte=_mean([s["rte"] for s in scored]),
                       counted_pairs=sum(s["pairs"] for s in scored), successes=sum(s["successes"] for s in scored))
        metrics[name] = est
    return metrics, per_scene


def _kitti_metrics(recs: list[dict], name: str) -> dict:
    poses = [r["estimators"][name] for r in recs]
    ok = [p for p in poses if p["success"]]
    rte = _mean([p["rte"] for p in ok])
    return {"registration_recall": _mean([float(p["success"]) for p in poses]), "successes": len(ok),
            "rre": _mean([p["rre"] for p in ok]), "rte": rte, "rte_cm": None if rte is None else 100 * rte,
            "rre_all": _mean([p["rre"] for p in poses]), "rte_all": _mean([p["rte"] for p in poses]),
            "rmse_recall": _mean([float(p["rmse_success"]) for p in poses])}


def _summarize_kitti(records: list[dict], estimators: list[str]) -> tuple[dict, dict]:
    def block(recs: list[dict]) -> dict:
        out: dict[str, Any] = {"pairs": len(recs), "inlier_ratio": _mean([r["inlier_ratio"] for r in recs]),
                               "feature_matching_recall": _mean([float(r["fmr_success"]) for r in recs])}
        out.update({name: _kitti_metrics(recs, name) for name in estimators})
        return out

    metrics = block(records)
    metrics.pop("pairs")
    return metrics, {scene: block(recs) for scene, recs in _by_scene(records).items()}


def runtime_breakdown(records: list[dict]) -> dict:
    """Mean seconds per pair (Table 5): data (file read + preprocessing), model, LGR, RANSAC, total."""
    def mean_of(keys: tuple[str, ...]) -> float | None:
        rows = [sum(r["timings"].get(k, 0.0) for k in keys) for r in records if any(k in r["timings"] for k in keys)]
        return _mean(rows)

    return {"data": mean_of(("read", "preprocess")), "model": mean_of(MODEL_STAGES),
            "lgr": mean_of(("registration",)), "ransac": mean_of(("ransac",)),
            "total": _mean([r["timings"].get("total", 0.0) + r["timings"].get("read", 0.0)
                            + r["timings"].get("ransac", 0.0) for r in records])}


def summarize(benchmark: str, records: list[dict], cfg: Config, gt: dict[str, SceneGT] | None = None) -> dict:
    """Benchmark metrics from per-pair records (:func:`evaluate_pair`), in the paper's averaging."""
    benchmark = canonical_benchmark(benchmark)
    estimators = list(records[0]["estimators"]) if records else ["LGR"]
    if _is_kitti(benchmark):
        metrics, per_scene = _summarize_kitti(records, estimators)
    else:
        metrics, per_scene = _summarize_3dmatch(records, estimators, cfg, gt)
    return {"benchmark": benchmark, "model": cfg.name, "variant": cfg.variant, "num_pairs": len(records),
            "estimators": estimators, "thresholds": {k: getattr(cfg.eval, k) for k in (
                "acceptance_radius", "inlier_ratio_threshold", "rmse_threshold", "rre_threshold", "rte_threshold")},
            "metrics": metrics, "per_scene": per_scene, "runtime": runtime_breakdown(records)}


# ----------------------------------------------------------------------------------------------- outputs


def _json_ready(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_ready(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _num_fragments(scene: str, recs: list[dict], gt: dict[str, SceneGT] | None) -> int:
    if gt is not None and scene in gt:
        return gt[scene].num_fragments
    return len(list(Path(recs[0]["ref"]).parent.glob("cloud_bin_*.pth")))


def write_est_logs(bench_dir: Path, records: list[dict], gt: dict[str, SceneGT] | None) -> dict[str, Path]:
    """``<bench_dir>/<scene>/est.log`` (LGR) and ``<bench_dir>/RANSAC/<scene>/est.log``: estimator -> folder."""
    folders = {}
    for name in (records[0]["estimators"] if records else ()):
        folder = bench_dir if name == "LGR" else bench_dir / name
        for scene, recs in _by_scene(records).items():
            n = _num_fragments(scene, recs, gt)
            write_log(folder / scene / "est.log", [LogEntry(r["frag_id0"], r["frag_id1"], n,
                                                            np.asarray(r["estimators"][name]["transform"]))
                                                   for r in recs])
        folders[name] = folder
    return folders


def _write_gt_subset(root: Path, records: list[dict], gt: dict[str, SceneGT]) -> None:
    """gt.log / gt.info restricted to the evaluated pairs, so that evaluate_logs scores exactly this subset."""
    for scene, recs in _by_scene(records).items():
        keys = [(r["frag_id0"], r["frag_id1"]) for r in recs if (r["frag_id0"], r["frag_id1"]) in gt[scene].infos]
        n = gt[scene].num_fragments
        write_log(root / scene / "gt.log", [LogEntry(i, j, n, gt[scene].transforms[(i, j)]) for i, j in keys])
        rows = "".join(f"{i}\t{j}\t{n}\n" + "".join("\t".join(f"{v:.10e}" for v in row) + "\n"
                                                    for row in gt[scene].infos[(i, j)]) for i, j in keys)
        (root / scene / "gt.info").write_text(rows)


def _score_logs(gt_dir: Path, folders: dict[str, Path], records: list[dict], gt: dict[str, SceneGT],
                metrics: dict, threshold: float) -> dict:
    """Official scoring of the written logs: over the whole benchmark (missing pairs fail) and over the
    evaluated pairs only, which must reproduce the inline recall."""
    keep = ("registration_recall", "rre", "rte", "pairs", "counted_pairs", "successes", "missing")
    out = {}
    with tempfile.TemporaryDirectory(prefix="hybridpoint-gt-") as tmp:
        _write_gt_subset(Path(tmp), records, gt)
        for name, folder in folders.items():
            full = evaluate_logs(gt_dir, folder, rmse_threshold=threshold)
            subset = evaluate_logs(tmp, folder, rmse_threshold=threshold)
            inline = metrics[name]["registration_recall"]
            agrees = subset["successes"] == metrics[name]["successes"] and (
                inline is None or np.isclose(subset["registration_recall"], inline, rtol=0, atol=1e-12))
            if not agrees:
                warnings.warn(f"{name}: recall of the written logs ({subset['registration_recall']}) differs from "
                              f"the inline recall ({inline})", stacklevel=3)
            out[name] = {"benchmark": {k: full[k] for k in keep}, "evaluated_pairs": {k: subset[k] for k in keep},
                         "agrees_with_inline": bool(agrees)}
    return out


# ------------------------------------------------------------------------------------------------ runner


def _default_gt_dir(benchmark: str, metadata_pkl: Path) -> Path | None:
    """GeoTransformer's layout: ``metadata/benchmarks/<benchmark>/<scene>/gt.log`` next to the pickle."""
    candidate = metadata_pkl.parent / "benchmarks" / benchmark
    return candidate if candidate.is_dir() else None


def evaluate_benchmark(model: torch.nn.Module, benchmark: str, data_root: str | os.PathLike,
                       metadata_pkl: str | os.PathLike, output_dir: str | os.PathLike,
                       gt_dir: str | os.PathLike | None = None, num_correspondences: int | None = None,
                       ransac: bool = False, ransac_iterations: int = 1000, max_pairs: int | None = None,
                       progress: bool = True) -> dict:
    """Register and score every pair of a benchmark; write est.log files, summary.json and table.md.

    Args:
        model: from :func:`hybridpoint.api.load_model` (eval mode); its ``cfg.eval`` gives the thresholds.
        benchmark: ``3DMatch``, ``3DLoMatch`` or ``KITTI`` (case-insensitive).
        data_root: folder the metadata paths are relative to; metadata_pkl: the pair list.
        output_dir: results go to ``output_dir/<benchmark>/``.
        gt_dir: official ``<scene>/gt.log, gt.info`` folder (3DMatch / 3DLoMatch); default
            ``<metadata folder>/benchmarks/<benchmark>`` when it exists. Without it there is no official recall.
        num_correspondences: keep the top-N correspondences by score for IR, FMR and RANSAC (the paper: 1000);
            default ``cfg.eval.num_correspondences``.
        ransac: also estimate with RANSAC (``ransac_iterations``) over the same correspondences.
        max_pairs: evaluate only the first N pairs of the metadata.
        progress: tqdm bar on stderr (rank 0 only).

    Returns:
        the summary (also ``summary.json``): ``metrics`` (``inlier_ratio``, ``feature_matching_recall`` and per
        estimator ``registration_recall, rre, rte, rmse_recall, ...``; fractions, degrees, metres),
        ``per_scene``, ``runtime`` (mean seconds), ``logs`` (official scoring of the written files, rank 0,
        3DMatch-type with gt), ``pairs`` (per-pair records, estimated transforms included).
    """
    from tqdm import tqdm

    benchmark = canonical_benchmark(benchmark)
    cfg: Config = model.cfg
    if num_correspondences is None:
        num_correspondences = cfg.eval.num_correspondences
    for value, what in ((num_correspondences, "num_correspondences"), (max_pairs, "max_pairs"),
                        (ransac_iterations, "ransac_iterations")):
        if value is not None and value < 1:
            raise ConfigError(f"{what} must be a positive integer, got {value}")
    metadata_pkl = Path(metadata_pkl)
    pairs = load_pairs(benchmark, data_root, metadata_pkl)[:max_pairs]
    absent = [p for pair in pairs for p in (pair.ref_path, pair.src_path) if not p.is_file()]
    if absent:
        raise FileFormatError(f"{absent[0]}: point cloud of the metadata not found ({len(absent)} missing)")
    kitti = _is_kitti(benchmark)
    gt_dir = None if kitti else (Path(gt_dir) if gt_dir is not None else _default_gt_dir(benchmark, metadata_pkl))
    gt = load_gt(gt_dir, sorted({p.scene for p in pairs})) if gt_dir is not None else None

    rank, world = dist_info()
    mine = pairs[rank::world]
    bar = tqdm(mine, desc=benchmark, unit="pair", file=sys.stderr, disable=None if progress and rank == 0 else True)
    records = [evaluate_pair(model, pair, kitti, num_correspondences, ransac, ransac_iterations) for pair in bar]
    if world > 1:
        records = sorted(gather_objects(records), key=lambda r: r["index"])

    summary = summarize(benchmark, records, cfg, gt)
    summary.update(num_correspondences=num_correspondences, world_size=world, gt_dir=gt_dir,
                   ransac_iterations=ransac_iterations if ransac else None)
    if rank != 0:
        return _json_ready({**summary, "pairs": records})
    bench_dir = Path(output_dir) / benchmark
    bench_dir.mkdir(parents=True, exist_ok=True)
    if not kitti:
        folders = write_est_logs(bench_dir, records, gt)
        if gt is not None:
            summary["logs"] = _score_logs(gt_dir, folders, records, gt, summary["metrics"], cfg.eval.rmse_threshold)
    summary = _json_ready({**summary, "pairs": records})
    with atomic_write(bench_dir / "summary.json", "w") as f:
        json.dump(summary, f, indent=1)
    with atomic_write(bench_dir / "table.md", "w") as f:
        f.write(format_tables([summary]))
    write_combined_tables(Path(output_dir))
    return summary


# ------------------------------------------------------------------------------------------------ command


def evaluate_command(
    benchmark: Annotated[str, typer.Option("--benchmark", "-b", help="3DMatch, 3DLoMatch or KITTI.")],
    data: Annotated[Path, typer.Option("--data", help="Folder the metadata's point-cloud paths are relative to.")],
    metadata: Annotated[Path, typer.Option("--metadata", help="Metadata pickle (e.g. metadata/3DMatch.pkl).")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Results folder (est.log, summary.json, "
                                         "table.md under <output>/<benchmark>/).")],
    weights: Annotated[Optional[Path], typer.Option("--weights", "-w", help="Checkpoint (.pth.tar or "
                                                    ".safetensors); default: the shipped indoor model (outdoor for "
                                                    "KITTI).")] = None,
    config: Annotated[Optional[str], typer.Option("--config", "-c", help="Preset name or config.json.")] = None,
    device: Annotated[Optional[str], typer.Option("--device", help="cpu, cuda, cuda:1 ...")] = None,
    gt_dir: Annotated[Optional[Path], typer.Option("--gt-dir", help="Official <scene>/gt.log, gt.info folder "
                                                   "(default: <metadata folder>/benchmarks/<benchmark>).")] = None,
    num_correspondences: Annotated[Optional[int], typer.Option(
        "--num-correspondences", "-n", help="Keep the top-N correspondences (the paper: 1000).")] = None,
    ransac: Annotated[bool, typer.Option("--ransac", help="Also estimate with RANSAC (pose2).")] = False,
    ransac_iterations: Annotated[int, typer.Option("--ransac-iterations", help="RANSAC hypotheses.")] = 1000,
    max_pairs: Annotated[Optional[int], typer.Option("--max-pairs", help="Only the first N pairs.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON (without the per-pair "
                                           "records, which are in summary.json).")] = False,
) -> None:
    """Evaluate a model on 3DMatch / 3DLoMatch / KITTI with the paper's protocol; print the tables.

    Example: hybridpoint evaluate --benchmark 3DMatch --data 3DMatch/data --metadata 3DMatch/metadata/3DMatch.pkl -o out -n 1000

    Several GPUs: torchrun --nproc_per_node 4 -m hybridpoint.cli evaluate ... (rank 0 writes and prints).
    """
    from ..api import load_model

    benchmark = canonical_benchmark(benchmark)
    for path, what in ((data, "data folder"), (metadata, "metadata file"), (gt_dir, "ground-truth folder"),
                       (weights, "weights file")):
        if path is not None and not Path(path).exists():
            raise FileFormatError(f"{path}: {what} does not exist")
    started = False
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:  # under torchrun: each worker on its own GPU (or CPU, gloo)
        ctx = setup(device=device)
        device, started = str(ctx.device), ctx.owns_group
    try:
        rank = dist_info()[0]
        if weights is None and config is None:  # the shipped model made for the benchmark's kind of scan
            config = "outdoor" if _is_kitti(benchmark) else "indoor"
        model = load_model(weights, config, device)
        summary = evaluate_benchmark(model, benchmark, data, metadata, output, gt_dir=gt_dir,
                                     num_correspondences=num_correspondences, ransac=ransac,
                                     ransac_iterations=ransac_iterations, max_pairs=max_pairs)
    finally:
        if started:
            cleanup()
    if rank != 0:
        return
    if json_out:
        typer.echo(json.dumps({k: v for k, v in summary.items() if k != "pairs"}))
    else:
        typer.echo(format_tables([summary]), nl=False)
        typer.echo(f"results in {Path(output) / benchmark}", err=True)
