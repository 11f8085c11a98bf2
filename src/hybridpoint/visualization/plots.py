"""Static PNG pictures of registration results, rendered without a display.

Matplotlib is driven through ``matplotlib.figure.Figure`` + ``FigureCanvasAgg`` directly (never pyplot), so
no GUI backend is needed and no global matplotlib state changes for other users in the same process.

Conventions: clouds are ``(N, 3)`` float arrays; ``transform`` / ``T_ref_src`` is a ``(4, 4)`` matrix that maps
src into ref (``ref ≈ R @ src + t``). Large clouds (20k–1M points) are drawn from a seeded random subset of at
most ``max_points`` points per cloud (default 20 000), so the same inputs always give the same picture.

Layout: ref (gold, opaque) is drawn first and src (blue, :data:`SRC_ALPHA`) over it, so overlap reads as a mixed
colour and a misfit as pure gold or pale blue; equal aspect on every axis; a scene much wider than tall (a street:
height < :data:`FLAT_RATIO` × the horizontal extent) is drawn top-down in 2D instead of in a 3D box whose height
would collapse. Titles name the files when names are given.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from mpl_toolkits.mplot3d.art3d import Line3DCollection

from hybridpoint.errors import FileFormatError, PointCloudError
from hybridpoint.geometry import apply_transform
from hybridpoint.utils.files import atomic_write

REF_COLOR = "#f0a000"  # gold/orange
SRC_COLOR = "#1f5fd0"  # blue
INLIER_COLOR = "#00b000"
OUTLIER_COLOR = "#e00000"
SALIENT_COLOR = "#e00000"
NON_SALIENT_COLOR = "#1f5fd0"
CLOUD_GREY = "#c8c8c8"
SRC_ALPHA = 0.55  # src over ref: overlap shows as a blend, ref stays visible where src is missing
FLAT_RATIO = 0.2  # height / horizontal extent below which a scene is drawn top-down
MAX_POINTS = 20_000
MAX_LINES = 300
DPI = 120
SEED = 0

PathLike = str | os.PathLike


# ----------------------------------------------------------------------------- shared helpers (html.py uses them)
def as_points(points: object, name: str, allow_empty: bool = False) -> np.ndarray:
    """Validate a cloud: returns a float64 ``(N, 3)`` array, raises :class:`PointCloudError` otherwise."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise PointCloudError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not allow_empty and arr.shape[0] == 0:
        raise PointCloudError(f"{name} is empty")
    if not np.isfinite(arr).all():
        raise PointCloudError(f"{name} contains NaN or Inf")
    return arr


def as_transform(transform: object, name: str = "transform") -> np.ndarray:
    """Validate a rigid transform: returns a float64 ``(4, 4)`` array."""
    arr = np.asarray(transform, dtype=np.float64)
    if arr.shape != (4, 4) or not np.isfinite(arr).all():
        raise PointCloudError(f"{name} must be a finite (4, 4) matrix, got shape {arr.shape}")
    return arr


def subsample(points: np.ndarray, max_points: int = MAX_POINTS, seed: int = SEED) -> np.ndarray:
    """At most ``max_points`` rows of ``points`` (a seeded random subset, original order kept)."""
    if points.shape[0] <= max_points:
        return points
    idx = np.sort(np.random.default_rng(seed).choice(points.shape[0], max_points, replace=False))
    return points[idx]


def subsample_lines(inlier_mask: np.ndarray, max_lines: int = MAX_LINES, seed: int = SEED) -> np.ndarray:
    """Indices of at most ``max_lines`` correspondences, inliers and outliers sampled in proportion."""
    n = inlier_mask.shape[0]
    if n <= max_lines:
        return np.arange(n)
    rng = np.random.default_rng(seed)
    inl, out = np.flatnonzero(inlier_mask), np.flatnonzero(~inlier_mask)
    k_in = int(round(max_lines * inl.size / n))
    k_out = max_lines - k_in
    picked = np.concatenate([rng.choice(inl, k_in, replace=False), rng.choice(out, k_out, replace=False)])
    return np.sort(picked)


