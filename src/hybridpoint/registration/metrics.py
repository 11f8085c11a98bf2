"""Registration metrics (ARCHITECTURE.md §8, parity ``metrics.json``).

Everything accepts NumPy arrays or torch tensors (any device) and computes in float64 NumPy. Transforms are
4x4 and map src into ref (``ref ≈ R @ src + t``).

Two different "RMSE / RR" exist and must not be mixed up:

* :func:`rmse_src` is the reference's online ``Evaluator`` (the number in ``metrics.json``): the mean
  displacement of the src points under ``inv(T_gt) @ T_est``; RR is ``rmse < 0.2``.
* :func:`registration_error_3dmatch` is the official 3DMatch/3DLoMatch benchmark criterion from ``gt.info``
  used for the paper's tables (see :mod:`hybridpoint.evaluation.logs`).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ..geometry import apply_transform

ArrayLike = np.ndarray | torch.Tensor


def _f64(x: ArrayLike) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _scalar_or_array(x: np.ndarray) -> float | np.ndarray:
    return float(x) if x.ndim == 0 else x


def relative_rotation_error(R_gt: ArrayLike, R_est: ArrayLike) -> float | np.ndarray:
    """RRE in degrees: ``arccos((tr(R_est^T R_gt) - 1) / 2)``, the argument clipped to [-1, 1].

    Args:
        R_gt, R_est: (..., 3, 3) rotations (or (..., 4, 4) transforms, whose rotation block is used).

    Returns:
        float for single inputs, (...,) float64 array for batches.
    """
    R_gt, R_est = _f64(R_gt)[..., :3, :3], _f64(R_est)[..., :3, :3]
    trace = np.einsum("...ij,...ij->...", R_est, R_gt)  # tr(R_est^T R_gt)
    return _scalar_or_array(np.degrees(np.arccos(np.clip(0.5 * (trace - 1.0), -1.0, 1.0))))


def relative_translation_error(t_gt: ArrayLike, t_est: ArrayLike) -> float | np.ndarray:
    """RTE ``|t_gt - t_est|`` (metres). Accepts (..., 3) translations or (..., 4, 4) transforms."""
    t_gt, t_est = _f64(t_gt), _f64(t_est)
    if t_gt.shape[-2:] == (4, 4):
        t_gt, t_est = t_gt[..., :3, 3], t_est[..., :3, 3]
    return _scalar_or_array(np.linalg.norm(t_gt - t_est, axis=-1))


def isotropic_transform_error(T_gt: ArrayLike, T_est: ArrayLike) -> tuple[float, float]:
    """(RRE degrees, RTE metres) of (4, 4) transforms: GeoTransformer's ``isotropic_transform_error``."""
    return relative_rotation_error(T_gt, T_est), relative_translation_error(T_gt, T_est)


def correspondence_inliers(ref_corr: ArrayLike, src_corr: ArrayLike, T: ArrayLike, radius: float) -> np.ndarray:
    """(C,) bool: ``|ref - T src| < radius`` (strict, as the reference) for (C, 3) correspondences and (4, 4) T."""
    ref_corr, src_corr = _f64(ref_corr), _f64(src_corr)
    if len(ref_corr) == 0:
        return np.zeros(0, dtype=bool)
    return np.linalg.norm(ref_corr - apply_transform(src_corr, _f64(T)), axis=1) < radius


def inlier_ratio(ref_corr: ArrayLike, src_corr: ArrayLike, T_gt: ArrayLike, radius: float) -> float:
    """IR: fraction of correspondences with ``|ref - T_gt src| < radius`` (strict, as the reference).

    Args:
        ref_corr, src_corr: (C, 3) corresponding points.
        T_gt: (4, 4) ground truth src -> ref.
        radius: acceptance radius (3DMatch 0.1 m, KITTI 1.0 m: ``EvalConfig.acceptance_radius``).

    Returns:
        IR in [0, 1]; 0.0 when there is no correspondence.
    """
    inliers = correspondence_inliers(ref_corr, src_corr, T_gt, radius)
    return float(inliers.mean()) if len(inliers) else 0.0


def point_inlier_ratio(
    ref_node_corr_indices: ArrayLike,
    src_node_corr_indices: ArrayLike,
    gt_node_corr_indices: ArrayLike,
    gt_node_corr_overlaps: ArrayLike | None = None,
    acceptance_overlap: float = 0.0,
) -> float:
    """PIR: fraction of predicted node pairs that are ground-truth node pairs (the reference's node precision).

    Args:
        ref_node_corr_indices, src_node_corr_indices: (P,) int predicted node pairs.
        gt_node_corr_indices: (G, 2) int GT node pairs (ref, src).
        gt_node_corr_overlaps: (G,) their overlaps; GT pairs with overlap ``<= acceptance_overlap`` are dropped
            (reference: ``overlap > 0``). None keeps all GT pairs.

    Returns:
        PIR in [0, 1]; 0.0 when there is no predicted pair.
    """
    ref_idx = _f64(ref_node_corr_indices).astype(np.int64)
    src_idx = _f64(src_node_corr_indices).astype(np.int64)
    gt = _f64(gt_node_corr_indices).astype(np.int64).reshape(-1, 2)
    if gt_node_corr_overlaps is not None:
        gt = gt[_f64(gt_node_corr_overlaps) > acceptance_overlap]
    if len(ref_idx) == 0:
        return 0.0
    width = int(max(src_idx.max(initial=0), gt[:, 1].max(initial=0))) + 1
    hit = np.isin(ref_idx * width + src_idx, gt[:, 0] * width + gt[:, 1])
    return float(np.mean(hit))


