"""The ``hybridpoint`` command line. Results go to stdout, logs to stderr.

Exit codes: 0 success; 1 a registration ran but failed its own checks; 2 a user error (bad file, bad option; a
one-line message, nothing done); 3 ``register-many``: some rows errored (they are retried on the next run).

Importing this module does not import torch: every command imports what it needs when it runs, so that
``hybridpoint --help`` and ``--version`` answer at once.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import re
import sys
import warnings
from pathlib import Path
from typing import Any, Optional

import typer

from .errors import HybridPointError

EXIT_CODES = ("Exit codes: 0 success, 1 a registration ran but failed its own checks, 2 a user error (one line, "
              "nothing done), 3 register-many: some rows errored (rerun to retry them).")
app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False)
log = logging.getLogger("hybridpoint")


def _version(value: bool) -> None:
    if value:
        from . import __version__

        typer.echo(f"hybridpoint {__version__}")
        raise typer.Exit()


@app.callback(help=f"Register partially overlapping 3D point clouds with HybridPoint. {EXIT_CODES}")
def _root(version: bool = typer.Option(False, "--version", is_eager=True, callback=_version,
                                       help="Print the version and exit.")) -> None:
    pass


WeightsOpt = typer.Option(None, "--weights", "-w", help="Checkpoint: official .pth.tar or our .safetensors "
                          "(default: the shipped model).")
ConfigOpt = typer.Option(None, "--config", "-c", help="Preset name (3dmatch, kitti, geotransformer-3dmatch, ...) "
                         "or a config.json.")
ModelOpt = typer.Option(None, "--model", "-m", help="Shipped model: indoor or outdoor (default: chosen from the "
                        "clouds' extent, outdoor for 30-1000 m scenes).")
DeviceOpt = typer.Option(None, "--device", help="cpu, cuda, cuda:1 ... (default: CUDA when available).")
ScaleOpt = typer.Option(1.0, "--scale", help="Multiply coordinates by this first (0.001 for millimetres).")
RotationSearchOpt = typer.Option(
    None, "--rotation-search", help="auto (default, or $HYBRIDPOINT_ROTATION_SEARCH): when the first pass is not "
    "confident, also try the source turned (any rotation indoors, turns about the vertical outdoors) and keep the most "
    "confident; "
    "on: always; off: one pass (the paper).")
MaxPassesOpt = typer.Option(None, "--max-passes", min=1, help="A rotation search's most network passes, the first "
                            "included (default 24 with plane-frame seeds, else 48); more finds more low-overlap "
                            "pairs, at ~0.3-0.5 s a pass.")


def _finite_seconds(value: Optional[float]) -> Optional[float]:
    if value is not None and not math.isfinite(value):
        raise typer.BadParameter(f"must be a finite number of seconds, got {value}")
    return value


SearchTimeOpt = typer.Option(None, "--search-time-limit", min=0.001, metavar="SECONDS", callback=_finite_seconds,
                             help="Stop a rotation search before a pass would end past this many seconds (default: "
                             "no limit, so answers do not depend on the machine's speed).")
RefineOpt = typer.Option("gicp", "--refine", help="Local refinement after the model: gicp (default), icp "
                         "(point-to-plane) or none (the model's transform as is).")

TRANSFORM_OUTPUTS = (".txt", ".npy", ".json", ".log")


def _fail(message: str, code: int = 2) -> None:
    typer.echo(f"hybridpoint: error: {message}", err=True)
    raise typer.Exit(code)


# ------------------------------------------------------------------------------- checks before any work


def _check_output(path: Optional[Path], what: str, suffixes: tuple[str, ...]) -> None:
    """An output file we can write: a known extension, an existing parent folder, not a folder itself."""
    if path is None:
        return
    if path.is_dir():
        _fail(f"{path}: {what} is a directory; name a file (e.g. {path / ('out' + suffixes[0])})")
    if path.suffix.lower() not in suffixes:
        _fail(f"{path}: {what} must end in {', '.join(suffixes)}")
    if not path.parent.is_dir():
        _fail(f"{path}: {what} folder {path.parent} does not exist (create it first)")
    if path.exists() and not os.access(path, os.W_OK):
        _fail(f"{path}: {what} is not writable")
    if not os.access(path.parent, os.W_OK | os.X_OK):  # the atomic write creates its temporary file there
        _fail(f"{path}: {what} folder {path.parent} is not writable")


def _check_plotly() -> None:
    try:
        import plotly.graph_objects  # noqa: F401
    except ImportError:
        _fail("--html needs plotly, which is not installed: pip install plotly (or hybridpoint[html])")


def _check_open3d() -> None:
    try:
        import open3d  # noqa: F401
    except ImportError:
        _fail("--show needs Open3D, which is not installed: pip install open3d-cpu (or open3d), or use --html / "
              "--output")


def _check_device(device: Optional[str]) -> None:
    """A device torch knows and this machine has (a mistyped or absent GPU is a user error, not a traceback)."""
    if device is None:
        return
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        _fail(f"unknown device '{device}' (use cpu, cuda or cuda:N)")
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            _fail(f"--device {device}: CUDA is not available on this machine (use --device cpu)")
        if dev.index is not None and dev.index >= count:
            _fail(f"--device {device}: this machine has {count} CUDA device(s) (cuda:0 ... cuda:{count - 1})")
    elif dev.type not in ("cpu", "mps"):
        _fail(f"unsupported device '{device}' (use cpu, cuda or cuda:N)")


# ------------------------------------------------------------------------------------------ models


def _check_model_choice(weights, config, model_name) -> None:
    """``--model`` names a shipped model: with ``--weights`` or ``--config`` one of them would be dropped."""
    if model_name is not None and (weights is not None or config is not None):
        _fail(f"--model {model_name} names a shipped model; it cannot be combined with "
              f"{'--weights' if weights is not None else '--config'}")


def _model(weights, config, model_name, device):
    """The model to run; None lets ``register`` pick the shipped model that fits each pair."""
    from .api import load_model, shipped_model

    if model_name is not None:
        if model_name not in ("indoor", "outdoor"):
            _fail(f"unknown model '{model_name}' (use indoor or outdoor)")
        _check_model_choice(weights, config, model_name)
        return shipped_model(model_name, device)
    if weights is None and config is None:
        return None
    return load_model(weights=weights, config=config, device=device)


def _write_transform(path: Path, result) -> None:
    from .data.io import write_transform

    suffix = path.suffix.lower()
    if suffix == ".log":  # a one-pair 3DMatch-style trajectory: fragment 1 (src) into fragment 0 (ref)
        from .evaluation.logs import LogEntry, write_log

        write_log(path, [LogEntry(0, 1, 2, result.transform)])
        return
    extra = {k: v for k, v in result.to_dict().items() if k not in ("transform", "convention")}
    write_transform(path, result.transform, extra=extra if suffix == ".json" else None)


@app.command(epilog=EXIT_CODES)
def register(
    src: Path = typer.Argument(..., help="Source cloud (moved onto the reference)."),
    ref: Path = typer.Argument(..., help="Reference (target) cloud."),
    weights: Optional[Path] = WeightsOpt,
    config: Optional[str] = ConfigOpt,
    model: Optional[str] = ModelOpt,
    device: Optional[str] = DeviceOpt,
    scale: float = ScaleOpt,
    output: Optional[Path] = typer.Option(None, "--output", "-o", help="Write the 4x4 transform (.txt, .npy, .json, "
                                          "or a 3DMatch-style .log); the folder must exist."),
    picture: Optional[Path] = typer.Option(None, "--picture", help="Write a before/after .png (the folder must "
                                           "exist)."),
    estimator: str = typer.Option("lgr", help="lgr (default) or ransac over the same correspondences."),
    rotation_search: Optional[str] = RotationSearchOpt,
    max_passes: Optional[int] = MaxPassesOpt,
    search_time_limit: Optional[float] = SearchTimeOpt,
    as_json: bool = typer.Option(False, "--json", help="Print a JSON result instead of the matrix."),
    refine: str = RefineOpt,
) -> None:
    """Register SRC onto REF and print the transform that maps SRC into REF.

    Example: hybridpoint register scan2.ply scan1.ply -o T.txt --picture aligned.png
    """
    _check_output(output, "--output", TRANSFORM_OUTPUTS)
    _check_output(picture, "--picture", (".png",))
    _check_device(device)
    from .api import register as run_register

    refine_to = _refine(refine)
    net = _model(weights, config, model, device)
    result = run_register(src, ref, net, scale=scale, estimator=estimator, device=device, refine=refine_to,
                          rotation_search=rotation_search, max_passes=max_passes,
                          search_time_limit=search_time_limit)
    if output is not None:
        _write_transform(output, result)
    if picture is not None:
        _picture(src, ref, result, picture, scale)
    if as_json:
        typer.echo(json.dumps({"src": str(src), "ref": str(ref), **result.to_dict()}))
    else:
        for row in result.transform:
            typer.echo(" ".join(f"{v: .8f}" for v in row))
        searched = f", {result.num_hypotheses} orientations tried" if result.num_hypotheses > 1 else ""
        typer.echo(f"{len(result.corr_scores)} correspondences, fitness {result.fitness:.3f} / inlier_rmse "
                   f"{result.inlier_rmse:.4g} at {result.max_correspondence_distance:g}, {_refined(result)}, "
                   f"confidence {result.confidence:.2f}{searched}, {result.timings.get('total', 0):.2f} s", err=True)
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


# ------------------------------------------------------------------------------------------ register-many


def _canonical(path: str) -> str:
    """The absolute path with symlinks and ``..`` resolved: one spelling per file."""
    return os.path.realpath(path)


def _identity(path: str) -> Optional[tuple[int, int]]:
    """``(st_dev, st_ino)`` of an existing file: the same file under another name (hard link, bind mount)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _read_text(path: Path, what: str) -> str:
    try:
        data = path.read_bytes()
    except IsADirectoryError:
        raise HybridPointError(f"{path}: {what} is a directory") from None
    except OSError as exc:
        raise HybridPointError(f"{path}: cannot read the {what} ({exc.strerror})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise HybridPointError(f"{path}: the {what} is not UTF-8 text (byte 0x{data[exc.start]:02x} at offset "
                               f"{exc.start}); save it as UTF-8") from None
    if "\0" in text:
        raise HybridPointError(f"{path}: the {what} is a binary file, not text")
    return text


def _read_pairs(pairs: Path) -> list[dict]:
    """A CSV with columns ref,src[,transform] or a folder of scans (each registered onto the previous one).

    Paths come back canonical (absolute, symlinks resolved); relative ones are relative to the CSV's folder.
    """
    from .data.io import POINT_READ_FORMATS

    if pairs.is_dir():
        files = sorted(p for p in pairs.iterdir() if p.suffix.lower() in POINT_READ_FORMATS)
        if len(files) < 2:
            raise HybridPointError(f"{pairs}: needs at least two point-cloud files to form pairs")
        return [{"ref": _canonical(str(a)), "src": _canonical(str(b))} for a, b in zip(files[:-1], files[1:])]
    text = _read_text(pairs, "pair list")
    try:
        rows = list(csv.DictReader(text.splitlines()))
    except csv.Error as exc:
        raise HybridPointError(f"{pairs}: not a readable CSV ({exc})") from None
    if not rows or not {"ref", "src"} <= set(rows[0]):
        raise HybridPointError(f"{pairs}: a pair CSV needs a header with columns 'ref' and 'src'")
    for n, row in enumerate(rows, start=2):
        for key in ("ref", "src"):
            if not row.get(key):
                raise HybridPointError(f"{pairs}: line {n} has no '{key}' path")
            p = Path(row[key])
            row[key] = _canonical(str(p if p.is_absolute() else pairs.parent / p))
    return rows


class Results:
    """The JSON-lines output of ``register-many``, opened for one run.

    On open: a torn last line (no newline: the previous run was killed mid-write) is dropped, or kept with its
    newline when it is a whole record; any other line that is not a JSON object with ``ref`` and ``src`` is refused
    (not our file). Records that errored are dropped for the pairs of this run (they are retried), so no pair has
    two lines. Appends write one whole line per ``os.write``, then fsync: a kill leaves at most a torn last line,
    which the next open repairs.
    """

    def __init__(self, path: Path):
        self.path = path
        self.records: list[dict] = []
        self.torn = False
        if not path.exists():
            return
        text = _read_text(path, "results file")
        lines = text.split("\n")
        last = lines.pop()  # "" when the file ends with a newline
        for n, line in enumerate(lines, start=1):
            if line.strip():
                self.records.append(self._parse(line, n))
        if last.strip():
            self.torn = True
            try:
                self.records.append(self._parse(last, len(lines) + 1))
            except HybridPointError:
                pass

    def _parse(self, line: str, n: int) -> dict:
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            raise HybridPointError(f"{self.path}: line {n} is not JSON; not a register-many results file "
                                   "(choose another --output, or delete that line)") from None
        if not isinstance(rec, dict) or not isinstance(rec.get("ref"), str) or not isinstance(rec.get("src"), str):
            raise HybridPointError(f"{self.path}: line {n} is not a JSON object with 'ref' and 'src'; not a "
                                   "register-many results file (choose another --output)")
        return rec

    @staticmethod
    def keys(ref: str, src: str) -> list[tuple]:
        """The keys a pair is known by: canonical paths, and file identities when both files exist."""
        out: list[tuple] = [(_canonical(ref), _canonical(src))]
        ids = (_identity(ref), _identity(src))
        if None not in ids:
            out.append(ids)
        return out

    def prepare(self, rows: list[dict]) -> tuple[set, int]:
        """Rewrite the file when needed (torn line, errored records of ``rows``); the keys done and the number of
        errored rows to retry."""
        wanted = {k for row in rows for k in self.keys(row["ref"], row["src"])}
        kept, retried, done = [], 0, set()
        for rec in self.records:
            rec_keys = self.keys(rec["ref"], rec["src"])
            if "error" in rec and any(k in wanted for k in rec_keys):
                retried += 1
                continue
            kept.append(rec)
            if "error" not in rec:
                done.update(rec_keys)
        if self.torn or len(kept) != len(self.records):
            from .data.io import atomic_write

            with atomic_write(self.path, "w") as f:
                f.writelines(json.dumps(rec) + "\n" for rec in kept)
            self.records = kept
        return done, retried

    def append(self, rec: dict) -> str:
        line = json.dumps(rec)
        data = (line + "\n").encode("utf-8")
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        try:
            written = os.write(fd, data)
            while written < len(data):  # a short write (rare: signals, full disk) goes on where it stopped
                written += os.write(fd, data[written:])
            os.fsync(fd)
        finally:
            os.close(fd)
        self.records.append(rec)
        return line


class _Lock:
    """An exclusive, non-blocking ``flock`` on ``<output>.lock`` for the duration of a run."""

    def __init__(self, output: Path):
        self.path = Path(_canonical(str(output)) + ".lock")
        self.fd: Optional[int] = None

    def __enter__(self) -> "_Lock":
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock (documented)
            return self
        try:
            self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise HybridPointError(f"{self.path}: cannot create the lock file ({exc.strerror})") from None
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self.fd)
            self.fd = None
            raise HybridPointError(f"another register-many is writing {self.path.with_suffix('')} (it holds "
                                   f"{self.path}); wait for it to finish, or choose another --output") from None
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing releases the lock; the file stays (removing it would race)


