"""Point-to-node partition, patch gathering and GT node correspondences against the reference vectors.

All parity comparisons are EXACT (README §4: "point-to-node partition, patches, GT node correspondences:
exact"), except GT overlaps at rtol 1e-6 (ratios of small integers computed in float32). Exactness is a real
constraint here: the geotransformer case has one point whose two nearest nodes tie under the reference's
``x² − 2xy + y²`` float32 formula, and a float64 ``cdist`` assigns it differently.
"""

from __future__ import annotations


import numpy as np
import pytest
import torch

import hybridpoint.model.patches as patches
from hybridpoint.config import from_reference_config
from hybridpoint.errors import PointCloudError
from hybridpoint.model.patches import (
    gather_patch_points,
    get_node_correspondences,
    point_to_node_partition,
)
from tests.conftest import Case
from tests.parity_tolerances import TOLERANCES

def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a))


def _k(case: Case) -> int:
    return from_reference_config(case.config).fine.num_points_in_patch


def _partition(case: Case, side: str):
    ev = case.npz("model_eval")
    points_f = _t(ev[f"{side}_points_f"])
    return points_f, point_to_node_partition(points_f, _t(ev[f"{side}_points_c"]), _k(case))


def test_resolver_follows_aliases(case: Case) -> None:
    # model_train aliases feats and patches to model_eval, and ref_points to input.npz.
    train_knn = case.get("model_train", "ref_node_knn_indices")
    np.testing.assert_array_equal(train_knn, case.npz("model_eval")["ref_node_knn_indices"])
    np.testing.assert_array_equal(case.get("model_eval", "ref_points"), case.npz("input")["ref_points"])
    with pytest.raises(KeyError, match="sinkhorn_input_scores"):
        case.get("model_train", "sinkhorn_input_scores")


def test_points_f_and_c_are_pyramid_levels(case: Case) -> None:
    """The stored fine points / nodes are level 1 and the last level of preprocess, split by lengths."""
    ev = case.npz("model_eval")
    levels = int(case.npz("preprocess")["levels"].shape[0])
    for level, name in ((1, "points_f"), (levels - 1, "points_c")):
        pts = case.get("preprocess", f"points_{level}")
        n_ref = int(case.get("preprocess", f"lengths_{level}")[0])
        np.testing.assert_array_equal(ev[f"ref_{name}"], pts[:n_ref])
        np.testing.assert_array_equal(ev[f"src_{name}"], pts[n_ref:])


@pytest.mark.parametrize("side", ["ref", "src"])
def test_partition_matches_reference(case: Case, side: str) -> None:
    ev = case.npz("model_eval")
    points_f, (p2n, masks, knn, knn_masks) = _partition(case, side)
    assert p2n.dtype == knn.dtype == torch.int64 and masks.dtype == knn_masks.dtype == torch.bool
    np.testing.assert_array_equal(p2n.numpy(), ev[f"{side}_point_to_node"])
    np.testing.assert_array_equal(masks.numpy(), ev[f"{side}_node_masks"])
    np.testing.assert_array_equal(knn.numpy(), ev[f"{side}_node_knn_indices"])
    np.testing.assert_array_equal(knn_masks.numpy(), ev[f"{side}_node_knn_masks"])
    np.testing.assert_array_equal(gather_patch_points(points_f, knn).numpy(), ev[f"{side}_node_knn_points"])
    # Train mode stores the partition masks again (knn indices/points are aliased to eval).
    for key in ("point_to_node", "node_masks", "node_knn_masks"):
        np.testing.assert_array_equal(case.npz("model_train")[f"{side}_{key}"], ev[f"{side}_{key}"])


