"""Local-to-global registration (GeoTransformer's LGR, ARCHITECTURE.md §6).

Dense correspondences come from mutual top-k of each patch's assignment matrix; every patch with enough of
them proposes one weighted-Procrustes transform; the hypothesis with most inliers over all correspondences is
refined by ``num_refinement_steps`` re-weighted fits.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..config import FineMatchingConfig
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
    # As 0/1 bytes: torch's broadcasting bool kernels are ~10x slower than uint8 arithmetic on CPU.
    ref_sel = _top_k_above(score_mat, k, 2, confidence_threshold).view(torch.uint8)  # (P, K, K)
    src_sel = _top_k_above(score_mat, k, 1, confidence_threshold).view(torch.uint8)
    corr = (ref_sel * src_sel) if mutual else (ref_sel | src_sel)
    masks = ref_knn_masks.to(torch.uint8).unsqueeze(2) * src_knn_masks.to(torch.uint8).unsqueeze(1)  # (P, K, K)
    return corr.mul_(masks).view(torch.bool)


def _top_k_above(scores: torch.Tensor, k: int, dim: int, threshold: float) -> torch.Tensor:
    """(P, N, M) bool: entries above ``threshold`` that are among the k largest along ``dim`` (1 or 2), exactly
    the reference's ``scatter(topk) > threshold``, ties included.

    Where a line has at most k entries above the threshold, all of them are among its k largest (each is larger
    than every other entry), so ``topk`` only runs on the few lines with more. (A probability line holds at most
    1 / threshold of them; torch's CPU topk over many short lines costs ~20x the comparison.)"""
    above = scores > threshold
    if k >= scores.shape[dim]:
        return above
    crowded = above.view(torch.uint8).sum(dim, dtype=torch.int32) > k  # (P, M) or (P, N): where the top k decides
    if bool(crowded.any()):
        p, line = torch.nonzero(crowded, as_tuple=True)
        lines = scores[p, :, line] if dim == 1 else scores[p, line]  # (L, N) or (L, M)
        top = torch.zeros_like(lines, dtype=torch.bool).scatter_(1, lines.topk(k=k, dim=1)[1], True)
        if dim == 1:
            above[p, :, line] &= top
        else:
            above[p, line] &= top
    return above


class _InlierTest:
    """Whether ``|ref - (R src + t)| < radius`` for fixed (V, 3) correspondences under many transforms.

    One (h, 26) x (26, V) GEMM in float64 instead of (h, V, 3) residuals: with both clouds centred,
    ``|q - R p - t|² = |q|² + pᵀ(RᵀR)p + |t|² - 2 q·t + 2 (Rᵀt)·p - 2 qᵀR p``, where ``qᵀR p`` and ``pᵀ(RᵀR)p``
    are dot products of flattened matrices with the outer products q pᵀ and p pᵀ. That holds for any R (a float32
    rotation is orthonormal to ~1e-7 only, too little to replace ``|R p|²`` by ``|p|²``), and its round-off
    (~1e-14 m² at these extents) is far below a float32 residual's: it decides as the float32 reference does
    except within float32 round-off of the radius."""

    def __init__(self, ref: torch.Tensor, src: torch.Tensor, radius: float):
        wide = torch.float32 if ref.device.type == "mps" else torch.float64  # MPS has no float64
        ref, src = ref.to(wide), src.to(wide)
        self.ref_centre, self.src_centre = ref.mean(0), src.mean(0)
        q, p = ref - self.ref_centre, src - self.src_centre  # (V, 3) each
        self.per_corr = torch.cat([(q.unsqueeze(2) * p.unsqueeze(1)).reshape(-1, 9),
                                   (p.unsqueeze(2) * p.unsqueeze(1)).reshape(-1, 9), q, p,
                                   q.square().sum(1, keepdim=True), q.new_ones(len(q), 1)], 1).T.contiguous()  # (26, V)
        self.radius_sq = float(radius) ** 2

    def __call__(self, transforms: torch.Tensor) -> torch.Tensor:
        """(h, 4, 4) transforms src → ref -> (h, V) bool."""
        T = transforms.to(self.per_corr.dtype)
        R = T[:, :3, :3]
        t = T[:, :3, 3] + R @ self.src_centre - self.ref_centre  # (h, 3): the translation between the centred clouds
        Rt = R.transpose(1, 2)
        per_hyp = torch.cat([-2.0 * R.reshape(-1, 9), (Rt @ R).reshape(-1, 9), -2.0 * t,
                             2.0 * (Rt @ t.unsqueeze(2)).squeeze(2), t.new_ones(len(t), 1),
                             t.square().sum(1, keepdim=True)], 1)  # (h, 26)
        return (per_hyp @ self.per_corr) < self.radius_sq  # (h, V): squared residuals against radius²

    def counts(self, transforms: torch.Tensor) -> torch.Tensor:
        """(H, 4, 4) -> (H,) inliers each, in blocks of hypotheses whose (h, V) residuals stay in the cache."""
        block = max(1, _CACHE_FLOATS // max(1, 2 * self.per_corr.shape[1]))  # float64: two floats an entry
        return torch.cat([self(transforms[i:i + block]).sum(1) for i in range(0, len(transforms), block)])

    def scores(self, scores: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
        """The (V,) ``scores`` zeroed where the (4, 4) transform leaves a correspondence outside the radius."""
        return scores * self(transform.unsqueeze(0))[0].to(scores.dtype)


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

    inliers = _InlierTest(ver_ref, ver_src, cfg.acceptance_radius)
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
        inlier_counts = inliers.counts(local)  # (H,)
        best = int(inlier_counts.argmax())
        cur_scores = inliers.scores(ver_scores, local[best])
        debug.update(local_transforms=local, local_inlier_counts=inlier_counts, best_index=best)
    else:
        transform = weighted_procrustes(ver_src, ver_ref, ver_scores)
        refinements.append(transform)
        cur_scores = inliers.scores(ver_scores, transform)
    transform = weighted_procrustes(ver_src, ver_ref, cur_scores)
    refinements.append(transform)
    for _ in range(cfg.num_refinement_steps - 1):
        cur_scores = inliers.scores(ver_scores, transform)
        transform = weighted_procrustes(ver_src, ver_ref, cur_scores)
        refinements.append(transform)
    debug["refinement_transforms"] = torch.stack(refinements)
    return LGRResult(ref_corr, src_corr, scores, transform, debug)