def rmse_src(src_points: ArrayLike, T_gt: ArrayLike, T_est: ArrayLike) -> float:
    """The reference Evaluator's RMSE: ``mean_i |inv(T_gt) T_est p_i - p_i|`` over the (N, 3) src points.

    Despite its name this is a mean distance (not a root mean square), exactly as in ``metrics.json``.
    ``inv`` is a general matrix inverse, as in the reference: ground-truth rotations are often slightly
    non-orthonormal (the demo pair's by 7e-5), where a rigid inverse ``[R^T, -R^T t]`` shifts RMSE by 1e-4.
    """
    src_points = _f64(src_points)
    realignment = np.linalg.inv(_f64(T_gt)) @ _f64(T_est)
    return float(np.linalg.norm(apply_transform(src_points, realignment) - src_points, axis=1).mean())


def registration_error_3dmatch(T_gt: ArrayLike, T_est: ArrayLike, info: ArrayLike) -> float | np.ndarray:
    """Official 3DMatch benchmark error ``ξ^T Σ ξ / Σ[0, 0]`` (success: error < 0.2²).

    Args:
        T_gt, T_est: (..., 4, 4) ground-truth and estimated transforms (fragment j -> fragment i).
        info: (..., 6, 6) ``gt.info`` information matrices ``Σ``, in (t, q) order.

    Returns:
        float for one pair, (...,) float64 array for a batch.

    ``ξ = (t, q_xyz)`` of ``inv(T_gt) @ T_est``, ``q`` its unit quaternion (active convention, sign chosen so
    that ``q_w >= 0``; the Matlab code's ``-dcm2quat(R)(2:4)``, Predator's ``nibabel.mat2quat(R)[1:]``).
    On the real fragments ``Σ = Σ_p A_p^T A_p`` with ``A_p = [I | -[p]_x]`` over the overlap points ``p`` of
    fragment i, so the error approximates the mean squared displacement ``|t + q × p|²`` (``q``, the half-angle
    vector, not the rotation vector: rotation errors are weighted by about 1/4).
    """
    relative = np.linalg.inv(_f64(T_gt)) @ _f64(T_est)  # general inverse, as the Matlab and Predator code
    batch = relative.shape[:-2]
    rotations = Rotation.from_matrix(relative[..., :3, :3].reshape(-1, 3, 3))
    quaternions = rotations.as_quat(canonical=True).reshape(*batch, 4)  # (x, y, z, w), w >= 0
    xi = np.concatenate([relative[..., :3, 3], quaternions[..., :3]], axis=-1)
    info = _f64(info)
    error = np.einsum("...i,...ij,...j->...", xi, info, xi) / info[..., 0, 0]
    return _scalar_or_array(error)


def kitti_success(T_gt: ArrayLike, T_est: ArrayLike, rre_threshold: float = 5.0, rte_threshold: float = 2.0) -> bool:
    """KITTI registration success: RRE < 5° and RTE < 2 m (``EvalConfig.rre_threshold / rte_threshold``)."""
    rre, rte = isotropic_transform_error(T_gt, T_est)
    return bool(rre < rre_threshold and rte < rte_threshold)


def evaluate_registration(src_points: ArrayLike, ref_points: ArrayLike, max_correspondence_distance: float,
                          T_ref_src: ArrayLike, ref_tree=None) -> tuple[float, float, np.ndarray]:
    """Open3D's ``evaluate_registration(source, target, d, T)``: each src point mapped by ``T_ref_src`` is paired
    with its nearest ref point if that is within ``d``.

    Args:
        src_points (M, 3), ref_points (N, 3); ref_tree: a ``scipy.spatial.cKDTree`` of ref_points to reuse.
    Returns:
        fitness (share of src points with a pair), inlier_rmse (RMSE of the pairs' distances, 0 if none) and the
        (K, 2) int64 index pairs ``(src_index, ref_index)`` (Open3D's ``correspondence_set`` order).
    """
    from ..data.neighbors import kd_tree

    src = apply_transform(_f64(src_points), _f64(T_ref_src))
    tree = ref_tree if ref_tree is not None else kd_tree(_f64(ref_points))
    if len(src) == 0:
        return 0.0, 0.0, np.zeros((0, 2), dtype=np.int64)
    # workers=-1: the queries are independent, so any number of threads gives the same pairs.
    dist, idx = tree.query(src, k=1, distance_upper_bound=float(max_correspondence_distance), workers=-1)
    hit = np.isfinite(dist)
    pairs = np.stack([np.flatnonzero(hit), idx[hit]], axis=1).astype(np.int64)
    rmse = float(np.sqrt(np.mean(dist[hit] ** 2))) if hit.any() else 0.0
    return float(hit.mean()), rmse, pairs
