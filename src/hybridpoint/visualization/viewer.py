"""Interactive desktop window of a registration result (optional: needs Open3D and a display)."""

from __future__ import annotations

import numpy as np

from hybridpoint.errors import HybridPointError
from hybridpoint.geometry import apply_transform
from hybridpoint.visualization.plots import (
    INLIER_COLOR,
    MAX_POINTS,
    OUTLIER_COLOR,
    REF_COLOR,
    SRC_COLOR,
    as_points,
    as_transform,
    correspondence_arrays,
    subsample,
)


def _rgb(hex_color: str) -> np.ndarray:
    return np.array([int(hex_color[i : i + 2], 16) / 255.0 for i in (1, 3, 5)])


def show(
    ref: object,
    src: object,
    transform: object,
    ref_corr: object | None = None,
    src_corr: object | None = None,
    inlier_mask: object | None = None,
    *,
    max_points: int = MAX_POINTS,
    window_name: str = "hybridpoint",
) -> None:
    """Open an Open3D window with ref (gold) and src mapped by ``transform`` (blue); blocks until closed.

    Args:
        ref, src: ``(N, 3)`` / ``(M, 3)`` clouds, each drawn from a seeded subset of at most ``max_points``.
        transform: ``(4, 4)`` ``T_ref_src`` (maps src into ref).
        ref_corr, src_corr: optional ``(K, 3)`` correspondences drawn as lines (src end mapped by ``transform``);
            green inliers / red outliers when ``inlier_mask`` (``(K,)`` bool) is given.
    Raises :class:`HybridPointError` when Open3D is not installed.
    """
    try:
        import open3d as o3d
    except ImportError:
        raise HybridPointError(
            "Open3D is not installed: pip install open3d-cpu (or open3d), or use the HTML/PNG outputs"
        ) from None
    t = as_transform(transform)
    geoms = []
    for pts, color in ((as_points(ref, "ref"), REF_COLOR), (apply_transform(as_points(src, "src"), t), SRC_COLOR)):
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(subsample(pts, max_points)))
        pcd.paint_uniform_color(_rgb(color))
        geoms.append(pcd)
    if ref_corr is not None and src_corr is not None:
        rc, sc, mask = correspondence_arrays(ref_corr, src_corr, inlier_mask)
        k = len(rc)
        lines = o3d.geometry.LineSet(
            o3d.utility.Vector3dVector(np.concatenate([rc, apply_transform(sc, t)])),
            o3d.utility.Vector2iVector(np.stack([np.arange(k), np.arange(k) + k], axis=1)),
        )
        colors = np.full((k, 3), 0.4) if mask is None else np.where(
            mask[:, None], _rgb(INLIER_COLOR), _rgb(OUTLIER_COLOR))
        lines.colors = o3d.utility.Vector3dVector(colors)
        geoms.append(lines)
    o3d.visualization.draw_geometries(geoms, window_name=window_name)