def test_chunked_partition_is_identical(case: Case, monkeypatch: pytest.MonkeyPatch) -> None:
    """The memory-bounded path (used for KITTI-size inputs) must give the same bits as the one-matrix path."""
    ev = case.npz("model_eval")
    monkeypatch.setattr(patches, "_CHUNK_ELEMENTS", 300_000)  # ~60-row / ~70-column chunks
    _, (p2n, masks, knn, knn_masks) = _partition(case, "ref")
    np.testing.assert_array_equal(p2n.numpy(), ev["ref_point_to_node"])
    np.testing.assert_array_equal(knn.numpy(), ev["ref_node_knn_indices"])
    np.testing.assert_array_equal(knn_masks.numpy(), ev["ref_node_knn_masks"])


@pytest.mark.parametrize("stem", ["model_eval", "model_train"])
def test_node_corr_patches_are_gathered_patches(case: Case, stem: str) -> None:
    """``*_node_corr_knn_*`` = the node patches at the patch node indices (eval: predictions, train: samples)."""
    z = case.npz(stem)
    for side in ("ref", "src"):
        nodes = z[f"patch_{side}_node_indices"]
        if stem == "model_eval":
            np.testing.assert_array_equal(nodes, z[f"{side}_node_corr_indices"])
        else:
            np.testing.assert_array_equal(nodes, z[f"sampled_{side}_node_corr_indices"])
        knn = case.get(stem, f"{side}_node_knn_indices")
        points_f = _t(z[f"{side}_points_f"])
        np.testing.assert_array_equal(z[f"{side}_node_corr_knn_indices"], knn[nodes])
        np.testing.assert_array_equal(z[f"{side}_node_corr_knn_masks"], z[f"{side}_node_knn_masks"][nodes])
        np.testing.assert_array_equal(
            z[f"{side}_node_corr_knn_points"], gather_patch_points(points_f, _t(knn[nodes])).numpy()
        )


@pytest.mark.parametrize("stem", ["model_eval", "model_train", "model_eval-chunked"])
def test_gt_node_correspondences(case: Case, stem: str, monkeypatch: pytest.MonkeyPatch) -> None:
    if stem.endswith("-chunked"):  # a few patch pairs per chunk must give the same result
        stem = stem.removesuffix("-chunked")
        monkeypatch.setattr(patches, "_CHUNK_ELEMENTS", 1_000_000)

    def get(key: str) -> torch.Tensor:
        return _t(case.get(stem, key))

    radius = from_reference_config(case.config).loss.ground_truth_matching_radius
    indices, overlaps = get_node_correspondences(
        get("ref_points_c"), get("src_points_c"), get("ref_node_knn_points"), get("src_node_knn_points"),
        _t(case.npz("input")["transform"]), radius,
        ref_masks=get("ref_node_masks"), src_masks=get("src_node_masks"),
        ref_knn_masks=get("ref_node_knn_masks"), src_knn_masks=get("src_node_knn_masks"),
    )
    assert indices.dtype == torch.int64 and overlaps.dtype == torch.float32
    np.testing.assert_array_equal(indices.numpy(), get("gt_node_corr_indices").numpy())
    tol = TOLERANCES["gt_overlaps"]
    np.testing.assert_allclose(overlaps.numpy(), get("gt_node_corr_overlaps").numpy(), rtol=tol.rtol, atol=tol.atol)


# ------------------------------------------------------------------------------------------ hand-made cases


def test_partition_hand_example() -> None:
    nodes = torch.tensor([[0.0, 0, 0], [10, 0, 0], [50, 50, 50]])
    points = torch.tensor([[1.0, 0, 0], [9, 0, 0], [-0.5, 0, 0], [12, 0, 0], [0.2, 0, 0]])
    p2n, masks, knn, knn_masks, sizes = point_to_node_partition(points, nodes, 2, return_count=True)
    assert p2n.tolist() == [0, 1, 0, 1, 0]
    assert masks.tolist() == [True, True, False]
    assert sizes.tolist() == [3, 2, 0]
    assert knn.tolist() == [[4, 2], [1, 3], [5, 5]]  # node 0 keeps its 2 nearest; node 2 is all padding (N=5)
    assert knn_masks.tolist() == [[True, True], [True, True], [False, False]]
    patch = gather_patch_points(points, knn)
    assert patch.shape == (3, 2, 3) and torch.equal(patch[2], torch.zeros(2, 3))