def correspondence_arrays(
    ref_corr: object, src_corr: object, inlier_mask: object | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Validated ``(K, 3)`` ref/src correspondence points and an optional ``(K,)`` bool inlier mask."""
    rc = as_points(ref_corr, "ref_corr", allow_empty=True)
    sc = as_points(src_corr, "src_corr", allow_empty=True)
    if rc.shape != sc.shape:
        raise PointCloudError(f"ref_corr and src_corr differ in shape: {rc.shape} vs {sc.shape}")
    if inlier_mask is None:
        return rc, sc, None
    mask = np.asarray(inlier_mask).astype(bool).reshape(-1)
    if mask.shape[0] != rc.shape[0]:
        raise PointCloudError(f"inlier_mask has {mask.shape[0]} entries for {rc.shape[0]} correspondences")
    return rc, sc, mask


def split_nodes(nodes: object, num_salient: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(M, 3)`` nodes ordered ``[salient..., non-salient...]`` split into the two classes."""
    arr = as_points(nodes, name, allow_empty=True)
    if not 0 <= int(num_salient) <= arr.shape[0]:
        raise PointCloudError(f"num_salient={num_salient} is outside [0, {arr.shape[0]}] for {name}")
    return arr[: int(num_salient)], arr[int(num_salient) :]


def _output_path(path: PathLike) -> Path:
    out = Path(path)
    if out.is_dir():
        raise FileFormatError(f"output path {out} is a directory")
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


def write_output(path: PathLike, write: Callable[[IO], object], mode: str = "wb") -> Path:
    """``write(f)`` into a file that atomically replaces ``path`` (parent folders are created)."""
    out = _output_path(path)
    with atomic_write(out, mode) as f:
        write(f)
    return out


def _save(fig: Figure, path: PathLike) -> Path:
    FigureCanvasAgg(fig)
    return write_output(path, lambda f: fig.savefig(f, format="png", dpi=DPI))


# ----------------------------------------------------------------------------- axes
def is_flat(clouds: Sequence[np.ndarray], ratio: float = FLAT_RATIO) -> bool:
    """True when the joint extent's height (z) is below ``ratio`` × its larger horizontal (x, y) extent."""
    allp = np.concatenate([c for c in clouds if c.size], axis=0)
    span = allp.max(axis=0) - allp.min(axis=0)
    return bool(span[2] < ratio * max(span[0], span[1]))


def _names_title(src_name: str | None, ref_name: str | None) -> str | None:
    if src_name and ref_name:
        return f"{src_name} → {ref_name}"
    return src_name or ref_name


def _label(role: str, name: str | None) -> str:
    return f"{role}: {name}" if name else role


def _add_axes(fig: Figure, rows: int, cols: int, index: int, flat: bool):
    if flat:
        return fig.add_subplot(rows, cols, index)
    ax = fig.add_subplot(rows, cols, index, projection="3d")
    ax.computed_zorder = False  # draw in call order (ref first, src over it), not by mean depth per collection
    return ax


def _setup_axes(ax, clouds: Sequence[np.ndarray], title: str, elev: float, azim: float, zoom: float = 0.9) -> None:
    """Equal aspect from the joint data range; 2D axes (top-down, x / y in metres) or a 3D box.

    In 3D a thin extent is floored at 5 % of the largest, and an axis much shorter than the others gets only
    its end ticks, so its labels cannot overprint.
    """
    allp = np.concatenate([c for c in clouds if c.size], axis=0)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    ax.set_title(title, fontsize=10)
    ax.tick_params(labelsize=7)
    if ax.name != "3d":
        pad = 0.03 * max(float((hi - lo)[:2].max()), 1e-9)
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x (m)", fontsize=8)
        ax.set_ylabel("y (m)", fontsize=8)
        ax.grid(alpha=0.25, linewidth=0.5)
        return
    from matplotlib.ticker import MaxNLocator

    span = np.maximum(hi - lo, 5e-2 * max(float((hi - lo).max()), 1e-9))
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - span[0] / 2, mid[0] + span[0] / 2)
    ax.set_ylim(mid[1] - span[1] / 2, mid[1] + span[1] / 2)
    ax.set_zlim(mid[2] - span[2] / 2, mid[2] + span[2] / 2)
    ax.set_box_aspect(tuple(span), zoom=zoom)
    for axis, extent in zip((ax.xaxis, ax.yaxis, ax.zaxis), span):
        axis.set_major_locator(MaxNLocator(nbins=2 if extent < 0.25 * span.max() else 5))
    ax.view_init(elev=elev, azim=azim)


