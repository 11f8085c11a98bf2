"""The ``hybridpoint`` command line. Results go to stdout, logs to stderr.

Exit codes: 0 success, 1 registration ran but failed its own checks, 2 user error (bad file, bad option).
"""

from __future__ import annotations

import csv
import json
import logging
import sys
import warnings
from pathlib import Path
from typing import Optional

import typer

from .errors import HybridPointError
from .evaluation.benchmark import evaluate_command

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Register partially overlapping 3D point clouds with HybridPoint.")
log = logging.getLogger("hybridpoint")

WeightsOpt = typer.Option(None, "--weights", "-w", help="Checkpoint: official .pth.tar or our .safetensors "
                          "(default: the shipped model).")
ConfigOpt = typer.Option(None, "--config", "-c", help="Preset name (3dmatch, kitti, geotransformer-3dmatch, ...) "
                         "or a config.json.")
ModelOpt = typer.Option(None, "--model", "-m", help="Shipped model: indoor or outdoor (default: chosen from the "
                        "clouds' extent, outdoor for 30-1000 m scenes).")
DeviceOpt = typer.Option(None, "--device", help="cpu, cuda, cuda:1 ... (default: CUDA when available).")
ScaleOpt = typer.Option(1.0, "--scale", help="Multiply coordinates by this first (0.001 for millimetres).")
RefineOpt = typer.Option("gicp", "--refine", help="Local refinement after the model: gicp (default), icp "
                         "(point-to-plane) or none (the model's transform as is).")


def _fail(message: str, code: int = 2) -> None:
    typer.echo(f"hybridpoint: error: {message}", err=True)
    raise typer.Exit(code)


def _model(weights, config, model_name, device):
    """The model to run; None lets ``register`` pick the shipped model that fits each pair."""
    from .api import load_model, shipped_model

    if model_name is not None:
        if model_name not in ("indoor", "outdoor"):
            _fail(f"unknown model '{model_name}' (use indoor or outdoor)")
        if weights is None:
            return shipped_model(model_name, device)
    if weights is None and config is None:
        return None
    return load_model(weights=weights, config=config, device=device)


def _write_transform(path: Path, result) -> None:
    from .data.io import write_transform

    if path.suffix == ".log":  # a one-pair 3DMatch-style trajectory: fragment 1 (src) into fragment 0 (ref)
        from .evaluation.logs import LogEntry, write_log

        write_log(path, [LogEntry(0, 1, 2, result.transform)])
        return
    extra = {k: v for k, v in result.to_dict().items() if k not in ("transform", "convention")}
    write_transform(path, result.transform, extra=extra if path.suffix == ".json" else None)