@app.command("register-many", epilog=EXIT_CODES)
def register_many(
    pairs: Path = typer.Argument(..., help="CSV with columns ref,src (relative to the CSV) or a folder of scans."),
    output: Path = typer.Option(..., "--output", "-o", help="JSON-lines results (.jsonl); existing lines are kept "
                                "and their pairs skipped (resume); rows that errored are retried."),
    log: Optional[Path] = typer.Option(None, "--log", help="Also write all transforms as a 3DMatch-style .log "
                                       "(fragment ids from cloud_bin_N file names, else numbered in order of first "
                                       "appearance)."),
    weights: Optional[Path] = WeightsOpt,
    config: Optional[str] = ConfigOpt,
    model: Optional[str] = ModelOpt,
    device: Optional[str] = DeviceOpt,
    scale: float = ScaleOpt,
    refine: str = RefineOpt,
    rotation_search: Optional[str] = RotationSearchOpt,
    max_passes: Optional[int] = MaxPassesOpt,
    search_time_limit: Optional[float] = SearchTimeOpt,
) -> None:
    """Register many pairs with one model, one JSON line per pair; rerun to resume after an interruption.

    One run at a time per output (a second one is refused). Exit code 3 when some rows errored (a missing or
    unreadable file): fix them and rerun, only those rows run again. Exit code 1 when some registration failed
    its own checks.

    Example: hybridpoint register-many pairs.csv -o results.jsonl
    """
    if output.is_dir():
        _fail(f"{output}: --output is a directory; name a file (e.g. {output / 'results.jsonl'})")
    if not output.parent.is_dir():
        _fail(f"{output}: --output folder {output.parent} does not exist (create it first)")
    _check_output(log, "--log", (".log",))
    _check_device(device)
    refine_to = _refine(refine)
    rows = _read_pairs(pairs)
    with _Lock(output):
        results = Results(output)
        done, retried = results.prepare(rows)
        counts = _run_pairs(rows, results, done, weights, config, model, device, scale, refine_to, rotation_search,
                            max_passes, search_time_limit)
        if log is not None:
            _write_pairs_log(log, results.records)
    states = _states(results, rows)
    typer.echo(f"{counts['ok']} registered, {counts['failed']} failed, {counts['errors']} errors, {retried} retried, "
               f"{counts['skipped']} already done (skipped); results in {output}", err=True)
    if "error" in states:
        raise typer.Exit(3)
    if "failed" in states:
        raise typer.Exit(1)