def _scatter(ax, pts: np.ndarray, color: str, label: str, size: float, alpha: float = 1.0, zorder: int = 1) -> None:
    # depthshade off and linewidths 0: every marker is drawn in exactly its colour (tests rely on that)
    if ax.name == "3d":
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=size, c=color, marker="o", linewidths=0, alpha=alpha,
                   depthshade=False, label=label, zorder=zorder)
    else:
        ax.scatter(pts[:, 0], pts[:, 1], s=size, c=color, marker="o", linewidths=0, alpha=alpha, label=label,
                   zorder=zorder)


def _legend(ax, handles=None, **kwargs) -> None:
    legend = ax.legend(handles=handles, loc="upper left", fontsize=8, markerscale=kwargs.pop("markerscale", 6),
                       framealpha=0.9, **kwargs)
    for handle in legend.legend_handles:
        if hasattr(handle, "set_alpha"):
            handle.set_alpha(1.0)  # the legend shows each colour itself, not its blend with the background


def _finish(fig: Figure, title: str | None, flat: bool) -> None:
    """Room for the figure title and the panel titles (tight_layout clips titles of 3D axes)."""
    if title:
        fig.suptitle(title, fontsize=12, y=0.985)
    top = 0.86 if title else 0.93
    if flat:
        fig.subplots_adjust(left=0.07, right=0.98, bottom=0.1, top=top, wspace=0.2)
    else:
        fig.subplots_adjust(left=0.01, right=0.97, bottom=0.07, top=top, wspace=0.08)


def plot_alignment(
    ref: object,
    src: object,
    transform: object,
    path: PathLike,
    title: str | None = None,
    gt_transform: object | None = None,
    *,
    ref_name: str | None = None,
    src_name: str | None = None,
    max_points: int = MAX_POINTS,
    marker_size: float | None = None,
    elev: float = 30.0,
    azim: float = -60.0,
    top_down: bool | None = None,
) -> Path:
    """Write a PNG with a "before" (raw) and an "after" (src mapped by ``transform``) panel.

    Args:
        ref: ``(N, 3)`` reference cloud, drawn first in :data:`REF_COLOR`.
        src: ``(M, 3)`` source cloud, drawn over it in :data:`SRC_COLOR` with :data:`SRC_ALPHA`.
        transform: ``(4, 4)`` estimated ``T_ref_src``.
        path: output PNG (written atomically; parent folders are created).
        title: figure title (default: ``"src_name → ref_name"`` when the names are given).
        gt_transform: optional ``(4, 4)`` ground truth; adds a third "ground truth" panel.
        ref_name, src_name: file names for the title and the legend.
        max_points: each cloud is drawn from a seeded random subset of at most this many points.
        top_down: 2D view from above; default: when the scene is flat (:func:`is_flat`).
    Returns the written path.
    """
    r = subsample(as_points(ref, "ref"), max_points)
    s = subsample(as_points(src, "src"), max_points)
    panels = [("before", s), ("after: src moved by the transform", apply_transform(s, as_transform(transform)))]
    if gt_transform is not None:
        panels.append(("ground truth", apply_transform(s, as_transform(gt_transform, "gt_transform"))))
    flat = is_flat([r, panels[1][1]]) if top_down is None else bool(top_down)
    size = marker_size if marker_size is not None else (1.5 if flat else 1.0)
    title = title or _names_title(src_name, ref_name)
    fig = Figure(figsize=(5.5 * len(panels), 5.6 if flat else 5.4))
    for i, (name, s_shown) in enumerate(panels):
        ax = _add_axes(fig, 1, len(panels), i + 1, flat)
        _scatter(ax, r, REF_COLOR, _label("ref", ref_name), size, zorder=1)
        _scatter(ax, s_shown, SRC_COLOR, _label("src", src_name), size, alpha=SRC_ALPHA, zorder=2)
        _setup_axes(ax, [r, s_shown], name + (" (top view)" if flat else ""), elev, azim)
        if i == 0:
            _legend(ax)
    _finish(fig, title, flat)
    return _save(fig, path)


