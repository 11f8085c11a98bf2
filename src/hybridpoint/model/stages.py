"""Typed outputs of the pipeline's stages, one dataclass per section of docs/ARCHITECTURE.md.

:class:`HybridPoint` returns one :class:`PairOutput` per pair; the API, the trainer and the losses read it by
attribute. :meth:`PairOutput.to_reference_dict` gives the reference's flat output dict (its key names), for the
parity tests and for comparing with a GeoTransformer run. Every tensor field may be None where a stage did not
run (e.g. ground truth in inference, point matching when no node pair was found); shapes are per pair.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

Tensor = torch.Tensor


@dataclass
class Nodes:
    """§1-§2: the pair's points on pyramid levels 0 and 1 and its nodes (the hybrid points, salient first)."""

    ref_points: Tensor | None = None  # (N0, 3) level 0
    src_points: Tensor | None = None  # (M0, 3)
    ref_points_f: Tensor | None = None  # (Nf, 3) level 1, the "fine" points
    src_points_f: Tensor | None = None  # (Mf, 3)
    ref_points_c: Tensor | None = None  # (N, 3) nodes
    src_points_c: Tensor | None = None  # (M, 3)
    ref_num_salient: int = 0  # the first this many nodes are salient
    src_num_salient: int = 0


@dataclass
class Patches:
    """§5: the point-to-node partition: every fine point's nearest node; each node's K nearest points."""

    ref_node_masks: Tensor | None = None  # (N,) bool, False for a node without points
    src_node_masks: Tensor | None = None  # (M,)
    ref_knn_indices: Tensor | None = None  # (N, K) indices into the fine points, padded with Nf
    src_knn_indices: Tensor | None = None  # (M, K)
    ref_knn_masks: Tensor | None = None  # (N, K) bool
    src_knn_masks: Tensor | None = None  # (M, K)
    ref_knn_points: Tensor | None = None  # (N, K, 3), padding at the origin
    src_knn_points: Tensor | None = None  # (M, K, 3)


@dataclass
class Features:
    """§3: backbone fine features and the transformer's node features."""

    ref_feats_f: Tensor | None = None  # (Nf, C_f)
    src_feats_f: Tensor | None = None  # (Mf, C_f)
    ref_feats_t: Tensor | None = None  # (N, C) transformer output
    src_feats_t: Tensor | None = None  # (M, C)
    ref_feats_c: Tensor | None = None  # (N, C) L2-normalised, what node matching uses
    src_feats_c: Tensor | None = None  # (M, C)


@dataclass
class NodeCorrespondences:
    """§4 and §7: predicted node matches, ground-truth node pairs, and the pairs whose patches are matched
    (the predictions in inference, sampled ground-truth pairs in training)."""

    ref_indices: Tensor | None = None  # (P,) predicted, salient pairs first
    src_indices: Tensor | None = None  # (P,)
    scores: Tensor | None = None  # (P,)
    num_salient: int = 0  # the first this many predicted pairs come from the salient branch
    debug: dict = field(default_factory=dict)
    gt_indices: Tensor | None = None  # (G, 2) ground-truth (ref, src) node pairs
    gt_overlaps: Tensor | None = None  # (G,)
    patch_ref: Tensor | None = None  # (T,) node pairs whose patches go to point matching
    patch_src: Tensor | None = None  # (T,)
    patch_scores: Tensor | None = None  # (T,)
    sampled_overlaps: Tensor | None = None  # (T,) training only: overlaps of the sampled ground-truth pairs


@dataclass
class PointMatches:
    """§5: the patches of the matched node pairs and their Sinkhorn scores."""

    ref_knn_points: Tensor | None = None  # (T, K, 3)
    src_knn_points: Tensor | None = None  # (T, K, 3)
    ref_knn_masks: Tensor | None = None  # (T, K) bool
    src_knn_masks: Tensor | None = None  # (T, K)
    cost: Tensor | None = None  # (T, K, K) f_p · f_q / sqrt(C_f), the Sinkhorn input
    matching_scores: Tensor | None = None  # (T, K+1, K+1) log assignment with the dustbin


@dataclass
class Registration:
    """§6: dense correspondences and the transform (maps src into ref)."""

    ref_corr_points: Tensor | None = None  # (C, 3)
    src_corr_points: Tensor | None = None  # (C, 3)
    corr_scores: Tensor | None = None  # (C,)
    transform: Tensor | None = None  # (4, 4)
    debug: dict = field(default_factory=dict)


