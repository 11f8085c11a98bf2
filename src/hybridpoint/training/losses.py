"""Training losses (ARCHITECTURE.md §7): overlap-aware circle loss on node features and the point-matching NLL.

Ports of GeoTransformer's ``WeightedCircleLoss``, ``CoarseMatchingLoss``, ``FineMatchingLoss`` and
``OverallLoss``; the parity vectors (``losses.json``, ``units.npz`` group f) hold their values.
"""

from __future__ import annotations


import torch
import torch.nn.functional as F

from ..config import LossConfig
from ..geometry import apply_transform, pairwise_sq_distance
from ..model.stages import PairOutput


def weighted_circle_loss(
    pos_masks: torch.Tensor,
    neg_masks: torch.Tensor,
    feat_dists: torch.Tensor,
    pos_margin: float,
    neg_margin: float,
    pos_optimal: float,
    neg_optimal: float,
    log_scale: float,
    pos_scales: torch.Tensor | None = None,
    neg_scales: torch.Tensor | None = None,
) -> torch.Tensor:
    """Circle loss over an (M, S) distance matrix, averaged over a row term and a column term.

    Args:
        pos_masks, neg_masks: (M, S) bool positive / negative pairs.
        feat_dists: (M, S) float feature distances (differentiable).
        pos_scales, neg_scales: optional (M, S) float pair weights (detached with the circle weights).

    Returns:
        Scalar ``(mean_rows softplus(lse_pos + lse_neg) + mean_cols …) / 2 / log_scale``; rows/columns that
        lack a positive or a negative are left out (an empty side gives NaN, as in the reference).
    """
    row_masks = (torch.gt(pos_masks.sum(-1), 0) & torch.gt(neg_masks.sum(-1), 0)).detach()
    col_masks = (torch.gt(pos_masks.sum(-2), 0) & torch.gt(neg_masks.sum(-2), 0)).detach()

    # Non-positives get weight 0 via a -1e5 offset, exactly as the reference (so clamping gives 0).
    pos_weights = torch.clamp_min(feat_dists - 1e5 * (~pos_masks).float() - pos_optimal, 0.0)
    if pos_scales is not None:
        pos_weights = pos_weights * pos_scales
    pos_weights = pos_weights.detach()
    neg_weights = torch.clamp_min(neg_optimal - (feat_dists + 1e5 * (~neg_masks).float()), 0.0)
    if neg_scales is not None:
        neg_weights = neg_weights * neg_scales
    neg_weights = neg_weights.detach()

    pos_logits = log_scale * (feat_dists - pos_margin) * pos_weights
    neg_logits = log_scale * (neg_margin - feat_dists) * neg_weights
    loss_row = F.softplus(torch.logsumexp(pos_logits, dim=-1) + torch.logsumexp(neg_logits, dim=-1)) / log_scale
    loss_col = F.softplus(torch.logsumexp(pos_logits, dim=-2) + torch.logsumexp(neg_logits, dim=-2)) / log_scale
    return (loss_row[row_masks].mean() + loss_col[col_masks].mean()) / 2


def coarse_matching_loss(
    ref_feats_c: torch.Tensor,
    src_feats_c: torch.Tensor,
    gt_node_corr_indices: torch.Tensor,
    gt_node_corr_overlaps: torch.Tensor,
    cfg: LossConfig,
) -> torch.Tensor:
    """Overlap-weighted circle loss on L2-normalised node features.

    Args:
        ref_feats_c (M, C), src_feats_c (S, C): unit-norm node features.
        gt_node_corr_indices (G, 2) int64 (ref, src); gt_node_corr_overlaps (G,) float.

    Positives: overlap > ``cfg.positive_overlap`` weighted by sqrt(overlap); negatives: overlap == 0.
    """
    feat_dists = torch.sqrt(pairwise_sq_distance(ref_feats_c, src_feats_c, normalized=True))
    overlaps = torch.zeros_like(feat_dists)
    overlaps[gt_node_corr_indices[:, 0], gt_node_corr_indices[:, 1]] = gt_node_corr_overlaps.to(overlaps.dtype)
    pos_masks = torch.gt(overlaps, cfg.positive_overlap)
    neg_masks = torch.eq(overlaps, 0)
    pos_scales = torch.sqrt(overlaps * pos_masks.float())
    return weighted_circle_loss(
        pos_masks,
        neg_masks,
        feat_dists,
        cfg.positive_margin,
        cfg.negative_margin,
        cfg.positive_optimal,
        cfg.negative_optimal,
        cfg.log_scale,
        pos_scales=pos_scales,
    )


def fine_matching_loss(
    ref_node_corr_knn_points: torch.Tensor,
    src_node_corr_knn_points: torch.Tensor,
    ref_node_corr_knn_masks: torch.Tensor,
    src_node_corr_knn_masks: torch.Tensor,
    matching_scores: torch.Tensor,
    transform: torch.Tensor,
    positive_radius: float,
) -> torch.Tensor:
    """Negative log-likelihood of the ground-truth assignment under the log-domain Sinkhorn output.

    Args:
        ref/src_node_corr_knn_points (P, K, 3), ref/src_node_corr_knn_masks (P, K) bool;
        matching_scores (P, K+1, K+1) float log-assignment with the dustbin row/column last;
        transform (4, 4) GT src → ref; positive_radius: a GT point match is closer than this.

    Valid points without any GT match are labelled with their dustbin slot.
    """
    src_points = apply_transform(src_node_corr_knn_points, transform)
    dists = pairwise_sq_distance(ref_node_corr_knn_points, src_points)  # (P, K, K)
    valid = ref_node_corr_knn_masks.unsqueeze(2) & src_node_corr_knn_masks.unsqueeze(1)
    gt_corr_map = torch.lt(dists, positive_radius**2) & valid
    slack_rows = torch.eq(gt_corr_map.sum(2), 0) & ref_node_corr_knn_masks
    slack_cols = torch.eq(gt_corr_map.sum(1), 0) & src_node_corr_knn_masks
    labels = torch.zeros_like(matching_scores, dtype=torch.bool)
    labels[:, :-1, :-1] = gt_corr_map
    labels[:, :-1, -1] = slack_rows
    labels[:, -1, :-1] = slack_cols
    return -matching_scores[labels].mean()


def registration_loss(output: PairOutput, transform: torch.Tensor, cfg: LossConfig) -> dict[str, torch.Tensor]:
    """Weighted sum of the coarse and fine losses from a train-mode model output.

    ``output`` needs ``features.ref/src_feats_c``, ``node_corr.gt_indices`` / ``gt_overlaps`` and
    ``point_matches`` (the reference's ``ref_feats_c``, ``gt_node_corr_*``, ``*_node_corr_knn_*`` and
    ``matching_scores``). Returns ``{"coarse_loss", "fine_loss", "loss"}`` (the reference's ``c_loss``,
    ``f_loss``, ``loss``).
    """
    feats, corr, matches = output.features, output.node_corr, output.point_matches
    coarse = coarse_matching_loss(feats.ref_feats_c, feats.src_feats_c, corr.gt_indices, corr.gt_overlaps, cfg)
    fine = fine_matching_loss(
        matches.ref_knn_points, matches.src_knn_points, matches.ref_knn_masks, matches.src_knn_masks,
        matches.matching_scores, transform, cfg.positive_radius,
    )
    loss = cfg.weight_coarse_loss * coarse + cfg.weight_fine_loss * fine
    return {"coarse_loss": coarse, "fine_loss": fine, "loss": loss}
