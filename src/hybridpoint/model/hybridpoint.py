"""The HybridPoint network (and GeoTransformer, its ``variant="geotransformer"`` preset).

points → pyramid with hybrid nodes (data pipeline) → KPConv-FPN → geometric transformer → dual-classes
node matching → patches → Sinkhorn → LGR. Inference never reads ground truth; the GT transform is only
used in training (sampled GT node pairs for the patches, and the losses).
"""

from __future__ import annotations

import time
from contextlib import contextmanager

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import Config
from ..registration.lgr import local_to_global_registration
from .backbone import KPConvFPN
from .matching import dual_classes_matching
from .patches import gather_patch_points, get_node_correspondences, point_to_node_partition
from .sinkhorn import LearnableLogOptimalTransport
from .transformer import GeometricTransformer


class HybridPoint(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        if cfg.has_in_project:
            # Created and never used by the reference; kept so official checkpoints load strictly.
            self.in_project = nn.Linear(1024, 256)
        self.backbone = KPConvFPN(cfg.backbone, cfg.pyramid)
        self.transformer = GeometricTransformer(cfg.transformer)
        self.optimal_transport = LearnableLogOptimalTransport(cfg.fine.num_sinkhorn_iterations)
        if cfg.fine.separate_cost_matrices:
            # The paper's M^sap / M^nsap (not in the reference code): one feature head per node class.
            d = cfg.backbone.output_dim
            self.fine_heads = nn.ModuleDict({"salient": nn.Linear(d, d), "nonsalient": nn.Linear(d, d)})

    def forward(self, batch: dict, transforms: list[torch.Tensor] | None = None,
                timings: dict | None = None, rng: np.random.Generator | None = None) -> list[dict]:
        """
        Args:
            batch: the pyramid as tensors (``Pyramid.to_torch``): ``points``, ``lengths``, ``neighbors``,
                ``subsampling``, ``upsampling`` (lists per level), ``features`` (N0, 1), ``num_salient`` (C,).
                Clouds are stacked ``[ref0, src0, ref1, src1, ...]``.
            transforms: GT (4, 4) per pair, src → ref. Needed in training (GT patches, losses); in eval mode
                only used to report ``gt_node_corr_*``.
            timings: if given, receives seconds per stage.
            rng: numpy generator for the training-time sampling of GT node pairs.
        Returns:
            one output dict per pair (reference key names).
        """
        timer = _Timer(timings)
        points, lengths = batch["points"], batch["lengths"]
        with timer("backbone"):
            feats_list = self.backbone(batch["features"], points, batch["neighbors"], batch["subsampling"],
                                       batch["upsampling"])
        feats_c, feats_f = feats_list[-1], feats_list[0]
        num_pairs = lengths[0].shape[0] // 2
        outputs = []
        offsets_c = _offsets(lengths[-1])
        offsets_f = _offsets(lengths[1])
        offsets_0 = _offsets(lengths[0])
        for p in range(num_pairs):
            r, s = 2 * p, 2 * p + 1
            out = {
                "ref_points_c": points[-1][offsets_c[r]:offsets_c[r + 1]],
                "src_points_c": points[-1][offsets_c[s]:offsets_c[s + 1]],
                "ref_points_f": points[1][offsets_f[r]:offsets_f[r + 1]],
                "src_points_f": points[1][offsets_f[s]:offsets_f[s + 1]],
                "ref_points": points[0][offsets_0[r]:offsets_0[r + 1]],
                "src_points": points[0][offsets_0[s]:offsets_0[s + 1]],
                "ref_feats_f": feats_f[offsets_f[r]:offsets_f[r + 1]],
                "src_feats_f": feats_f[offsets_f[s]:offsets_f[s + 1]],
                "backbone_feats_c": (feats_c[offsets_c[r]:offsets_c[r + 1]], feats_c[offsets_c[s]:offsets_c[s + 1]]),
            }
            num_salient = batch["num_salient"]
            out["ref_length_iss"], out["src_length_iss"] = int(num_salient[r]), int(num_salient[s])
            transform = transforms[p] if transforms is not None else None
            outputs.append(self.match_pair(out, transform, timer, rng))
        return outputs

    def match_pair(self, out: dict, transform: torch.Tensor | None, timer: "_Timer",
                   rng: np.random.Generator | None = None) -> dict:
        """Everything after the backbone, for one pair (``out`` holds its points and backbone features)."""
        cfg = self.cfg
        ref_c, src_c = out["ref_points_c"], out["src_points_c"]
        ref_f, src_f = out["ref_points_f"], out["src_points_f"]
        k = cfg.fine.num_points_in_patch
        with timer("patches"):
            _, ref_node_masks, ref_knn_idx, ref_knn_masks = point_to_node_partition(ref_f, ref_c, k)
            _, src_node_masks, src_knn_idx, src_knn_masks = point_to_node_partition(src_f, src_c, k)
            ref_knn_points = gather_patch_points(ref_f, ref_knn_idx)
            src_knn_points = gather_patch_points(src_f, src_knn_idx)
        out.update(ref_node_masks=ref_node_masks, src_node_masks=src_node_masks,
                   ref_node_knn_indices=ref_knn_idx, src_node_knn_indices=src_knn_idx,
                   ref_node_knn_masks=ref_knn_masks, src_node_knn_masks=src_knn_masks)
        if transform is not None:
            with timer("gt_node_correspondences"):
                gt_idx, gt_ovl = get_node_correspondences(
                    ref_c, src_c, ref_knn_points, src_knn_points, transform, cfg.loss.ground_truth_matching_radius,
                    ref_masks=ref_node_masks, src_masks=src_node_masks, ref_knn_masks=ref_knn_masks,
                    src_knn_masks=src_knn_masks)
            out["gt_node_corr_indices"], out["gt_node_corr_overlaps"] = gt_idx, gt_ovl

        with timer("transformer"):
            ref_feats_c, src_feats_c = out.pop("backbone_feats_c")
            ref_t, src_t = self.transformer(ref_c.unsqueeze(0), src_c.unsqueeze(0), ref_feats_c.unsqueeze(0),
                                            src_feats_c.unsqueeze(0))
            out["transformer_ref_feats_out"], out["transformer_src_feats_out"] = ref_t[0], src_t[0]
            ref_norm = F.normalize(ref_t[0], p=2, dim=1)
            src_norm = F.normalize(src_t[0], p=2, dim=1)
            out["ref_feats_c"], out["src_feats_c"] = ref_norm, src_norm

        with timer("coarse_matching"), torch.no_grad():
            sm_threshold = None
            if cfg.coarse.sm_scale_aware:
                sm_threshold = 0.5 * cfg.pyramid.voxel_size(cfg.pyramid.num_stages - 1)
            matches = dual_classes_matching(ref_norm, src_norm, ref_c, src_c, ref_node_masks, src_node_masks,
                                            out["ref_length_iss"], out["src_length_iss"], cfg.coarse, sm_threshold)
        out["ref_node_corr_indices"], out["src_node_corr_indices"] = matches.ref_indices, matches.src_indices
        out["node_corr_scores"] = matches.scores
        out["num_salient_node_corr"] = matches.num_salient_pairs
        out["coarse_debug"] = matches.debug
        patch_ref, patch_src, patch_scores = matches.ref_indices, matches.src_indices, matches.scores
        if self.training:
            if transform is None:
                raise ValueError("training needs the ground-truth transform of every pair")
            patch_ref, patch_src, patch_scores = sample_gt_node_pairs(
                out["gt_node_corr_indices"], out["gt_node_corr_overlaps"], cfg.coarse.num_targets,
                cfg.coarse.overlap_threshold, rng)
            out["sampled_node_corr_overlaps"] = patch_scores
        out["patch_ref_node_indices"], out["patch_src_node_indices"] = patch_ref, patch_src

        if patch_ref.numel() == 0:
            out["failed"] = "no node correspondence"
            return self._empty_fine(out)

        with timer("fine_matching"):
            ref_corr_knn_idx, src_corr_knn_idx = ref_knn_idx[patch_ref], src_knn_idx[patch_src]
            ref_corr_masks, src_corr_masks = ref_knn_masks[patch_ref], src_knn_masks[patch_src]
            out["ref_node_corr_knn_points"] = ref_knn_points[patch_ref]
            out["src_node_corr_knn_points"] = src_knn_points[patch_src]
            out["ref_node_corr_knn_masks"], out["src_node_corr_knn_masks"] = ref_corr_masks, src_corr_masks
            ref_patch_feats = gather_patch_points(out["ref_feats_f"], ref_corr_knn_idx)
            src_patch_feats = gather_patch_points(out["src_feats_f"], src_corr_knn_idx)
            if cfg.fine.separate_cost_matrices:
                salient = (patch_ref < out["ref_length_iss"]) & (patch_src < out["src_length_iss"])
                ref_patch_feats = self._class_features(ref_patch_feats, salient)
                src_patch_feats = self._class_features(src_patch_feats, salient)
            scores = torch.einsum("bnd,bmd->bnm", ref_patch_feats, src_patch_feats)
            scores = scores / ref_patch_feats.shape[-1] ** 0.5
            out["sinkhorn_input_scores"] = scores
            out["matching_scores"] = self.optimal_transport(scores, ref_corr_masks, src_corr_masks)

        with timer("registration"), torch.no_grad():
            score_mat = out["matching_scores"]
            if not cfg.fine.use_dustbin:
                score_mat = score_mat[:, :-1, :-1]
            lgr = local_to_global_registration(out["ref_node_corr_knn_points"], out["src_node_corr_knn_points"],
                                               ref_corr_masks, src_corr_masks, score_mat.detach(), patch_scores,
                                               cfg.fine)
        out.update(ref_corr_points=lgr.ref_corr_points, src_corr_points=lgr.src_corr_points,
                   corr_scores=lgr.corr_scores, estimated_transform=lgr.transform, lgr_debug=lgr.debug)
        if lgr.debug.get("failed"):
            out["failed"] = "no dense correspondence"
        return out

    def _class_features(self, feats: torch.Tensor, salient: torch.Tensor) -> torch.Tensor:
        """(P, K, C) patch features through the salient head where ``salient`` (P,) holds, else the other one."""
        sal = self.fine_heads["salient"](feats)
        non = self.fine_heads["nonsalient"](feats)
        return torch.where(salient[:, None, None], sal, non)

    @staticmethod
    def _empty_fine(out: dict) -> dict:
        ref = out["ref_points_c"]
        out.update(ref_corr_points=ref.new_zeros((0, 3)), src_corr_points=ref.new_zeros((0, 3)),
                   corr_scores=ref.new_zeros(0), estimated_transform=torch.eye(4, dtype=ref.dtype, device=ref.device))
        return out


def sample_gt_node_pairs(gt_indices: torch.Tensor, gt_overlaps: torch.Tensor, num_targets: int,
                         overlap_threshold: float, rng: np.random.Generator | None = None):
    """Training-time patches: at most ``num_targets`` random GT node pairs with overlap > threshold.

    Returns ref indices (T,), src indices (T,), overlaps (T,).
    """
    keep = gt_overlaps > overlap_threshold
    idx, ovl = gt_indices[keep], gt_overlaps[keep]
    if idx.shape[0] > num_targets:
        rng = rng if rng is not None else np.random.default_rng()
        sel = torch.from_numpy(rng.choice(idx.shape[0], num_targets, replace=False)).to(idx.device)
        idx, ovl = idx[sel], ovl[sel]
    return idx[:, 0], idx[:, 1], ovl


def _offsets(lengths: torch.Tensor) -> list[int]:
    return [0] + torch.cumsum(lengths, 0).tolist()


class _Timer:
    def __init__(self, store: dict | None):
        self.store = store

    @contextmanager
    def __call__(self, name: str):
        if self.store is None:
            yield
            return
        start = time.perf_counter()
        yield
        self.store[name] = self.store.get(name, 0.0) + time.perf_counter() - start