def plot_correspondences(
    ref: object,
    src: object,
    ref_corr: object,
    src_corr: object,
    path: PathLike,
    inlier_mask: object | None = None,
    transform: object | None = None,
    offset: float | Sequence[float] | None = None,
    *,
    title: str | None = None,
    ref_name: str | None = None,
    src_name: str | None = None,
    max_points: int = MAX_POINTS,
    max_lines: int = MAX_LINES,
    marker_size: float = 1.5,
    elev: float = 25.0,
    azim: float = -90.0,
    top_down: bool | None = None,
) -> Path:
    """Write a PNG of the two clouds side by side with lines between correspondences (paper Fig. 1 style).

    Args:
        ref, src: ``(N, 3)`` / ``(M, 3)`` clouds (ref in :data:`REF_COLOR`, src in :data:`SRC_COLOR`).
        ref_corr, src_corr: ``(K, 3)`` matched points (row i of one matches row i of the other).
        inlier_mask: optional ``(K,)`` bool; inliers are drawn green, outliers red. Without it every line is grey.
        transform: optional ``(4, 4)`` ``T_ref_src``; src and src_corr are first mapped into the ref frame so
            both clouds have the same orientation.
        offset: translation added to (the mapped) src for display: a scalar shift along x or a ``(3,)`` vector.
            Default: src's bounding-box centre is put at ref's plus 1.2 × the larger x-extent along x.
        title: figure title (default: ``"correspondences: src_name → ref_name"``).
        The default 3D view (``azim=-90``) looks perpendicular to x, so the two clouds appear side by side; a
        flat scene (``top_down``, default :func:`is_flat`) is drawn from above.
        max_lines: at most this many lines are drawn, inliers and outliers subsampled in proportion.
    The legend gives the full counts and inlier ratio (not the drawn ones). Returns the written path.
    """
    from matplotlib.collections import LineCollection

    r = as_points(ref, "ref")
    s = as_points(src, "src")
    rc, sc, mask = correspondence_arrays(ref_corr, src_corr, inlier_mask)
    if transform is not None:
        t = as_transform(transform)
        s, sc = apply_transform(s, t), apply_transform(sc, t)
    r, s = subsample(r, max_points), subsample(s, max_points)
    shift = _display_offset(r, s, offset)
    s, sc = s + shift, sc + shift
    flat = is_flat([r, s]) if top_down is None else bool(top_down)
    names = _names_title(src_name, ref_name)
    heading = title or ("correspondences" + (f": {names}" if names else ""))

    fig = Figure(figsize=(10.0, 5.0 if flat else 5.5))
    ax = _add_axes(fig, 1, 1, 1, flat)
    _scatter(ax, r, REF_COLOR, f"{_label('ref', ref_name)} ({len(r)} pts drawn)", marker_size)
    _scatter(ax, s, SRC_COLOR, f"{_label('src', src_name)} ({len(s)} pts drawn)", marker_size)
    keep = subsample_lines(mask if mask is not None else np.ones(len(rc), bool), max_lines)
    if mask is not None:
        keep = keep[np.argsort(mask[keep], kind="stable")]  # outliers first, so inliers are drawn on top
    segments = np.stack([rc[keep], sc[keep]], axis=1)  # (L, 2, 3)
    handles = []
    if mask is None:
        colors = np.array(["#606060"] * len(keep))
        handles.append(Line2D([], [], color="#606060", label=f"correspondences: {len(rc)}"))
    else:
        colors = np.where(mask[keep], INLIER_COLOR, OUTLIER_COLOR)
        n_in = int(mask.sum())
        ratio = n_in / len(mask) if len(mask) else 0.0
        handles += [Line2D([], [], color=INLIER_COLOR, label=f"inliers: {n_in}"),
                    Line2D([], [], color=OUTLIER_COLOR, label=f"outliers: {len(mask) - n_in}"),
                    Line2D([], [], linestyle="none", label=f"inlier ratio: {ratio:.1%}")]
    if len(keep):
        if flat:
            ax.add_collection(LineCollection(segments[:, :, :2], colors=list(colors), linewidths=0.6, zorder=3))
        else:
            ax.add_collection3d(Line3DCollection(segments, colors=list(colors), linewidths=0.8))
    _setup_axes(ax, [r, s, rc, sc], heading + (" (top view)" if flat else ""), elev, azim, zoom=1.25)
    point_handles, _ = ax.get_legend_handles_labels()
    _legend(ax, handles=point_handles + handles)
    _finish(fig, None, flat)
    return _save(fig, path)


