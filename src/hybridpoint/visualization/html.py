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
    SRC_COLOR,
    PathLike,
    as_points,
    as_transform,
    correspondence_arrays,
    is_flat,
    split_nodes,
    subsample,
    subsample_lines,
    write_output,
)

SALIENT_NODE_COLOR = "#111111"  # black: never confused with the red outlier lines
NON_SALIENT_NODE_COLOR = "#7a1fd0"  # purple: stands out on both the gold and the blue cloud
SRC_OPACITY = 0.6
MAX_LINES = 1000


def _f32(points: np.ndarray) -> np.ndarray:
    return np.round(points, 4).astype(np.float32)


def _segments(a: np.ndarray, b: np.ndarray) -> tuple[list, list, list]:
    """x, y, z lists of ``a[i] -> b[i]`` segments separated by ``None`` (plotly's gap marker)."""
    pts = np.stack([a, b, np.full_like(a, np.nan)], axis=1).reshape(-1, 3)  # (3L, 3): a, b, gap
    cols = np.round(pts, 4).T.tolist()
    return tuple([None if v != v else v for v in col] for col in cols)  # NaN (v != v) -> None


def write_html(path: PathLike, ref: object, src: object, transform: object, *args, **kwargs) -> Path:
    """Write :func:`figure` (same arguments after ``path``) to one offline HTML file; returns the path.

    ``path``: output ``.html``, written atomically (parent folders are created).
    """
    fig = figure(ref, src, transform, *args, **kwargs)
    return write_output(path, lambda f: fig.write_html(
        f, include_plotlyjs=True, full_html=True, config={"displaylogo": False}, auto_open=False,
        default_width="100%", default_height="96vh"), mode="w")


def figure(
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
):
    """The interactive 3D view (orbit, zoom) of a registration result, a plotly ``Figure``.

    Args:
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
    ``ref non-salient nodes``. The page opens on the aligned clouds only ("after": ref and src mapped by
    ``transform``); correspondences and nodes are listed in the legend, off (``visible="legendonly"``: a click
    shows them). The "after"/"before" buttons switch which version is listed and keep that: clouds on, the rest
    off. Salient nodes are black, non-salient purple, outlier lines red, inliers green; src is drawn with
    :data:`SRC_OPACITY` over the opaque ref. The camera looks at the whole scene (from above for a flat one).
    Returns the written path.
    """
    try:
        import plotly.graph_objects as go
    except ImportError:
        raise HybridPointError("plotly is not installed: pip install plotly (or hybridpoint[html])") from None

    r = as_points(ref, "ref")
    s = as_points(src, "src")
    t = as_transform(transform)
    # (trace, "before" | "after" | None for both, shown at first: True for clouds, "legendonly" for the rest)
    traces: list[tuple[object, str | None, bool | str]] = []

    def cloud(pts: np.ndarray, name: str, color: str, state: str | None, size: float = 2.0,
              symbol: str = "circle", opacity: float = 1.0, shown: bool | str = True) -> None:
        p = _f32(pts)
        traces.append((go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers", name=name, opacity=opacity,
                                    marker=dict(size=size, color=color, symbol=symbol, line=dict(width=0)),
                                    hoverinfo="name"), state, shown))

    r_draw, s_draw = subsample(r, max_points), subsample(s, max_points)
    s_after = apply_transform(s_draw, t)
    cloud(r_draw, "ref", REF_COLOR, None)
    cloud(s_draw, "src before", SRC_COLOR, "before", opacity=SRC_OPACITY)
    cloud(s_after, "src after", SRC_COLOR, "after", opacity=SRC_OPACITY)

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
                                            line=dict(color=color, width=2), hoverinfo="name"), state, "legendonly"))
        if mask is None:
            stats.append(f"{len(rc)} correspondences")
        else:
            ratio = mask.mean() if len(mask) else 0.0
            stats.append(f"{int(mask.sum())} inliers / {len(mask)} correspondences ({ratio:.1%})")

    if ref_nodes is not None:
        sal, non = split_nodes(ref_nodes, ref_num_salient, "ref_nodes")
        cloud(sal, "ref salient nodes", SALIENT_NODE_COLOR, None, 4.0, "diamond", shown="legendonly")
        cloud(non, "ref non-salient nodes", NON_SALIENT_NODE_COLOR, None, 4.0, "diamond", shown="legendonly")
        stats.append(f"ref nodes: {len(sal)} salient + {len(non)} non-salient")
    if src_nodes is not None:
        sal, non = split_nodes(src_nodes, src_num_salient, "src_nodes")
        for state, tf in (("before", np.eye(4)), ("after", t)):
            cloud(apply_transform(sal, tf), f"src salient nodes {state}", SALIENT_NODE_COLOR, state, 4.0, "square",
                  shown="legendonly")
            cloud(apply_transform(non, tf), f"src non-salient nodes {state}", NON_SALIENT_NODE_COLOR, state,
                  4.0, "square", shown="legendonly")
        stats.append(f"src nodes: {len(sal)} salient + {len(non)} non-salient")

    fig = go.Figure([tr for tr, _, _ in traces])
    states = [(st, shown) for _, st, shown in traces]
    for tr, (st, shown) in zip(fig.data, states):
        tr.visible = shown if st != "before" else False
    buttons = [dict(label=label, method="restyle",
                    args=[{"visible": [False if st == other else shown for st, shown in states]}])
               for label, other in (("after", "before"), ("before", "after"))]
    heading = title or "registration result"
    hint = "legend: click to show correspondences and nodes"
    fig.update_layout(
        title=dict(text=heading + f"<br><sup>{' | '.join(stats + [hint])}</sup>", x=0.01, xanchor="left"),
        scene=scene_layout([r_draw, s_after]),
        paper_bgcolor="white",
        margin=dict(l=0, r=0, t=70, b=0),
        legend=dict(itemsizing="constant"),
        updatemenus=[dict(type="buttons", direction="right", buttons=buttons, x=0.0, y=1.0,
                          xanchor="left", yanchor="top", showactive=True)],
    )
    return fig


def scene_layout(clouds: list[np.ndarray]) -> dict:
    """Plotly ``scene``: equal aspect (axis ratios of the data, largest 1) and a camera fitted to the scene.

    A flat scene (:func:`~hybridpoint.visualization.plots.is_flat`, e.g. a street) is seen from above and
    slightly south, else from the usual oblique direction; the eye is placed so that the whole box is in view.
    """
    allp = np.concatenate(clouds, axis=0)
    span = np.maximum(allp.max(axis=0) - allp.min(axis=0), 1e-9)
    ratio = span / span.max()
    direction = np.array([0.0, -0.45, 1.0]) if is_flat(clouds) else np.array([1.0, -1.25, 0.8])
    # measured in headless Chromium: this distance fills about two thirds of the plot width
    distance = 0.85 * float(np.linalg.norm(ratio)) + 0.1
    eye = direction / np.linalg.norm(direction) * distance
    return dict(aspectmode="manual", aspectratio=dict(x=ratio[0], y=ratio[1], z=ratio[2]),
                camera=dict(eye=dict(x=eye[0], y=eye[1], z=eye[2]), up=dict(x=0, y=0, z=1),
                            center=dict(x=0, y=0, z=0)),
                xaxis=dict(title="x (m)"), yaxis=dict(title="y (m)"), zaxis=dict(title="z (m)"))


__all__ = ["figure", "scene_layout", "write_html"]