def _run_pairs(rows: list[dict], results: Results, done: set, weights, config, model, device,
               scale: float, refine: str | None = "gicp", rotation_search: str | None = None,
               max_passes: int | None = None, search_time_limit: float | None = None) -> dict[str, int]:
    from tqdm import tqdm

    counts = dict(ok=0, failed=0, errors=0, skipped=0)
    todo = []
    for row in rows:
        keys = Results.keys(row["ref"], row["src"])
        if any(k in done for k in keys):
            counts["skipped"] += 1
        else:
            done.update(keys)  # a pair listed twice runs once
            todo.append(row)
    if not todo:
        return counts
    from .api import register as run_register

    net = _model(weights, config, model, device)
    for row in tqdm(todo, desc="pairs", unit="pair", file=sys.stderr, disable=None):
        try:
            result = run_register(row["src"], row["ref"], net, scale=scale, device=device, refine=refine,
                                  rotation_search=rotation_search, max_passes=max_passes,
                                  search_time_limit=search_time_limit)
            rec = {"ref": row["ref"], "src": row["src"], **result.to_dict()}
            counts["ok" if result.success else "failed"] += 1
        except HybridPointError as exc:
            rec = {"ref": row["ref"], "src": row["src"], "success": False, "error": str(exc)}
            counts["errors"] += 1
        typer.echo(results.append(rec))
    return counts