@app.command()
def register(
    src: Path = typer.Argument(..., help="Source cloud (moved onto the reference)."),
    ref: Path = typer.Argument(..., help="Reference (target) cloud."),
    weights: Optional[Path] = WeightsOpt,
    config: Optional[str] = ConfigOpt,
    model: Optional[str] = ModelOpt,
    device: Optional[str] = DeviceOpt,
    scale: float = ScaleOpt,
    output: Optional[Path] = typer.Option(None, "--output", "-o", help="Write the 4x4 transform (.txt, .npy, .json, "
                                          "or a 3DMatch-style .log)."),
    picture: Optional[Path] = typer.Option(None, "--picture", help="Write a before/after PNG."),
    estimator: str = typer.Option("lgr", help="lgr (default) or ransac over the same correspondences."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON result instead of the matrix."),
    refine: str = RefineOpt,
) -> None:
    """Register SRC onto REF and print the transform that maps SRC into REF.

    Example: hybridpoint register scan2.ply scan1.ply -o T.txt --picture aligned.png
    """
    from .api import register as run_register

    refine_to = _refine(refine)
    net = _model(weights, config, model, device)
    result = run_register(src, ref, net, scale=scale, estimator=estimator, device=device, refine=refine_to)
    if output is not None:
        _write_transform(output, result)
    if picture is not None:
        _picture(src, ref, result, picture, scale)
    if as_json:
        typer.echo(json.dumps({"src": str(src), "ref": str(ref), **result.to_dict()}))
    else:
        for row in result.transform:
            typer.echo(" ".join(f"{v: .8f}" for v in row))
        typer.echo(f"{len(result.corr_scores)} correspondences, fitness {result.fitness:.3f} / inlier_rmse "
                   f"{result.inlier_rmse:.4g} at {result.max_correspondence_distance:g}, {_refined(result)}, "
                   f"{result.timings.get('total', 0):.2f} s", err=True)
    if not result.success:
        typer.echo(f"hybridpoint: registration failed: {result.message}", err=True)
        raise typer.Exit(1)


def _refine(name: str) -> str | None:
    if name.lower() == "none":
        return None
    if name not in ("gicp", "icp"):
        _fail(f"unknown --refine '{name}' (use gicp, icp or none)")
    return name


def _refined(result) -> str:
    r = result.refinement
    if r is None:
        return "not refined"
    return f"refined ({r['method']})" if r["accepted"] else f"{r['method']} refinement not kept (worse fit)"


def _picture(src, ref, result, path: Path, scale: float) -> None:
    from .data.io import as_points
    from .visualization.plots import plot_alignment

    plot_alignment(as_points(ref, "ref"), as_points(src, "src"), result.transform, path,
                   title=f"{Path(str(src)).name} → {Path(str(ref)).name}")


def _read_pairs(pairs: Path) -> list[dict]:
    """A CSV with columns ref,src[,transform] or a folder of scans (each registered onto the previous one)."""
    from .data.io import POINT_READ_FORMATS

    if pairs.is_dir():
        files = sorted(p for p in pairs.iterdir() if p.suffix.lower() in POINT_READ_FORMATS)
        if len(files) < 2:
            raise HybridPointError(f"{pairs}: needs at least two point-cloud files to form pairs")
        return [{"ref": str(a), "src": str(b)} for a, b in zip(files[:-1], files[1:])]
    try:
        with open(pairs, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise HybridPointError(f"{pairs}: cannot read the pair list ({exc.strerror})") from None
    if not rows or not {"ref", "src"} <= set(rows[0]):
        raise HybridPointError(f"{pairs}: a pair CSV needs a header with columns 'ref' and 'src'")
    for row in rows:
        for key in ("ref", "src"):
            p = Path(row[key])
            row[key] = str(p if p.is_absolute() else pairs.parent / p)
    return rows


@app.command("register-many")
def register_many(
    pairs: Path = typer.Argument(..., help="CSV with columns ref,src (relative to the CSV) or a folder of scans."),
    output: Path = typer.Option(..., "--output", "-o", help="JSON-lines results; existing lines are kept (resume)."),
    log: Optional[Path] = typer.Option(None, "--log", help="Also write all transforms as a 3DMatch-style .log "
                                       "(files numbered in order of first appearance)."),
    weights: Optional[Path] = WeightsOpt,
    config: Optional[str] = ConfigOpt,
    model: Optional[str] = ModelOpt,
    device: Optional[str] = DeviceOpt,
    scale: float = ScaleOpt,
    refine: str = RefineOpt,
) -> None:
    """Register many pairs with one model, one JSON line per pair; rerun to resume after an interruption.

    Example: hybridpoint register-many pairs.csv -o results.jsonl
    """
    from tqdm import tqdm

    from .api import register as run_register

    refine_to = _refine(refine)
    rows = _read_pairs(pairs)
    done = set()
    if output.exists():
        for line in output.read_text().splitlines():
            try:
                rec = json.loads(line)
                done.add((rec["ref"], rec["src"]))
            except (json.JSONDecodeError, KeyError):
                continue
    net = _model(weights, config, model, device)
    ok = failed = errors = 0
    with open(output, "a") as out:
        for row in tqdm(rows, desc="pairs", unit="pair", file=sys.stderr):
            if (row["ref"], row["src"]) in done:
                continue
            try:
                result = run_register(row["src"], row["ref"], net, scale=scale, device=device,
                                      refine=refine_to)
                rec = {"ref": row["ref"], "src": row["src"], **result.to_dict()}
                ok += result.success
                failed += not result.success
            except HybridPointError as exc:
                rec = {"ref": row["ref"], "src": row["src"], "success": False, "error": str(exc)}
                errors += 1
            line = json.dumps(rec)
            out.write(line + "\n")
            out.flush()
            typer.echo(line)
    if log is not None:
        _write_pairs_log(log, output)
    typer.echo(f"{ok} registered, {failed} failed, {errors} errors, {len(done)} already done (skipped)", err=True)


def _write_pairs_log(path: Path, results: Path) -> None:
    import numpy as np

    from .evaluation.logs import LogEntry, write_log

    records = [json.loads(line) for line in results.read_text().splitlines() if line.strip()]
    ids: dict[str, int] = {}
    for rec in records:
        for key in ("ref", "src"):
            ids.setdefault(rec[key], len(ids))
    entries = [LogEntry(ids[r["ref"]], ids[r["src"]], len(ids), np.array(r["transform"]))
               for r in records if "transform" in r]
    write_log(path, entries)


@app.command()
def visualize(
    src: Path = typer.Argument(..., help="Source cloud."),
    ref: Path = typer.Argument(..., help="Reference cloud."),
    transform: Optional[Path] = typer.Option(None, "--transform", "-t", help="4x4 transform (src→ref); "
                                             "default: register now."),
    output: Optional[Path] = typer.Option(None, "--output", "-o", help="Before/after PNG."),
    correspondences: Optional[Path] = typer.Option(None, "--correspondences", help="Correspondence PNG."),
    html: Optional[Path] = typer.Option(None, "--html", help="One self-contained interactive HTML file."),
    show: bool = typer.Option(False, "--show", help="Open an interactive Open3D window."),
    weights: Optional[Path] = WeightsOpt,
    config: Optional[str] = ConfigOpt,
    model: Optional[str] = ModelOpt,
    device: Optional[str] = DeviceOpt,
    scale: float = ScaleOpt,
) -> None:
    """Pictures of a registration: before/after PNG, correspondences, interactive HTML.

    Example: hybridpoint visualize src.ply ref.ply --html result.html -o aligned.png
    """
    from .data.io import as_points, read_transform

    if not any([output, correspondences, html, show]):
        _fail("nothing to do: give --output, --correspondences, --html or --show")
    ref_pts, src_pts = as_points(ref, "ref"), as_points(src, "src")
    result = None
    if transform is not None and correspondences is None and html is None:
        T = read_transform(transform)
    else:
        from .api import register as run_register

        result = run_register(src, ref, _model(weights, config, model, device), scale=scale, device=device)
        T = read_transform(transform) if transform is not None else result.transform
    inliers = result.inlier_mask if result is not None else None
    if output is not None:
        from .visualization.plots import plot_alignment

        typer.echo(str(plot_alignment(ref_pts, src_pts, T, output)))
    if correspondences is not None:
        from .visualization.plots import plot_correspondences

        typer.echo(str(plot_correspondences(ref_pts, src_pts, result.ref_corr_points, result.src_corr_points,
                                            correspondences, inlier_mask=inliers)))
    if html is not None:
        from .visualization.html import write_html

        kwargs = {}
        if result is not None:
            kwargs = dict(ref_corr=result.ref_corr_points, src_corr=result.src_corr_points, inlier_mask=inliers,
                          ref_nodes=result.ref_nodes, src_nodes=result.src_nodes,
                          ref_num_salient=result.num_salient[0], src_num_salient=result.num_salient[1])
        typer.echo(str(write_html(html, ref_pts, src_pts, T, **kwargs)))
    if show:
        from .visualization.viewer import show as show_window

        show_window(ref_pts, src_pts, T)


@app.command()
def inspect(
    cloud: Path = typer.Argument(..., help="A point cloud."),
    config: str = typer.Option("3dmatch", "--config", "-c", help="Preset or config.json (sampler constants)."),
    output: Optional[Path] = typer.Option(None, "--output", "-o", help="Coloured .ply of the nodes "
                                          "(red salient, blue non-salient)."),
    picture: Optional[Path] = typer.Option(None, "--picture", help="PNG of the nodes over the cloud."),
    scale: float = ScaleOpt,
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """The hybrid nodes of one cloud: how many salient and non-salient points, as a .ply and a picture.

    Example: hybridpoint inspect scan.ply -o nodes.ply --picture nodes.png
    """
    import numpy as np

    from .api import prepare_cloud
    from .config import get_config
    from .data.hybrid import cloud_nodes

    cfg = get_config(config)
    pts, offset = prepare_cloud(cloud, str(cloud), cfg, "auto", scale)
    nodes, num_salient, num_grid = cloud_nodes(pts, cfg)
    nodes64 = nodes.astype(np.float64) + offset
    if output is not None:
        from .data.io import write_points

        colors = np.zeros((len(nodes), 3), dtype=np.uint8)
        colors[:num_salient] = (220, 30, 30)
        colors[num_salient:] = (30, 80, 220)
        write_points(output, nodes64 / scale, colors=colors)
    if picture is not None:
        from .visualization.plots import plot_nodes

        plot_nodes(pts.astype(np.float64) + offset, nodes64, num_salient, picture, title=cloud.name)
    info = {"cloud": str(cloud), "points": int(len(pts)), "superpoints": int(num_grid), "nodes": int(len(nodes)),
            "salient": int(num_salient), "nonsalient": int(len(nodes) - num_salient), "mode": cfg.sampler.node_mode}
    if as_json:
        typer.echo(json.dumps(info))
    else:
        typer.echo(f"{info['points']} points → {info['nodes']} {info['mode']} nodes: {info['salient']} salient, "
                   f"{info['nonsalient']} non-salient ({info['superpoints']} grid superpoints)")


app.command("evaluate")(evaluate_command)


@app.command("evaluate-logs")
def evaluate_logs(
    gt_dir: Path = typer.Argument(..., help="Benchmark folder with <scene>/gt.log and gt.info."),
    est_dir: Path = typer.Argument(..., help="Folder with <scene>/est.log."),
    rmse_threshold: float = typer.Option(0.2, help="RMSE threshold (m) of the official criterion."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """Official 3DMatch-style registration recall of est.log files against gt.log / gt.info (no clouds needed).

    Example: hybridpoint evaluate-logs benchmarks/3DMatch results/3DMatch --json
    """
    from .evaluation.logs import evaluate_logs as score

    summary = score(gt_dir, est_dir, rmse_threshold=rmse_threshold)
    if as_json:
        typer.echo(json.dumps(summary))
        return
    for scene, rec in summary["per_scene"].items():
        typer.echo(f"{scene:45s} RR {100 * rec['registration_recall']:6.2f} %  ({rec['pairs']} pairs)")
    typer.echo(f"{'mean over scenes':45s} RR {100 * summary['registration_recall']:6.2f} %")


@app.command()
def train(
    dataset: str = typer.Option(..., "--dataset", "-d", help="3dmatch, kitti, csv, synthetic-indoor or "
                                "synthetic-outdoor."),
    root: Path = typer.Option(..., "--root", help="Dataset root (3dmatch: with data/ and metadata/; kitti: with "
                              "downsampled/), the pairs CSV, or the synthetic cache folder."),
    output: Path = typer.Option(..., "--output", "-o", help="Run folder: checkpoints, history.jsonl, TensorBoard."),
    config: Optional[str] = ConfigOpt,
    train_metadata: str = typer.Option("train", help="Training pair pickle or split name."),
    val_metadata: Optional[str] = typer.Option(None, help="Validation pair pickle or split name."),
    epochs: Optional[int] = typer.Option(None, help="Epochs (default: the preset's, 40 / 160)."),
    batch_size: Optional[int] = typer.Option(None, help="Pairs per step (the reference: 1)."),
    accumulation_steps: Optional[int] = typer.Option(None, help="Gradient accumulation steps."),
    workers: int = typer.Option(2, help="DataLoader worker processes (the pyramid and sampler run there)."),
    checkpoint_every: Optional[int] = typer.Option(None, help="Also checkpoint every N steps."),
    max_steps: Optional[int] = typer.Option(None, help="Stop (with a checkpoint) after N steps."),
    num_pairs: int = typer.Option(2000, help="synthetic-*: number of training pairs."),
    resume: bool = typer.Option(False, "--resume", help="Continue exactly from the last checkpoint."),
    deterministic: bool = typer.Option(False, "--deterministic", help="Deterministic algorithms (bitwise resume)."),
    seed: Optional[int] = typer.Option(None, help="Seed (default: the preset's)."),
    device: Optional[str] = DeviceOpt,
) -> None:
    """Train a model (Adam, StepLR, the paper's losses), resumable; several GPUs/processes with torchrun.

    Example: hybridpoint train -d 3dmatch --root data/3DMatch -o runs/3dmatch --val-metadata val
    Several GPUs: torchrun --nproc_per_node 2 -m hybridpoint.training.distributed --dataset 3dmatch --root ... --out ...
    """
    from .training.distributed import DATASETS
    from .training.distributed import main as train_main

    if dataset not in DATASETS:
        _fail(f"unknown dataset '{dataset}' (choose from: {', '.join(DATASETS)})")
    argv = ["--dataset", dataset, "--root", str(root), "--out", str(output), "--train-metadata", train_metadata,
            "--workers", str(workers), "--num-pairs", str(num_pairs)]
    for flag, value in (("--config", config), ("--val-metadata", val_metadata), ("--epochs", epochs),
                        ("--batch-size", batch_size), ("--accumulation-steps", accumulation_steps),
                        ("--checkpoint-every", checkpoint_every), ("--max-steps", max_steps), ("--seed", seed),
                        ("--device", device)):
        if value is not None:
            argv += [flag, str(value)]
    argv += ["--resume"] * resume + ["--deterministic"] * deterministic
    train_main(argv)


@app.command()
def info(as_json: bool = typer.Option(False, "--json", help="Print JSON.")) -> None:
    """Version, device, shipped models and presets."""
    import torch

    from . import __version__
    from .config import preset_names
    from .weights import available_models

    data = {"version": __version__, "torch": torch.__version__,
            "device": "cuda" if torch.cuda.is_available() else "cpu",
            "cuda_devices": torch.cuda.device_count(), "threads": torch.get_num_threads(),
            "models": available_models(), "presets": preset_names()}
    if as_json:
        typer.echo(json.dumps(data))
        return
    typer.echo(f"hybridpoint {data['version']} (torch {data['torch']}, device {data['device']}, "
               f"{data['threads']} threads)")
    typer.echo("models: " + ", ".join(f"{k} ({'installed' if v else 'not installed'})"
                                       for k, v in data["models"].items()))
    typer.echo("presets: " + ", ".join(data["presets"]))


def main(argv: list[str] | None = None) -> None:
    """Entry point: the project's typed errors become one-line messages with exit code 2."""
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    warnings.showwarning = lambda msg, *a, **k: typer.echo(f"hybridpoint: warning: {msg}", err=True)
    from .runtime import tune_allocator

    tune_allocator()  # a short-lived process: keep freed buffers for reuse (~15 % faster on small machines)
    try:
        app(args=argv)  # standalone: usage errors print a message and exit 2, typer.Exit gives its code
    except HybridPointError as exc:
        typer.echo(f"hybridpoint: error: {exc}", err=True)
        sys.exit(2)

if __name__ == "__main__":
    main()
