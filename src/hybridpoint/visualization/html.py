"""One self-contained interactive HTML page of a registration result (plotly, opens offline).

plotly.js (~3.5 MB) is embedded in the page (``include_plotlyjs=True``): no CDN, no network. To keep the file
small, each cloud is drawn from a seeded random subset of at most ``max_points`` points (default 20 000),
coordinates are rounded to 4 decimals and stored as float32 (plotly writes numpy arrays as base64 typed arrays).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hybridpoint.errors import HybridPointError
from hybridpoint.geometry import apply_transform
from hybridpoint.visualization.plots import (
    INLIER_COLOR,
    MAX_POINTS,
    OUTLIER_COLOR,
    REF_COLOR,
    SALIENT_COLOR,
    SRC_COLOR,
    PathLike,
    as_points,
    as_transform,
    correspondence_arrays,
    split_nodes,
    subsample,
    subsample_lines,
    write_output,
)

NON_SALIENT_NODE_COLOR = "#7a1fd0"  # purple: stands out on both the gold and the blue cloud
MAX_LINES = 1000


def _f32(points: np.ndarray) -> np.ndarray:
    return np.round(points, 4).astype(np.float32)


def _segments(a: np.ndarray, b: np.ndarray) -> tuple[list, list, list]:
    """x, y, z lists of ``a[i] -> b[i]`` segments separated by ``None`` (plotly's gap marker)."""
    pts = np.stack([a, b, np.full_like(a, np.nan)], axis=1).reshape(-1, 3)  # (3L, 3): a, b, gap
    cols = np.round(pts, 4).T.tolist()
    return tuple([None if v != v else v for v in col] for col in cols)  # NaN (v != v) -> None


def write_html(
    path: PathLike,
    ref: object,
    src: object,
    transform: object,
    ref_corr: object | None = None,
    src_corr: object | None = None,
    inlier_mask: object | None = None,
    ref_nodes: object | None = None,
    src_nodes: object | None = None,
    ref_num_salient: int = 0,
    src_num_salient: int = 0,
    title: str | None = None,
    *,
    max_points: int = MAX_POINTS,
    max_lines: int = MAX_LINES,
) -> Path:
    """Write an interactive 3D view (orbit, zoom) of a registration result to one offline HTML file.

    Args:
        path: output ``.html`` (written atomically; parent folders are created).
        ref, src: ``(N, 3)`` / ``(M, 3)`` clouds; ref is drawn in :data:`REF_COLOR`, src in :data:`SRC_COLOR`.
        transform: ``(4, 4)`` ``T_ref_src`` (maps src into ref).
        ref_corr, src_corr: optional ``(K, 3)`` correspondences, drawn as line segments (at most ``max_lines``,
            inliers and outliers subsampled in proportion): green inliers / red outliers when ``inlier_mask``
            (``(K,)`` bool) is given, grey otherwise.
        ref_nodes, src_nodes: optional ``(R, 3)`` / ``(S, 3)`` nodes ordered ``[salient..., non-salient...]``,
            with ``ref_num_salient`` / ``src_num_salient`` salient ones (red; the others purple).
        title: plot title.

    Traces: ``ref``, ``src before``, ``src after``, ``inliers``/``outliers`` (or ``correspondences``) and
    ``src ... nodes`` in a ``before`` and an ``after`` version, ``ref salient nodes``,
    ``ref non-salient nodes``. The "after"/"before" buttons switch which version is shown ("after" at first:
    src mapped by ``transform``); each trace can also be hidden from the legend (a button click shows all the
    traces of its state again). Returns the written path.
    """
    try:
        import plotly.graph_objects as go
    except ImportError:
        raise HybridPointError("plotly is not installed: pip install plotly (or hybridpoint[html])") from None

    r = as_points(ref, "ref")
    s = as_points(src, "src")
    t = as_transform(transform)
    traces: list[tuple[object, str | None]] = []  # (trace, "before" | "after" | None for both)

    def cloud(pts: np.ndarray, name: str, color: str, state: str | None, size: float = 2.0,
              symbol: str = "circle") -> None:
        p = _f32(pts)
        traces.append((go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers", name=name,
                                    marker=dict(size=size, color=color, symbol=symbol, line=dict(width=0)),
                                    hoverinfo="name"), state))

    r_draw, s_draw = subsample(r, max_points), subsample(s, max_points)
    cloud(r_draw, "ref", REF_COLOR, None)
    cloud(s_draw, "src before", SRC_COLOR, "before")
    cloud(apply_transform(s_draw, t), "src after", SRC_COLOR, "after")

    stats = []
    if ref_corr is not None or src_corr is not None:
        if ref_corr is None or src_corr is None:
            raise HybridPointError("ref_corr and src_corr must be given together")
        rc, sc, mask = correspondence_arrays(ref_corr, src_corr, inlier_mask)
        keep = subsample_lines(mask if mask is not None else np.ones(len(rc), bool), max_lines)
        groups = ([("correspondences", keep, "#606060")] if mask is None else
                  [("inliers", keep[mask[keep]], INLIER_COLOR), ("outliers", keep[~mask[keep]], OUTLIER_COLOR)])
        for state, s_pts in (("before", sc), ("after", apply_transform(sc, t))):
            for name, idx, color in groups:
                x, y, z = _segments(rc[idx], s_pts[idx])
                traces.append((go.Scatter3d(x=x, y=y, z=z, mode="lines", name=f"{name} {state}",
                                            line=dict(color=color, width=2), hoverinfo="name"), state))
        if mask is None:
            stats.append(f"{len(rc)} correspondences")
        else:
            ratio = mask.mean() if len(mask) else 0.0
            stats.append(f"{int(mask.sum())} inliers / {len(mask)} correspondences ({ratio:.1%})")

    if ref_nodes is not None:
        sal, non = split_nodes(ref_nodes, ref_num_salient, "ref_nodes")
        cloud(sal, "ref salient nodes", SALIENT_COLOR, None, 5.0, "diamond")
        cloud(non, "ref non-salient nodes", NON_SALIENT_NODE_COLOR, None, 5.0, "diamond")
        stats.append(f"ref nodes: {len(sal)} salient + {len(non)} non-salient")
    if src_nodes is not None:
        sal, non = split_nodes(src_nodes, src_num_salient, "src_nodes")
        for state, tf in (("before", np.eye(4)), ("after", t)):
            cloud(apply_transform(sal, tf), f"src salient nodes {state}", SALIENT_COLOR, state, 5.0, "square")
            cloud(apply_transform(non, tf), f"src non-salient nodes {state}", NON_SALIENT_NODE_COLOR, state,
                  5.0, "square")
        stats.append(f"src nodes: {len(sal)} salient + {len(non)} non-salient")

    fig = go.Figure([tr for tr, _ in traces])
    states = [st for _, st in traces]
    for tr, st in zip(fig.data, states):
        tr.visible = st != "before"
    buttons = [dict(label=label, method="restyle", args=[{"visible": [st != other for st in states]}])
               for label, other in (("after", "before"), ("before", "after"))]
    heading = title or "registration result"
    fig.update_layout(
        title=dict(text=heading + (f"<br><sup>{' | '.join(stats)}</sup>" if stats else "")),
        scene=dict(aspectmode="data"),
        paper_bgcolor="white",
        margin=dict(l=0, r=0, t=60, b=0),
        legend=dict(itemsizing="constant"),
        updatemenus=[dict(type="buttons", direction="right", buttons=buttons, x=0.0, y=1.0,
                          xanchor="left", yanchor="top", showactive=True)],
    )
    return write_output(path, lambda f: fig.write_html(
        f, include_plotlyjs=True, full_html=True, config={"displaylogo": False}, auto_open=False,
        default_width="100%", default_height="96vh"), mode="w")


__all__ = ["write_html"]
