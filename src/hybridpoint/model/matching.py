"""Patch (node) matching: superpoint matching with dual normalisation, dual-classes matching and
spectral-matching filtering (paper §2.3, ARCHITECTURE.md §4)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..config import CoarseMatchingConfig
from ..geometry import pairwise_sq_distance


def superpoint_matching(ref_feats: torch.Tensor, src_feats: torch.Tensor, ref_masks: torch.Tensor,
                        src_masks: torch.Tensor, num_correspondences: int, dual_normalization: bool = True
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Top-k node pairs by ``exp(-|f - g|²)`` with optional dual normalisation; empty nodes are dropped.

    Args:
        ref_feats / src_feats: (N, C) / (M, C) L2-normalised node features.
        ref_masks / src_masks: (N,) / (M,) bool, False for nodes with an empty patch.
    Returns:
        ref indices (k,), src indices (k,) (into the given rows), scores (k,), sorted by descending score.
    """
    ref_idx = torch.nonzero(ref_masks, as_tuple=True)[0]  # (N',) non-empty ref nodes
    src_idx = torch.nonzero(src_masks, as_tuple=True)[0]  # (M',)
    empty = ref_idx.new_zeros(0)
    if ref_idx.numel() == 0 or src_idx.numel() == 0:
        return empty, empty, ref_feats.new_zeros(0)
    scores = torch.exp(-pairwise_sq_distance(ref_feats[ref_idx], src_feats[src_idx], normalized=True))  # (N', M')
    if dual_normalization:
        scores = (scores / scores.sum(dim=1, keepdim=True)) * (scores / scores.sum(dim=0, keepdim=True))  # (N', M')
    k = min(num_correspondences, scores.numel())
    top_scores, flat = scores.reshape(-1).topk(k=k, largest=True)  # (k,), (k,) indices into N' * M'
    cols = scores.shape[1]
    return ref_idx[flat // cols], src_idx[flat % cols], top_scores


def spectral_matching_scores(src_xyz: torch.Tensor, ref_xyz: torch.Tensor, inlier_threshold: float = 0.1,
                             num_iterations: int = 10) -> tuple[torch.Tensor, torch.Tensor]:
    """Spatial-consistency compatibility and its leading eigenvector (Leordeanu & Hebert 2005, reference form).

    ``M_ij = max(0, 4.5 - Δ_ij² / (2σ²))`` with ``σ = inlier_threshold / 3`` and ``Δ_ij = |s_i-s_j| - |r_i-r_j|``,
    zero diagonal; the eigenvector by power iteration from ones, renormalised by ``norm + 1e-6``.

    Args:
        src_xyz / ref_xyz: (n, 3) the two ends of n correspondences.
    Returns:
        compatibility (n, n), leading eigenvector (n,).
    """
    sigma = inlier_threshold / 3.0
    src_dist = torch.sqrt((src_xyz[:, None] - src_xyz[None]).pow(2).sum(-1))  # (n, n); the reference's rounding
    ref_dist = torch.sqrt((ref_xyz[:, None] - ref_xyz[None]).pow(2).sum(-1))  # (n, n)
    compat = torch.clamp(4.5 - (src_dist - ref_dist) ** 2 / (2 * sigma**2), min=0.0)  # (n, n)
    compat.fill_diagonal_(0.0)
    return compat, leading_eigenvector(compat, num_iterations)


def leading_eigenvector(compat: torch.Tensor, num_iterations: int = 10) -> torch.Tensor:
    """(n,) power iteration on (n, n) ``compat`` from ones, renormalised by ``norm + 1e-6`` (the reference's)."""
    eig = torch.ones_like(compat[:, :1])  # (n, 1)
    for _ in range(num_iterations):
        eig = compat @ eig  # (n, 1)
        eig = eig / (torch.linalg.norm(eig, dim=0, keepdim=True) + 1e-6)
    return eig[:, 0]


def spectral_matching_mask(src_xyz: torch.Tensor, ref_xyz: torch.Tensor, inlier_threshold: float = 0.1,
                           num_iterations: int = 10, top_ratio: float = 0.1) -> torch.Tensor:
    """Keep the ``int(top_ratio * n)`` correspondences with the largest eigenvector entries. -> (n,) bool."""
    n = src_xyz.shape[0]
    mask = torch.zeros(n, dtype=torch.bool, device=src_xyz.device)
    num_keep = int(top_ratio * n)
    if num_keep == 0:
        return mask
    _, eig = spectral_matching_scores(src_xyz, ref_xyz, inlier_threshold, num_iterations)
    mask[torch.argsort(eig, descending=True)[:num_keep]] = True
    return mask


@dataclass
class NodeMatches:
    """Node correspondences and what produced them (indices local to each cloud's nodes)."""

    ref_indices: torch.Tensor  # (P,)
    src_indices: torch.Tensor  # (P,)
    scores: torch.Tensor  # (P,)
    num_salient_pairs: int = 0  # the first this many pairs come from the salient branch
    debug: dict = field(default_factory=dict)


def dual_classes_matching(ref_feats: torch.Tensor, src_feats: torch.Tensor, ref_points: torch.Tensor,
                          src_points: torch.Tensor, ref_masks: torch.Tensor, src_masks: torch.Tensor,
                          ref_num_salient: int, src_num_salient: int, cfg: CoarseMatchingConfig,
                          sm_threshold: float | None = None) -> NodeMatches:
    """Dual-classes patch matching (ARCHITECTURE.md §4), or plain superpoint matching if ``cfg.dual_matching`` is off.

    The salient × salient and non-salient × non-salient blocks are matched separately, each with its own dual
    normalisation; ``iss_select = int((Rs + Ss) / (N + M) * budget)`` salient pairs are kept, and the first
    ``budget - iss_select`` non-salient candidates are filtered by spectral matching on node coordinates.
    ``cfg.spectral`` chooses which branches are filtered (Table 3 ablations).

    Args:
        ref_feats / src_feats: (N, C) / (M, C) normalised node features.
        ref_points / src_points: (N, 3) / (M, 3) node coordinates.
        ref_masks / src_masks: (N,) / (M,) bool, non-empty nodes.
        ref_num_salient / src_num_salient: the first that many nodes of each cloud are salient.
        sm_threshold: spectral-matching inlier threshold (default ``cfg.sm_inlier_threshold``).
    """
    budget = cfg.num_correspondences
    thresh = cfg.sm_inlier_threshold if sm_threshold is None else sm_threshold

    def sm_filter(r: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return spectral_matching_mask(src_points[s], ref_points[r], thresh, cfg.sm_num_iterations, cfg.sm_top_ratio)

    if not cfg.dual_matching:
        r, s, v = superpoint_matching(ref_feats, src_feats, ref_masks, src_masks, budget, cfg.dual_normalization)
        if cfg.spectral != "none" and r.numel():
            keep = sm_filter(r, s)
            if keep.any():
                r, s, v = r[keep], s[keep], v[keep]
        return NodeMatches(r, s, v, 0)

    rs, ss = ref_num_salient, src_num_salient
    n_total = ref_feats.shape[0] + src_feats.shape[0]
    iss_select = int((rs + ss) / n_total * budget)
    sup_select = budget - iss_select
    # (k_sal,) each: the salient x salient block, nodes [:rs] / [:ss]
    sal_r, sal_s, sal_v = superpoint_matching(ref_feats[:rs], src_feats[:ss], ref_masks[:rs], src_masks[:ss], budget,
                                              cfg.dual_normalization)
    # (k_non,) each: the non-salient block, indices local to nodes [rs:] / [ss:]
    non_r, non_s, non_v = superpoint_matching(ref_feats[rs:], src_feats[ss:], ref_masks[rs:], src_masks[ss:], budget,
                                              cfg.dual_normalization)
    debug = {"coarse_sal": (sal_r, sal_s, sal_v), "coarse_nonsal": (non_r, non_s, non_v),
             "iss_select": iss_select, "sup_select": sup_select}
    sal_r, sal_s, sal_v = sal_r[:iss_select], sal_s[:iss_select], sal_v[:iss_select]
    non_r, non_s, non_v = non_r[:sup_select] + rs, non_s[:sup_select] + ss, non_v[:sup_select]  # back to node indices
    if cfg.spectral in ("salient", "both") and sal_r.numel():
        keep = sm_filter(sal_r, sal_s)
        sal_r, sal_s, sal_v = sal_r[keep], sal_s[keep], sal_v[keep]
    if cfg.spectral in ("nonsalient", "both") and non_r.numel():
        keep = sm_filter(non_r, non_s)
        debug["sm_mask"] = keep
        non_r, non_s, non_v = non_r[keep], non_s[keep], non_v[keep]
    ref_idx = torch.cat([sal_r, non_r])  # (P,) salient pairs first
    src_idx = torch.cat([sal_s, non_s])
    return NodeMatches(ref_idx, src_idx, torch.cat([sal_v, non_v]), int(sal_r.numel()), debug)