def _states(results: Results, rows: list[dict]) -> set[str]:
    """The states ('ok', 'failed', 'error') of this run's pairs, from their last records."""
    by_key: dict[tuple, str] = {}
    for rec in results.records:
        state = "error" if "error" in rec else ("ok" if rec.get("success", True) else "failed")
        by_key.update(dict.fromkeys(Results.keys(rec["ref"], rec["src"]), state))
    return {next((by_key[k] for k in Results.keys(row["ref"], row["src"]) if k in by_key), "error") for row in rows}


_FRAGMENT_ID = re.compile(r"cloud_bin_(\d+)$")


def _fragment_ids(paths: list[str]) -> Optional[dict[str, int]]:
    """Fragment ids parsed from ``cloud_bin_N`` file names, when every file has one and no two share it."""
    ids: dict[str, int] = {}
    for p in paths:
        m = _FRAGMENT_ID.search(Path(p).stem)
        if m is None:
            return None
        ids[p] = int(m.group(1))
    return ids if len(set(ids.values())) == len(ids) else None


def _write_pairs_log(path: Path, records: list[dict]) -> None:
    import numpy as np

    from .evaluation.logs import LogEntry, write_log

    paths = list(dict.fromkeys(r[key] for r in records for key in ("ref", "src")))
    ids = _fragment_ids(paths)
    if ids is None:
        ids = {p: i for i, p in enumerate(paths)}
        typer.echo(f"hybridpoint: {path}: file names are not all distinct cloud_bin_N, fragments renumbered 0..."
                   f"{len(ids) - 1} in order of first appearance", err=True)
    n = max(ids.values()) + 1 if ids else 0
    entries = [LogEntry(ids[r["ref"]], ids[r["src"]], n, np.array(r["transform"]))
               for r in records if "transform" in r]
    write_log(path, entries)


