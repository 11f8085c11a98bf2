"""Local-to-global registration (GeoTransformer's LGR, ARCHITECTURE.md §6).

Dense correspondences come from mutual top-k of each patch's assignment matrix; every patch with enough of
them proposes one weighted-Procrustes transform; the hypothesis with most inliers over all correspondences is
refined by ``num_refinement_steps`` re-weighted fits.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..config import FineMatchingConfig
from ..geometry import apply_transform
from .procrustes import weighted_procrustes

_CACHE_FLOATS = 1 << 19  # a block of this many floats (2 MB) stays in a core's L2 cache
_LOG_TINY = -87.0  # exp(-87) = 1.6e-38 > float32's smallest normal (1.2e-38)


@dataclass
class LGRResult:
    ref_corr_points: torch.Tensor  # (C, 3)
    src_corr_points: torch.Tensor  # (C, 3)
    corr_scores: torch.Tensor  # (C,)
    transform: torch.Tensor  # (4, 4) maps src into ref
    debug: dict = field(default_factory=dict)


def correspondence_matrix(score_mat: torch.Tensor, ref_knn_masks: torch.Tensor, src_knn_masks: torch.Tensor,
                          k: int, confidence_threshold: float, mutual: bool = True) -> torch.Tensor:
    """Entries that are among the k largest of their row and (mutual) / or their column, above the threshold.

    Args:
        score_mat: (P, K, K) probabilities.
        ref_knn_masks / src_knn_masks: (P, K) bool.
    Returns:
        (P, K, K) bool.
    """
    k_row = min(k, score_mat.shape[2])
    k_col = min(k, score_mat.shape[1])
    row_vals, row_idx = score_mat.topk(k=k_row, dim=2)  # (P, K, k_row)
    ref_sel = torch.zeros_like(score_mat).scatter_(2, row_idx, row_vals) > confidence_threshold  # (P, K, K)
    col_vals, col_idx = score_mat.topk(k=k_col, dim=1)  # (P, k_col, K)
    src_sel = torch.zeros_like(score_mat).scatter_(1, col_idx, col_vals) > confidence_threshold
    corr = (ref_sel & src_sel) if mutual else (ref_sel | src_sel)
    return corr & (ref_knn_masks.unsqueeze(2) & src_knn_masks.unsqueeze(1))  # (P, K, K) & (P, K, 1) & (P, 1, K)


def _inlier_scores(ref: torch.Tensor, src: torch.Tensor, scores: torch.Tensor, transform: torch.Tensor,
                   radius: float) -> torch.Tensor:
    residuals = torch.linalg.norm(ref - apply_transform(src, transform), dim=-1)  # (C,)
    return scores * (residuals < radius).to(scores.dtype)


def _residuals(ref: torch.Tensor, src: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """|ref - T src| of the (V, 3) correspondences under each of the (h, 4, 4) transforms: (h, V)."""
    return torch.linalg.norm(ref - apply_transform(src.unsqueeze(0), transforms), dim=2)


def _inlier_counts(ref: torch.Tensor, src: torch.Tensor, transforms: torch.Tensor, radius: float) -> torch.Tensor:
    """How many of the (V, 3) correspondences each of the (H, 4, 4) transforms maps within ``radius``: (H,).

    In blocks of hypotheses whose (h, V, 3) residuals stay in the cache: the same residuals as all H at once,
    without (H, V, 3) temporaries of tens of MB."""
    block = max(1, _CACHE_FLOATS // max(1, 3 * len(ref)))
    return torch.cat([(_residuals(ref, src, transforms[i:i + block]) < radius).sum(1)
                      for i in range(0, len(transforms), block)])


def local_to_global_registration(ref_knn_points: torch.Tensor, src_knn_points: torch.Tensor,
                                 ref_knn_masks: torch.Tensor, src_knn_masks: torch.Tensor,
                                 score_mat: torch.Tensor, node_scores: torch.Tensor | None,
                                 cfg: FineMatchingConfig) -> LGRResult:
    """
    Args:
        ref_knn_points / src_knn_points: (P, K, 3) patch points of the matched node pairs.
        ref_knn_masks / src_knn_masks: (P, K) bool.
        score_mat: (P, K, K) log assignment (dustbin removed), or (P, K+1, K+1) with ``cfg.use_dustbin``.
        node_scores: (P,) node-pair scores (used with ``cfg.use_global_score``).
    Returns:
        all dense correspondences (``nonzero`` row-major order) with their probability, and the transform.
    """
    # Non-finite probabilities only come from a broken model (e.g. exploding random weights): drop them.
    # Log-probabilities below float32's smallest normal (masked entries are ~-1e12) are raised to it first: exp's
    # subnormal path is ~10x slower, and a probability of 1.6e-38 instead of 0 passes no confidence threshold.
    score_mat = torch.exp(score_mat.clamp(min=_LOG_TINY)).nan_to_num(nan=0.0, posinf=0.0)  # (P, K(+1), K(+1))
    corr_mat = correspondence_matrix(score_mat, ref_knn_masks, src_knn_masks, cfg.topk, cfg.confidence_threshold,
                                     cfg.mutual)
    if cfg.use_dustbin:
        corr_mat = corr_mat[:, :-1, :-1]
        score_mat = score_mat[:, :-1, :-1]
    if cfg.use_global_score and node_scores is not None:
        score_mat = score_mat * node_scores.view(-1, 1, 1)
    score_mat = score_mat * corr_mat.to(score_mat.dtype)

    patch_idx, ref_idx, src_idx = torch.nonzero(corr_mat, as_tuple=True)  # (C,) each, row-major
    ref_corr = ref_knn_points[patch_idx, ref_idx]  # (C, 3)
    src_corr = src_knn_points[patch_idx, src_idx]  # (C, 3)
    scores = score_mat[patch_idx, ref_idx, src_idx]  # (C,)
    debug: dict = {"corr_mat_nonzero": torch.stack([patch_idx, ref_idx, src_idx], 1)}
    if scores.numel() == 0:
        eye = torch.eye(4, dtype=ref_knn_points.dtype, device=ref_knn_points.device)
        return LGRResult(ref_corr, src_corr, scores, eye, {**debug, "failed": True})

    if cfg.correspondence_limit is not None and scores.numel() > cfg.correspondence_limit:
        ver_scores, sel = scores.topk(k=cfg.correspondence_limit, largest=True)
        ver_ref, ver_src = ref_corr[sel], src_corr[sel]
    else:
        ver_scores, ver_ref, ver_src = scores, ref_corr, src_corr

    # Correspondences of one patch are consecutive (row-major nonzero): one chunk per patch.
    counts = torch.bincount(patch_idx, minlength=corr_mat.shape[0])  # (P,) correspondences per patch
    present = counts > 0
    starts = torch.cumsum(counts, 0) - counts
    keep = counts[present] >= cfg.correspondence_threshold
    chunk_starts, chunk_counts = starts[present][keep], counts[present][keep]  # (H,) one hypothesis each
    debug["chunks"] = torch.stack([chunk_starts, chunk_starts + chunk_counts], 1)
    refinements = []
    if chunk_counts.numel() > 0:
        max_corr = int(chunk_counts.max())
        offsets = torch.arange(max_corr, device=scores.device)
        valid = offsets.unsqueeze(0) < chunk_counts.unsqueeze(1)  # (H, max_corr)
        gather = (chunk_starts.unsqueeze(1) + offsets.unsqueeze(0)).clamp(max=scores.numel() - 1)  # (H, max_corr)
        batch_ref = ref_corr[gather] * valid.unsqueeze(-1)  # (H, max_corr, 3), padding zeroed
        batch_src = src_corr[gather] * valid.unsqueeze(-1)
        batch_w = scores[gather] * valid  # (H, max_corr)
        local = weighted_procrustes(batch_src, batch_ref, batch_w)  # (H, 4, 4)
        inlier_counts = _inlier_counts(ver_ref, ver_src, local, cfg.acceptance_radius)  # (H,)
        best = int(inlier_counts.argmax())
        cur_scores = ver_scores * (_residuals(ver_ref, ver_src, local[best:best + 1])[0] < cfg.acceptance_radius).to(
            ver_scores.dtype)
        debug.update(local_transforms=local, local_inlier_counts=inlier_counts, best_index=best)
    else:
        transform = weighted_procrustes(ver_src, ver_ref, ver_scores)
        refinements.append(transform)
        cur_scores = _inlier_scores(ver_ref, ver_src, ver_scores, transform, cfg.acceptance_radius)
    transform = weighted_procrustes(ver_src, ver_ref, cur_scores)
    refinements.append(transform)
    for _ in range(cfg.num_refinement_steps - 1):
        cur_scores = _inlier_scores(ver_ref, ver_src, ver_scores, transform, cfg.acceptance_radius)
        transform = weighted_procrustes(ver_src, ver_ref, cur_scores)
        refinements.append(transform)
    debug["refinement_transforms"] = torch.stack(refinements)
    return LGRResult(ref_corr, src_corr, scores, transform, debug)
