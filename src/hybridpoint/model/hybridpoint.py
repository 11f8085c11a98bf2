"""The HybridPoint network (and GeoTransformer, its ``variant="geotransformer"`` preset).

points → pyramid with hybrid nodes (data pipeline) → KPConv-FPN → geometric transformer → dual-classes
node matching → patches → Sinkhorn → LGR. Inference never reads ground truth; the GT transform is only
used in training (sampled GT node pairs for the patches, and the losses).
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import replace

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import Config
from ..registration.lgr import local_to_global_registration
from .backbone import KPConvFPN, ReferenceCache
from .matching import NodeMatches, dual_classes_matching
from .patches import gather_patch_points, get_node_correspondences, point_to_node_partition
from .sinkhorn import LearnableLogOptimalTransport
from .stages import Features, NodeCorrespondences, Nodes, PairOutput, Patches, PointMatches, Registration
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
                timings: dict | None = None, rng: np.random.Generator | None = None,
                reference: ReferenceCache | None = None) -> list[PairOutput]:
        """
        Args:
            batch: the pyramid as tensors (``Pyramid.to_torch``): ``points``, ``lengths``, ``neighbors``,
                ``subsampling``, ``upsampling`` (lists per level), ``features`` (N0, 1), ``num_salient`` (C,).
                Clouds are stacked ``[ref0, src0, ref1, src1, ...]``.
            transforms: GT (4, 4) per pair, src → ref. Needed in training (GT patches, losses); in eval mode
                only used to report the ground-truth node pairs.
            timings: if given, receives seconds per stage.
            rng: numpy generator for the training-time sampling of GT node pairs.
            reference: one pair only: an empty cache records the reference's backbone share, a filled one (from a
                pass over the same reference) runs the backbone on the source's rows only (rotation search).
        Returns:
            one :class:`~hybridpoint.model.stages.PairOutput` per pair (``to_reference_dict()`` for the
            reference's key names).
        """
        timer = _Timer(timings)
        points, lengths = batch["points"], batch["lengths"]
        with timer("backbone"):
            inputs = (batch["features"], points, batch["neighbors"], batch["subsampling"], batch["upsampling"])
            if reference is None:
                feats_list = self.backbone(*inputs, lengths)
            else:
                if lengths[0].shape[0] != 2:
                    raise ValueError("a ReferenceCache serves one [ref, src] pair")
                feats_list = self.backbone.forward_with_reference(*inputs, [int(n[0]) for n in lengths], reference)
        feats_c, feats_f = feats_list[-1], feats_list[0]
        num_pairs = lengths[0].shape[0] // 2
        outputs = []
        offsets_c = _offsets(lengths[-1])
        offsets_f = _offsets(lengths[1])
        offsets_0 = _offsets(lengths[0])
        num_salient = batch["num_salient"]
        for p in range(num_pairs):
            r, s = 2 * p, 2 * p + 1
            nodes = Nodes(
                ref_points=points[0][offsets_0[r]:offsets_0[r + 1]],
                src_points=points[0][offsets_0[s]:offsets_0[s + 1]],
                ref_points_f=points[1][offsets_f[r]:offsets_f[r + 1]],
                src_points_f=points[1][offsets_f[s]:offsets_f[s + 1]],
                ref_points_c=points[-1][offsets_c[r]:offsets_c[r + 1]],
                src_points_c=points[-1][offsets_c[s]:offsets_c[s + 1]],
                ref_num_salient=int(num_salient[r]), src_num_salient=int(num_salient[s]),
            )
            features = Features(ref_feats_f=feats_f[offsets_f[r]:offsets_f[r + 1]],
                                src_feats_f=feats_f[offsets_f[s]:offsets_f[s + 1]])
            backbone_c = (feats_c[offsets_c[r]:offsets_c[r + 1]], feats_c[offsets_c[s]:offsets_c[s + 1]])
            transform = transforms[p] if transforms is not None else None
            outputs.append(self.match_pair(nodes, features, backbone_c, transform, timer, rng, reference))
        return outputs

    def match_pair(self, nodes: Nodes, features: Features, backbone_c: tuple[torch.Tensor, torch.Tensor],
                   transform: torch.Tensor | None, timer: "_Timer", rng: np.random.Generator | None = None,
                   reference: ReferenceCache | None = None) -> PairOutput:
        """Everything after the backbone, for one pair: §5 partition, §3 transformer, §4 node matching, §5 point
        matching, §6 registration (``backbone_c``: the nodes' backbone features, (N, C_c) and (M, C_c)).
        ``reference``: the pair's cache (:meth:`forward`), which also keeps what a rigid move of the source leaves
        unchanged: the partition and both clouds' geometric embeddings."""
        out = PairOutput(nodes=nodes, features=features)
        with timer("patches"):
            out.patches = self.partition(nodes, reference)
        if transform is not None:
            with timer("gt_node_correspondences"):
                out.node_corr.gt_indices, out.node_corr.gt_overlaps = self.ground_truth_node_pairs(
                    nodes, out.patches, transform)
        with timer("transformer"):
            self.encode_nodes(nodes, features, *backbone_c, reference)
        with timer("coarse_matching"), torch.no_grad():
            matches = self.match_nodes(nodes, out.patches, features)
        corr = out.node_corr
        corr.ref_indices, corr.src_indices, corr.scores = matches.ref_indices, matches.src_indices, matches.scores
        corr.num_salient, corr.debug = matches.num_salient_pairs, matches.debug
        corr.patch_ref, corr.patch_src, corr.patch_scores = matches.ref_indices, matches.src_indices, matches.scores
        if self.training:
            if transform is None:
                raise ValueError("training needs the ground-truth transform of every pair")
            corr.patch_ref, corr.patch_src, corr.patch_scores = sample_gt_node_pairs(
                corr.gt_indices, corr.gt_overlaps, self.cfg.coarse.num_targets, self.cfg.coarse.overlap_threshold, rng)
            corr.sampled_overlaps = corr.patch_scores

        if corr.patch_ref.numel() == 0:
            out.failed = "no node correspondence"
            out.registration = _empty_registration(nodes.ref_points_c)
            return out
        with timer("fine_matching"):
            out.point_matches = self.match_points(nodes, out.patches, features, corr)
        with timer("registration"), torch.no_grad():
            out.registration = self.register_points(out.point_matches, corr)
        if out.registration.debug.get("failed"):
            out.failed = "no dense correspondence"
        return out

    def partition(self, nodes: Nodes, reference: ReferenceCache | None = None) -> Patches:
        """§5: each fine point to its nearest node; each node's K nearest points, with their coordinates. With a
        filled ``reference`` cache, the indices of its first pass (distances within a cloud do not change when the
        source moves rigidly) and the source's coordinates of now."""
        ref_f, src_f = nodes.ref_points_f, nodes.src_points_f
        if reference is not None and reference.patches is not None:
            return replace(reference.patches,
                           src_knn_points=gather_patch_points(src_f, reference.patches.src_knn_indices))
        k = self.cfg.fine.num_points_in_patch
        _, ref_node_masks, ref_knn_idx, ref_knn_masks = point_to_node_partition(ref_f, nodes.ref_points_c, k)
        _, src_node_masks, src_knn_idx, src_knn_masks = point_to_node_partition(src_f, nodes.src_points_c, k)
        patches = Patches(ref_node_masks, src_node_masks, ref_knn_idx, src_knn_idx, ref_knn_masks, src_knn_masks,
                          gather_patch_points(ref_f, ref_knn_idx), gather_patch_points(src_f, src_knn_idx))
        if reference is not None:
            reference.patches = patches
        return patches

    def ground_truth_node_pairs(self, nodes: Nodes, patches: Patches, transform: torch.Tensor
                                ) -> tuple[torch.Tensor, torch.Tensor]:
        """§7: (G, 2) node pairs that overlap under the ground-truth transform, and their (G,) overlaps."""
        return get_node_correspondences(
            nodes.ref_points_c, nodes.src_points_c, patches.ref_knn_points, patches.src_knn_points, transform,
            self.cfg.loss.ground_truth_matching_radius, ref_masks=patches.ref_node_masks,
            src_masks=patches.src_node_masks, ref_knn_masks=patches.ref_knn_masks, src_knn_masks=patches.src_knn_masks)

    def encode_nodes(self, nodes: Nodes, features: Features, ref_backbone: torch.Tensor,
                     src_backbone: torch.Tensor, reference: ReferenceCache | None = None) -> Features:
        """§3: the geometric transformer on the nodes; fills ``features`` (raw and L2-normalised node features).
        The geometric structure embeddings (distances and angles within each cloud) are those of ``reference``'s
        first pass when it has them."""
        ref_c, src_c = nodes.ref_points_c.unsqueeze(0), nodes.src_points_c.unsqueeze(0)
        embeddings = None
        if reference is not None:
            if reference.embeddings is None:
                reference.embeddings = self.transformer.embed(ref_c, src_c)
            embeddings = reference.embeddings
        ref_t, src_t = self.transformer(ref_c, src_c, ref_backbone.unsqueeze(0), src_backbone.unsqueeze(0),
                                        embeddings=embeddings)
        features.ref_feats_t, features.src_feats_t = ref_t[0], src_t[0]
        features.ref_feats_c = F.normalize(ref_t[0], p=2, dim=1)
        features.src_feats_c = F.normalize(src_t[0], p=2, dim=1)
        return features

    def match_nodes(self, nodes: Nodes, patches: Patches, features: Features) -> NodeMatches:
        """§4: dual-classes node matching (or GeoTransformer's single top-k)."""
        cfg = self.cfg
        sm_threshold = None
        if cfg.coarse.sm_scale_aware:
            sm_threshold = 0.5 * cfg.pyramid.voxel_size(cfg.pyramid.num_stages - 1)
        return dual_classes_matching(features.ref_feats_c, features.src_feats_c, nodes.ref_points_c,
                                     nodes.src_points_c, patches.ref_node_masks, patches.src_node_masks,
                                     nodes.ref_num_salient, nodes.src_num_salient, cfg.coarse, sm_threshold)

    def match_points(self, nodes: Nodes, patches: Patches, features: Features,
                     corr: NodeCorrespondences) -> PointMatches:
        """§5: the patches of the node pairs ``corr.patch_*``, their cost matrices and Sinkhorn scores."""
        patch_ref, patch_src = corr.patch_ref, corr.patch_src
        ref_corr_knn_idx, src_corr_knn_idx = patches.ref_knn_indices[patch_ref], patches.src_knn_indices[patch_src]
        ref_corr_masks, src_corr_masks = patches.ref_knn_masks[patch_ref], patches.src_knn_masks[patch_src]
        ref_knn_points, src_knn_points = patches.ref_knn_points[patch_ref], patches.src_knn_points[patch_src]
        ref_patch_feats = gather_patch_points(features.ref_feats_f, ref_corr_knn_idx)  # (T, K, C_f)
        src_patch_feats = gather_patch_points(features.src_feats_f, src_corr_knn_idx)
        if self.cfg.fine.separate_cost_matrices:
            salient = (patch_ref < nodes.ref_num_salient) & (patch_src < nodes.src_num_salient)
            ref_patch_feats = self._class_features(ref_patch_feats, salient)
            src_patch_feats = self._class_features(src_patch_feats, salient)
        scores = torch.einsum("bnd,bmd->bnm", ref_patch_feats, src_patch_feats)  # (T, K, K)
        scores = scores / ref_patch_feats.shape[-1] ** 0.5
        return PointMatches(ref_knn_points, src_knn_points, ref_corr_masks, src_corr_masks, scores,
                            self.optimal_transport(scores, ref_corr_masks, src_corr_masks))

    def register_points(self, matches: PointMatches, corr: NodeCorrespondences) -> Registration:
        """§6: local-to-global registration over the point matches."""
        score_mat = matches.matching_scores
        if not self.cfg.fine.use_dustbin:
            score_mat = score_mat[:, :-1, :-1]
        lgr = local_to_global_registration(matches.ref_knn_points, matches.src_knn_points, matches.ref_knn_masks,
                                           matches.src_knn_masks, score_mat.detach(), corr.patch_scores,
                                           self.cfg.fine)
        return Registration(lgr.ref_corr_points, lgr.src_corr_points, lgr.corr_scores, lgr.transform, lgr.debug)

    def _class_features(self, feats: torch.Tensor, salient: torch.Tensor) -> torch.Tensor:
        """(P, K, C) patch features through the salient head where ``salient`` (P,) holds, else the other one."""
        sal = self.fine_heads["salient"](feats)
        non = self.fine_heads["nonsalient"](feats)
        return torch.where(salient[:, None, None], sal, non)


def _empty_registration(like: torch.Tensor) -> Registration:
    return Registration(like.new_zeros((0, 3)), like.new_zeros((0, 3)), like.new_zeros(0),
                        torch.eye(4, dtype=like.dtype, device=like.device))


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