# ------------------------------------------------------------------------------------------ pictures


@app.command(epilog=EXIT_CODES)
def visualize(
    src: Path = typer.Argument(..., help="Source cloud."),
    ref: Path = typer.Argument(..., help="Reference cloud."),
    transform: Optional[Path] = typer.Option(None, "--transform", "-t", help="4x4 transform (src→ref); "
                                             "default: register now."),
    output: Optional[Path] = typer.Option(None, "--output", "-o", help="Before/after .png."),
    correspondences: Optional[Path] = typer.Option(None, "--correspondences", help="Correspondence .png."),
    html: Optional[Path] = typer.Option(None, "--html", help="One self-contained interactive .html file (needs "
                                        "plotly)."),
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
    if not any([output, correspondences, html, show]):
        _fail("nothing to do: give --output, --correspondences, --html or --show")
    _check_output(output, "--output", (".png",))
    _check_output(correspondences, "--correspondences", (".png",))
    _check_output(html, "--html", (".html",))
    if html is not None:
        _check_plotly()
    if show:
        _check_open3d()
    _check_device(device)
    from .data.io import as_points, read_transform

    ref_pts, src_pts = as_points(ref, "ref"), as_points(src, "src")
    result = None
    if transform is not None and correspondences is None and html is None:
        T = read_transform(transform)
    else:
        from .api import register as run_register

        T = read_transform(transform) if transform is not None else None  # a bad file fails before the work
        result = run_register(src, ref, _model(weights, config, model, device), scale=scale, device=device)
        T = T if T is not None else result.transform
    inliers = result.inlier_mask if result is not None else None
    if output is not None:
        from .visualization.plots import plot_alignment

        typer.echo(str(plot_alignment(ref_pts, src_pts, T, output, ref_name=ref.name, src_name=src.name)))
    if correspondences is not None:
        from .visualization.plots import plot_correspondences

        typer.echo(str(plot_correspondences(ref_pts, src_pts, result.ref_corr_points, result.src_corr_points,
                                            correspondences, inlier_mask=inliers, ref_name=ref.name,
                                            src_name=src.name)))
    if html is not None:
        from .visualization.html import write_html

        kwargs = {}
        if result is not None:
            kwargs = dict(ref_corr=result.ref_corr_points, src_corr=result.src_corr_points, inlier_mask=inliers,
                          ref_nodes=result.ref_nodes, src_nodes=result.src_nodes,
                          ref_num_salient=result.num_salient[0], src_num_salient=result.num_salient[1])
        typer.echo(str(write_html(html, ref_pts, src_pts, T, title=f"{src.name} → {ref.name}", **kwargs)))
    if show:
        from .visualization.viewer import show as show_window

        show_window(ref_pts, src_pts, T)


def _inspect_config(weights: Optional[Path], config: Optional[str], model_name: Optional[str], cloud: Any,
                    scale: float):
    """The config of the model ``register`` would use on this cloud: ``--weights``' own, ``--model`` / a shipped
    name, a preset or config.json, else the shipped model chosen from the cloud's extent."""
    from .config import get_config
    from .weights import MODELS

    _check_model_choice(weights, config, model_name)
    if weights is not None:
        from .model.checkpoint import load_checkpoint

        return load_checkpoint(weights, config=config).cfg
    name = model_name if model_name is not None else (config if config in MODELS else None)
    if name is not None and name not in MODELS:
        _fail(f"unknown model '{name}' (use {' or '.join(MODELS)})")
    if name is None and config is not None:
        return get_config(config)
    if name is None:
        from .api import choose_model

        name = choose_model(cloud, cloud, scale)
    from .model.checkpoint import read_state_dict
    from .weights import default_weights_path

    embedded = read_state_dict(default_weights_path(name))[1]
    return embedded if embedded is not None else get_config(name)


@app.command(epilog=EXIT_CODES)
def inspect(
    cloud: Path = typer.Argument(..., help="A point cloud."),
    weights: Optional[Path] = WeightsOpt,
    config: Optional[str] = typer.Option(None, "--config", "-c", help="Preset, config.json or shipped model name "
                                         "(indoor, outdoor) whose sampler constants to use."),
    model: Optional[str] = ModelOpt,
    output: Optional[Path] = typer.Option(None, "--output", "-o", help="Coloured .ply (or other point format) of "
                                          "the nodes (red salient, blue non-salient)."),
    picture: Optional[Path] = typer.Option(None, "--picture", help="PNG of the nodes over the cloud."),
    scale: float = ScaleOpt,
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """The hybrid nodes of one cloud: how many salient and non-salient points, as a .ply and a picture.

    The model is chosen as ``register`` does (outdoor for 30-1000 m scenes, else indoor) unless --model,
    --config or --weights names one.

    Example: hybridpoint inspect scan.ply -o nodes.ply --picture nodes.png
    """
    from .data.io import POINT_WRITE_FORMATS

    _check_output(output, "--output", POINT_WRITE_FORMATS)
    _check_output(picture, "--picture", (".png",))
    import numpy as np

    from .api import prepare_cloud
    from .data.hybrid import cloud_nodes

    from .data.io import as_points

    raw = as_points(cloud, str(cloud))  # read once
    cfg = _inspect_config(weights, config, model, raw, scale)
    pts, offset = prepare_cloud(raw, str(cloud), cfg, "auto", scale)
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
            "salient": int(num_salient), "nonsalient": int(len(nodes) - num_salient), "mode": cfg.sampler.node_mode,
            "voxel_size": float(cfg.pyramid.init_voxel_size)}
    if as_json:
        typer.echo(json.dumps(info))
    else:
        typer.echo(f"{info['points']} points → {info['nodes']} {info['mode']} nodes: {info['salient']} salient, "
                   f"{info['nonsalient']} non-salient ({info['superpoints']} grid superpoints, "
                   f"{info['voxel_size']:g} m input voxels)")


# ------------------------------------------------------------------------------------------ evaluation


@app.command("evaluate", add_help_option=False, help="Evaluate a model on 3DMatch / 3DLoMatch / KITTI with the "
             "paper's protocol; print the tables.",
             context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def evaluate(ctx: typer.Context) -> None:
    # The real command lives in evaluation.benchmark, which imports torch: it is parsed only when it runs.
    from .evaluation.benchmark import evaluate_command

    sub = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    sub.command("evaluate", epilog=EXIT_CODES)(evaluate_command)
    # Not standalone either, so that its usage errors reach main() and become one line like every command's.
    code = sub(args=ctx.args, prog_name=ctx.command_path, standalone_mode=False)
    if isinstance(code, int) and code:
        raise typer.Exit(code)


@app.command("evaluate-logs", epilog=EXIT_CODES)
def evaluate_logs(
    gt_dir: Path = typer.Argument(..., help="Benchmark folder with <scene>/gt.log and gt.info."),
    est_dir: Path = typer.Argument(..., help="Folder with <scene>/est.log."),
    rmse_threshold: float = typer.Option(0.2, help="RMSE threshold (m) of the official criterion."),
    present_only: bool = typer.Option(False, "--present-only", help="Score only the pairs present in the logs "
                                      "(labelled RR(present); not the benchmark's RR)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """Official 3DMatch-style registration recall of est.log files against gt.log / gt.info (no clouds needed).

    Example: hybridpoint evaluate-logs benchmarks/3DMatch results/3DMatch --json
    """
    from .evaluation.logs import evaluate_logs as score, format_logs_summary, missing_warning

    summary = score(gt_dir, est_dir, rmse_threshold=rmse_threshold, present_only=present_only)
    if missing_warning(summary):
        typer.echo(f"hybridpoint: warning: {missing_warning(summary)}", err=True)
    typer.echo(json.dumps(summary) if as_json else format_logs_summary(summary), nl=as_json)


# ------------------------------------------------------------------------------------------ training

TRAIN_DATASETS = ("3dmatch", "kitti", "csv", "synthetic-indoor", "synthetic-outdoor")
RUN_FILES = ("history.jsonl", "last", "last.old", ".last.tmp")


def _check_run_folder(output: Path, resume: bool, overwrite: bool) -> None:
    """Never clobber a run: an existing one needs --resume (continue) or --overwrite (start again)."""
    if resume and overwrite:
        _fail("--resume and --overwrite exclude each other (continue the run, or start it again)")
    if output.exists() and not output.is_dir():
        _fail(f"{output}: --output must be a run folder, not a file")
    found = [name for name in RUN_FILES if (output / name).exists()]
    if resume and not any(name in found for name in ("last", "last.old")):
        _fail(f"{output}: no checkpoint to resume from (expected {output / 'last'}); drop --resume to start a run")
    if found and not resume and not overwrite:
        _fail(f"{output} already holds a training run ({', '.join(found)}): pass --resume to continue it or "
              "--overwrite to start again")
    if overwrite:
        import shutil

        for name in found:
            path = output / name
            shutil.rmtree(path) if path.is_dir() else path.unlink()


@app.command(epilog=EXIT_CODES)
def train(
    dataset: str = typer.Option(..., "--dataset", "-d", help="3dmatch, kitti, csv (a pairs CSV with transforms), "
                                "synthetic-indoor or synthetic-outdoor (generated rooms / streets, no download)."),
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
    pair_distance: Optional[tuple[float, float]] = typer.Option(
        None, "--pair-distance", help="synthetic-outdoor: metres between a pair's two scans, MIN MAX (default 10 "
        "12; the shipped outdoor model: 2 12)."),
    init: Optional[Path] = typer.Option(None, "--init", help="Start from these weights (ours or official) with a "
                                        "fresh optimiser and schedule, e.g. after changing the augmentation."),
    threads: Optional[int] = typer.Option(None, "--threads", help="Torch intra-op threads."),
    resume: bool = typer.Option(False, "--resume", help="Continue exactly from the last checkpoint."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Start again in a folder that holds a run (its "
                                   "history and checkpoints are deleted)."),
    deterministic: bool = typer.Option(False, "--deterministic", help="Deterministic algorithms (bitwise resume)."),
    seed: Optional[int] = typer.Option(None, help="Seed (default: the preset's)."),
    device: Optional[str] = DeviceOpt,
) -> None:
    """Train a model (Adam, StepLR, the paper's losses), resumable; several GPUs/processes with torchrun.

    An existing run folder is never overwritten silently: --resume continues it, --overwrite starts again.

    Synthetic rooms / streets (generated, no download): hybridpoint train -d synthetic-indoor --root cache/indoor
    -o runs/indoor (or -d synthetic-outdoor).

    Example: hybridpoint train -d 3dmatch --root data/3DMatch -o runs/3dmatch --val-metadata val

    Several GPUs: torchrun --nproc_per_node 2 -m hybridpoint.training.launch --dataset 3dmatch --root ... --out ...
    """
    if dataset not in TRAIN_DATASETS:
        _fail(f"unknown dataset '{dataset}' (choose from: {', '.join(TRAIN_DATASETS)})")
    if init is not None and resume:
        _fail("--init starts a new run from given weights; --resume continues this one: give one of them")
    if init is not None and not init.is_file():
        _fail(f"{init}: --init weights file does not exist")
    if pair_distance is not None and not 0 <= pair_distance[0] <= pair_distance[1]:
        _fail(f"--pair-distance {pair_distance[0]} {pair_distance[1]}: give MIN MAX with 0 <= MIN <= MAX")
    _check_run_folder(output, resume, overwrite)
    _check_device(device)
    from .training.launch import main as train_main
    from .training.trainer import read_history

    argv = ["--dataset", dataset, "--root", str(root), "--out", str(output), "--train-metadata", train_metadata,
            "--workers", str(workers), "--num-pairs", str(num_pairs)]
    for flag, value in (("--config", config), ("--val-metadata", val_metadata), ("--epochs", epochs),
                        ("--batch-size", batch_size), ("--accumulation-steps", accumulation_steps),
                        ("--checkpoint-every", checkpoint_every), ("--max-steps", max_steps), ("--seed", seed),
                        ("--device", device), ("--init", init), ("--threads", threads)):
        if value is not None:
            argv += [flag, str(value)]
    if pair_distance is not None:
        argv += ["--pair-distance", *map(str, pair_distance)]
    argv += ["--resume"] * resume + ["--deterministic"] * deterministic
    train_main(argv)
    steps = read_history(output, "train")
    losses = [r["loss"] for r in steps if r.get("loss") is not None]
    last = f"last loss {losses[-1]:.4f}" if losses else "no finite loss"
    step = steps[-1].get("step", len(steps)) if steps else 0
    checkpoint = f"checkpoint {output / 'last'}" if (output / "last").is_dir() else "no checkpoint written"
    typer.echo(f"trained to step {step}, {last}; {checkpoint}", err=True)


@app.command(epilog=EXIT_CODES)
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
    from .runtime import tune_allocator_unless_opted_out

    # A short-lived process: keep freed buffers for reuse (~15 % faster on small machines), as register() does.
    tune_allocator_unless_opted_out()
    try:
        # Not standalone, so that a usage error (a malformed option value, an unknown option or command) is one
        # line here rather than click's framed usage block; typer.Exit's code comes back as the return value.
        code = app(args=argv, standalone_mode=False)
    except HybridPointError as exc:
        typer.echo(f"hybridpoint: error: {exc}", err=True)
        sys.exit(2)
    except typer.Abort:
        typer.echo("hybridpoint: aborted", err=True)
        sys.exit(1)
    except Exception as exc:
        # click's exceptions (typer vendors its own click from 0.2x on, so matched by their interface)
        if not (hasattr(exc, "format_message") and isinstance(getattr(exc, "exit_code", None), int)):
            raise
        ctx = getattr(exc, "ctx", None)
        hint = f" (see: {ctx.command_path} --help)" if ctx is not None and exc.exit_code == 2 else ""
        typer.echo(f"hybridpoint: error: {exc.format_message()}{hint}", err=True)
        sys.exit(exc.exit_code)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