@dataclass
class PairOutput:
    """Everything the model computed for one pair; ``failed`` says why a stage had nothing to give."""

    nodes: Nodes = field(default_factory=Nodes)
    patches: Patches = field(default_factory=Patches)
    features: Features = field(default_factory=Features)
    node_corr: NodeCorrespondences = field(default_factory=NodeCorrespondences)
    point_matches: PointMatches | None = None
    registration: Registration = field(default_factory=Registration)
    failed: str = ""

    def to_reference_dict(self) -> dict[str, Any]:
        """The reference's output dict (GeoTransformer / HybridPoint key names); stages that did not run are
        left out, as the reference leaves out their keys."""
        n, p, f, c, r = self.nodes, self.patches, self.features, self.node_corr, self.registration
        out: dict[str, Any] = {
            "ref_points_c": n.ref_points_c, "src_points_c": n.src_points_c,
            "ref_points_f": n.ref_points_f, "src_points_f": n.src_points_f,
            "ref_points": n.ref_points, "src_points": n.src_points,
            "ref_feats_f": f.ref_feats_f, "src_feats_f": f.src_feats_f,
            "ref_length_iss": n.ref_num_salient, "src_length_iss": n.src_num_salient,
            "ref_node_masks": p.ref_node_masks, "src_node_masks": p.src_node_masks,
            "ref_node_knn_indices": p.ref_knn_indices, "src_node_knn_indices": p.src_knn_indices,
            "ref_node_knn_masks": p.ref_knn_masks, "src_node_knn_masks": p.src_knn_masks,
        }
        if c.gt_indices is not None:
            out.update(gt_node_corr_indices=c.gt_indices, gt_node_corr_overlaps=c.gt_overlaps)
        out.update(transformer_ref_feats_out=f.ref_feats_t, transformer_src_feats_out=f.src_feats_t,
                   ref_feats_c=f.ref_feats_c, src_feats_c=f.src_feats_c,
                   ref_node_corr_indices=c.ref_indices, src_node_corr_indices=c.src_indices,
                   node_corr_scores=c.scores, num_salient_node_corr=c.num_salient, coarse_debug=c.debug)
        if c.sampled_overlaps is not None:
            out["sampled_node_corr_overlaps"] = c.sampled_overlaps
        out.update(patch_ref_node_indices=c.patch_ref, patch_src_node_indices=c.patch_src)
        m = self.point_matches
        if m is not None:
            out.update(ref_node_corr_knn_points=m.ref_knn_points, src_node_corr_knn_points=m.src_knn_points,
                       ref_node_corr_knn_masks=m.ref_knn_masks, src_node_corr_knn_masks=m.src_knn_masks,
                       sinkhorn_input_scores=m.cost, matching_scores=m.matching_scores)
        out.update(ref_corr_points=r.ref_corr_points, src_corr_points=r.src_corr_points,
                   corr_scores=r.corr_scores, estimated_transform=r.transform)
        if m is not None:
            out["lgr_debug"] = r.debug
        if self.failed:
            out["failed"] = self.failed
        return out

    @classmethod
    def from_reference_dict(cls, data: dict[str, Any]) -> "PairOutput":
        """The inverse of :meth:`to_reference_dict`, from all or some of the reference's keys (e.g. stored
        parity outputs); unknown keys are an error."""
        out = cls()
        for key, value in data.items():
            if key == "failed":
                out.failed = value
                continue
            if key not in _REFERENCE_KEYS:
                raise KeyError(f"not a reference output key: {key!r}")
            stage, name = _REFERENCE_KEYS[key]
            if stage == "point_matches" and out.point_matches is None:
                out.point_matches = PointMatches()
            setattr(getattr(out, stage), name, value)
        return out


_REFERENCE_KEYS: dict[str, tuple[str, str]] = {
    **{f"{side}_{key}": ("nodes", f"{side}_{key}") for side in ("ref", "src")
       for key in ("points", "points_f", "points_c")},
    "ref_length_iss": ("nodes", "ref_num_salient"), "src_length_iss": ("nodes", "src_num_salient"),
    **{f"{side}_node_{key}": ("patches", f"{side}_{key}") for side in ("ref", "src")
       for key in ("knn_indices", "knn_masks")},
    "ref_node_masks": ("patches", "ref_node_masks"), "src_node_masks": ("patches", "src_node_masks"),
    **{f"{side}_feats_{key}": ("features", f"{side}_feats_{key}") for side in ("ref", "src") for key in ("f", "c")},
    "transformer_ref_feats_out": ("features", "ref_feats_t"), "transformer_src_feats_out": ("features", "src_feats_t"),
    "ref_node_corr_indices": ("node_corr", "ref_indices"), "src_node_corr_indices": ("node_corr", "src_indices"),
    "node_corr_scores": ("node_corr", "scores"), "num_salient_node_corr": ("node_corr", "num_salient"),
    "coarse_debug": ("node_corr", "debug"), "gt_node_corr_indices": ("node_corr", "gt_indices"),
    "gt_node_corr_overlaps": ("node_corr", "gt_overlaps"), "patch_ref_node_indices": ("node_corr", "patch_ref"),
    "patch_src_node_indices": ("node_corr", "patch_src"),
    "sampled_node_corr_overlaps": ("node_corr", "sampled_overlaps"),
    **{f"{side}_node_corr_knn_{key}": ("point_matches", f"{side}_knn_{key}") for side in ("ref", "src")
       for key in ("points", "masks")},
    "sinkhorn_input_scores": ("point_matches", "cost"), "matching_scores": ("point_matches", "matching_scores"),
    "ref_corr_points": ("registration", "ref_corr_points"), "src_corr_points": ("registration", "src_corr_points"),
    "corr_scores": ("registration", "corr_scores"), "estimated_transform": ("registration", "transform"),
    "lgr_debug": ("registration", "debug"),
}