def _display_offset(ref: np.ndarray, src: np.ndarray, offset: float | Sequence[float] | None) -> np.ndarray:
    if offset is None:
        r_lo, r_hi = ref.min(axis=0), ref.max(axis=0)
        s_lo, s_hi = src.min(axis=0), src.max(axis=0)
        extent = max(r_hi[0] - r_lo[0], s_hi[0] - s_lo[0], 1e-9)
        shift = (r_lo + r_hi) / 2 - (s_lo + s_hi) / 2
        shift[0] += 1.2 * extent
        return shift
    arr = np.asarray(offset, dtype=np.float64)
    if arr.ndim == 0:
        return np.array([float(arr), 0.0, 0.0])
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise PointCloudError(f"offset must be a number or a finite (3,) vector, got shape {arr.shape}")
    return arr


def plot_nodes(
    points: object,
    nodes: object,
    num_salient: int,
    path: PathLike,
    title: str | None = None,
    *,
    max_points: int = MAX_POINTS,
    marker_size: float = 1.0,
    node_size: float | None = None,
    elev: float = 30.0,
    azim: float = -60.0,
    top_down: bool | None = None,
) -> Path:
    """Write a PNG of a cloud (light grey) with its hybrid nodes (paper Fig. 3 style).

    Args:
        points: ``(N, 3)`` cloud, drawn from a seeded subset of at most ``max_points`` points.
        nodes: ``(M, 3)`` nodes ordered ``[salient..., non-salient...]`` (the reference's order).
        num_salient: how many leading nodes are salient (``ref_length_iss`` / ``src_length_iss``);
            salient nodes are drawn in :data:`SALIENT_COLOR` (red), the others in :data:`NON_SALIENT_COLOR` (blue).
        title: the cloud's file name, say; the node counts are added to it.
        node_size: marker area; default 12, smaller for thousands of nodes so they do not bury the cloud.
        top_down: 2D view from above; default: when the cloud is flat (:func:`is_flat`).
    Returns the written path.
    """
    p = subsample(as_points(points, "points"), max_points)
    salient, other = split_nodes(nodes, num_salient, "nodes")
    flat = is_flat([p]) if top_down is None else bool(top_down)
    n = len(salient) + len(other)
    size = node_size if node_size is not None else (12.0 if n <= 500 else 4.0 if n <= 3000 else 1.5)
    heading = f"{title or 'hybrid nodes'}: {len(salient)} salient + {len(other)} non-salient nodes"
    fig = Figure(figsize=(8.0, 6.0) if flat else (6.5, 6.2))
    ax = _add_axes(fig, 1, 1, 1, flat)
    _scatter(ax, p, CLOUD_GREY, f"points ({len(p)} drawn)", marker_size, zorder=1)
    _scatter(ax, other, NON_SALIENT_COLOR, f"non-salient nodes: {len(other)}", size, zorder=2)
    _scatter(ax, salient, SALIENT_COLOR, f"salient nodes: {len(salient)}", size, zorder=3)
    _setup_axes(ax, [p, salient, other], heading + (" (top view)" if flat else ""), elev, azim)
    _legend(ax, markerscale=1.0 if size >= 4 else 6 / np.sqrt(size))  # tiny markers: readable legend handles
    _finish(fig, None, flat)
    return _save(fig, path)