def test_partition_pads_when_k_exceeds_points() -> None:
    points = torch.tensor([[0.0, 0, 0], [1, 0, 0]])
    _, _, knn, knn_masks = point_to_node_partition(points, torch.tensor([[0.0, 0, 0]]), 4)
    assert knn.tolist() == [[0, 1, 2, 2]] and knn_masks.tolist() == [[True, True, False, False]]


def test_partition_rejects_bad_shapes() -> None:
    with pytest.raises(PointCloudError, match="points"):
        point_to_node_partition(torch.zeros(5, 2), torch.zeros(2, 3), 4)
    with pytest.raises(PointCloudError, match="nodes is empty"):
        point_to_node_partition(torch.zeros(5, 3), torch.zeros(0, 3), 4)


def test_node_correspondences_hand_example() -> None:
    """Patch A = {0, 1, 2} on x, patch B = {0.02, 5, 6}, translated by +100 in src; radius 0.05.
    Ref side: 1 of 3 points has a partner; src side: 1 of 3 -> overlap 1/3. A far node pair is not returned."""
    ref_nodes = torch.tensor([[1.0, 0, 0], [1000, 0, 0]])
    src_nodes = torch.tensor([[103.0, 0, 0]])
    ref_knn = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 0, 0]], [[1000.0, 0, 0]] * 4])
    src_knn = torch.tensor([[[100.02, 0, 0], [105, 0, 0], [106, 0, 0], [0, 0, 0]]])
    masks = torch.tensor([[True, True, True, False], [True, True, True, True]])
    transform = torch.eye(4)
    transform[0, 3] = -100.0
    idx, ov = get_node_correspondences(
        ref_nodes, src_nodes, ref_knn, src_knn, transform, 0.05,
        ref_knn_masks=masks, src_knn_masks=masks[:1],
    )
    assert idx.tolist() == [[0, 0]]
    np.testing.assert_allclose(ov.numpy(), [1 / 3], rtol=1e-6)
    # A masked-out node never pairs.
    idx, _ = get_node_correspondences(
        ref_nodes, src_nodes, ref_knn, src_knn, transform, 0.05,
        ref_masks=torch.tensor([False, True]), ref_knn_masks=masks, src_knn_masks=masks[:1],
    )
    assert idx.shape == (0, 2)


def test_node_correspondences_radius_is_strict() -> None:
    """A partner exactly at ``pos_radius`` (0.5, exact in float32) does not count (reference: ``lt``)."""
    nodes = torch.zeros(1, 3)
    ref_knn = torch.zeros(1, 1, 3)
    src_knn = torch.tensor([[[0.5, 0.0, 0.0]]])
    idx, _ = get_node_correspondences(nodes, nodes, ref_knn, src_knn, torch.eye(4), 0.5)
    assert idx.shape == (0, 2)
    idx, ov = get_node_correspondences(nodes, nodes, ref_knn, src_knn, torch.eye(4), 0.5001)
    assert idx.tolist() == [[0, 0]] and ov.tolist() == [1.0]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu() -> None:
    gen = torch.Generator().manual_seed(1)
    points, nodes = torch.rand(3000, 3, generator=gen), torch.rand(60, 3, generator=gen)
    cpu = point_to_node_partition(points, nodes, 32)
    gpu = point_to_node_partition(points.cuda(), nodes.cuda(), 32)
    assert torch.equal(cpu[0], gpu[0].cpu()) and torch.equal(cpu[1], gpu[1].cpu())
    # Patch order may differ only among equal distances (none on random data).
    assert torch.equal(cpu[2], gpu[2].cpu()) and torch.equal(cpu[3], gpu[3].cpu())
