"""Weighted Procrustes (Kabsch); the rigid-transform helpers live in :mod:`hybridpoint.geometry`.

:func:`weighted_procrustes` is GeoTransformer's ``WeightedProcrustes`` (``modules/registration/procrustes.py``)
operation for operation, so that LGR reproduces the reference transforms (ARCHITECTURE.md §6, parity ``units.npz``
group (d)). All transforms are 4x4 and map *src* into the *ref* frame: ``ref ≈ R @ src + t``.
"""

from __future__ import annotations

import torch


def weighted_procrustes(
    src: torch.Tensor,
    ref: torch.Tensor,
    weights: torch.Tensor | None = None,
    weight_thresh: float = 0.0,
    eps: float = 1e-5,
) -> torch.Tensor:
    """Rigid transform minimising ``Σ w_i |R src_i + t - ref_i|²``.

    Args:
        src: (B, N, 3) or (N, 3) float tensor, points to move.
        ref: same shape as ``src``, their targets.
        weights: (B, N) or (N,) non-negative weights, or None for all ones. Weights below ``weight_thresh``
            are zeroed, then all are divided by ``sum + eps`` (the reference's normalisation: with ``eps > 0``
            the centroids are shrunk towards the origin by the factor ``sum / (sum + eps)``).
        weight_thresh: weights strictly below it count as 0.
        eps: added to the weight sum. RANSAC passes 0 for an unbiased fit (its weight sums are > 0).

    Returns:
        (B, 4, 4) or (4, 4) transform src -> ref, same dtype and device as ``src``.

    Like the reference, the 3x3 SVD runs on the CPU (``torch.svd`` == ``torch.linalg.svd``, reduced, with
    ``V = Vh^T``) and the reflection is fixed with ``diag(1, 1, sign(det(V U^T)))``. With all weights zero
    the centroids and ``H`` are exactly 0; LAPACK then returns ``U = V = I``, so the result is the identity
    (never NaN), as in the reference.
    """
    squeeze = src.ndim == 2
    if squeeze:
        src, ref = src.unsqueeze(0), ref.unsqueeze(0)
        weights = None if weights is None else weights.unsqueeze(0)
    batch_size = src.shape[0]
    if weights is None:
        weights = torch.ones_like(src[:, :, 0])
    weights = torch.where(weights < weight_thresh, torch.zeros_like(weights), weights)
    weights = (weights / (weights.sum(dim=1, keepdim=True) + eps)).unsqueeze(2)  # (B, N, 1)

    src_centroid = (src * weights).sum(dim=1, keepdim=True)  # (B, 1, 3)
    ref_centroid = (ref * weights).sum(dim=1, keepdim=True)
    src_centered = src - src_centroid
    ref_centered = ref - ref_centroid

    H = src_centered.transpose(1, 2) @ (weights * ref_centered)  # (B, 3, 3)
    U, _, Vh = torch.linalg.svd(H.cpu(), full_matrices=False)
    Ut, V = U.transpose(1, 2).to(src.device), Vh.transpose(1, 2).to(src.device)
    eye = torch.eye(3, dtype=src.dtype, device=src.device).repeat(batch_size, 1, 1)
    eye[:, -1, -1] = torch.sign(torch.det(V @ Ut))
    R = V @ eye @ Ut
    t = (ref_centroid.transpose(1, 2) - R @ src_centroid.transpose(1, 2)).squeeze(2)

    transform = torch.eye(4, dtype=src.dtype, device=src.device).repeat(batch_size, 1, 1)
    transform[:, :3, :3] = R
    transform[:, :3, 3] = t
    return transform.squeeze(0) if squeeze else transform