# ----------------------------------------------------------------------------- training curves
X_KEYS = ("step", "epoch", "iteration", "iter")


def load_history(source: Mapping[str, Sequence[float]] | PathLike) -> dict[str, np.ndarray]:
    """Training history as ``{name: (T,) float64}``; missing values become NaN.

    Accepts a dict of lists, or a path to a ``.json`` file (a dict of lists, or a list of per-step records),
    a ``.jsonl`` file (one record per line) or a ``.csv`` file with a header row.
    """
    if isinstance(source, Mapping):
        return _columns(dict(source))
    p = Path(source)
    if not p.is_file():
        raise FileFormatError(f"training history {p} does not exist or is not a file")
    try:
        text = p.read_text()
        suffix = p.suffix.lower()
        if suffix == ".csv":
            rows = list(csv.DictReader(text.splitlines()))
            return _columns({k: [row.get(k) for row in rows] for k in (rows[0] if rows else {})})
        if suffix == ".jsonl":
            return _records([json.loads(line) for line in text.splitlines() if line.strip()])
        if suffix == ".json":
            data = json.loads(text)
            return _records(data) if isinstance(data, list) else _columns(data)
    except (json.JSONDecodeError, csv.Error, TypeError, ValueError, AttributeError) as exc:
        raise FileFormatError(f"cannot read training history {p}: {exc}") from None
    raise FileFormatError(f"training history {p} must be .json, .jsonl or .csv")


def _records(records: list) -> dict[str, np.ndarray]:
    keys = list(dict.fromkeys(k for rec in records for k in rec))
    return _columns({k: [rec.get(k) for rec in records] for k in keys})


def _to_float(v: object) -> float:
    try:
        return float(v) if v not in (None, "") else np.nan
    except (TypeError, ValueError):
        return np.nan


def _columns(data: dict) -> dict[str, np.ndarray]:
    out = {}
    for k, vals in data.items():
        col = np.array([_to_float(v) for v in vals], dtype=np.float64)
        if np.isfinite(col).any():  # drop non-numeric columns (timestamps, names)
            out[str(k)] = col
    return out


def plot_training_curves(history: Mapping[str, Sequence[float]] | PathLike, path: PathLike) -> Path:
    """Write a PNG with one subplot per series of a training history (see :func:`load_history`).

    The x axis is the ``step`` / ``epoch`` / ``iteration`` column when present, else the row index.
    NaN entries (a series not logged at that step) are skipped rather than drawn as gaps.
    """
    cols = load_history(history)
    x_key = next((k for k in X_KEYS if k in cols), None)
    series = [k for k in cols if k != x_key]
    if not series:
        raise FileFormatError("training history has no numeric series to plot")
    n = len(cols[series[0]])
    x = cols[x_key] if x_key else np.arange(n, dtype=np.float64)
    ncols = min(3, len(series))
    nrows = -(-len(series) // ncols)
    fig = Figure(figsize=(4.0 * ncols, 3.0 * nrows))
    for i, name in enumerate(series):
        ax = fig.add_subplot(nrows, ncols, i + 1)
        y = cols[name]
        m = min(len(x), len(y))
        ok = np.isfinite(x[:m]) & np.isfinite(y[:m])
        ax.plot(x[:m][ok], y[:m][ok], color="#1f5fd0", linewidth=1.2, marker="." if ok.sum() < 50 else None)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel(x_key or "index", fontsize=8)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    return _save(fig, path)
