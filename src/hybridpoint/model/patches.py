"""Point-to-node patches and ground-truth node correspondences (ARCHITECTURE.md §5, §7, §9 quirk 11).

Bit-for-bit ports of GeoTransformer's ``point_to_node_partition`` and ``get_node_correspondences``: distances
use the reference's ``x² − 2xy + y²`` expansion (not ``cdist``) so that argmin/topk ties on lattice data break
the same way. Works on CPU and CUDA tensors; nothing loops over points.
"""

from __future__ import annotations

import torch

from ..errors import PointCloudError
from ..geometry import apply_transform, pairwise_sq_distance
from .ops import gather_rows

# Above this many (nodes x points) distance entries, the partition is computed in chunks (about 200 MB of
# float32 per chunk). Small problems take the single-matrix path, which is the reference's computation.
_CHUNK_ELEMENTS = 50_000_000


def _check_cloud(name: str, x: torch.Tensor) -> None:
    if x.ndim != 2 or x.shape[1] != 3:
        raise PointCloudError(f"{name} must have shape (N, 3), got {tuple(x.shape)}")
    if x.shape[0] == 0:
        raise PointCloudError(f"{name} is empty")


def _chunk(total: int, other: int) -> int:
    return max(1, _CHUNK_ELEMENTS // max(other, 1)) if total * other > _CHUNK_ELEMENTS else total


@torch.no_grad()
def point_to_node_partition(
    points: torch.Tensor,
    nodes: torch.Tensor,
    point_limit: int,
    return_count: bool = False,
) -> tuple[torch.Tensor, ...]:
    """Assign every point to its nearest node and build each node's patch of ``point_limit`` nearest points.

    Args:
        points: (N, 3) float fine points.
        nodes: (M, 3) float coarse nodes (same device and dtype).
        point_limit: K, the patch size.
        return_count: also return the number of points assigned to each node.

    Returns:
        point_to_node (N,) int64: index of the nearest node (first minimum on ties, like ``min(dim=0)``);
        node_masks (M,) bool: nodes that received at least one point;
        node_knn_indices (M, K) int64: the K nearest *assigned* points of each node sorted by distance, padded
        with N; node_knn_masks (M, K) bool: valid slots; and, with ``return_count``, node_sizes (M,) int64.
    """
    _check_cloud("points", points)
    _check_cloud("nodes", nodes)
    if point_limit < 1:
        raise PointCloudError(f"point_limit must be >= 1, got {point_limit}")
    n, m = points.shape[0], nodes.shape[0]
    device = points.device

    # Pass 1: nearest node per point (reference: pairwise_distance(nodes, points).min(dim=0)).
    step = _chunk(n, m)
    point_to_node = torch.cat(
        [pairwise_sq_distance(nodes, points[i : i + step]).min(dim=0)[1] for i in range(0, n, step)]
    )
    node_masks = torch.zeros(m, dtype=torch.bool, device=device)
    node_masks[point_to_node] = True

    # Pass 2: per node, distances to non-assigned points become 1e12 and the k smallest are kept.
    k = min(point_limit, n)
    step = _chunk(m, n)
    knn = []
    for j in range(0, m, step):
        node_ids = torch.arange(j, min(j + step, m), device=device)
        sq = pairwise_sq_distance(nodes[j : j + step], points)
        sq.masked_fill_(point_to_node.unsqueeze(0) != node_ids.unsqueeze(1), 1e12)
        knn.append(sq.topk(k=k, dim=1, largest=False)[1])
    node_knn_indices = torch.cat(knn)
    node_knn_masks = point_to_node[node_knn_indices] == torch.arange(m, device=device).unsqueeze(1)
    node_knn_indices.masked_fill_(~node_knn_masks, n)
    if k < point_limit:  # fewer points than K: pad the tail (the reference would fail in topk)
        pad = point_limit - k
        node_knn_indices = torch.cat([node_knn_indices, node_knn_indices.new_full((m, pad), n)], dim=1)
        node_knn_masks = torch.cat([node_knn_masks, node_knn_masks.new_zeros((m, pad))], dim=1)

    if return_count:
        node_sizes = torch.bincount(point_to_node, minlength=m)
        return point_to_node, node_masks, node_knn_indices, node_knn_masks, node_sizes
    return point_to_node, node_masks, node_knn_indices, node_knn_masks


def gather_patch_points(points: torch.Tensor, knn_indices: torch.Tensor) -> torch.Tensor:
    """Patch coordinates (M, K, 3) of ``knn_indices (M, K)`` into ``points (N, 3)``; index N gives (0, 0, 0)."""
    padded = torch.cat([points, torch.zeros_like(points[:1])], dim=0)
    return gather_rows(padded, knn_indices)


@torch.no_grad()
def get_node_correspondences(
    ref_nodes: torch.Tensor,
    src_nodes: torch.Tensor,
    ref_knn_points: torch.Tensor,
    src_knn_points: torch.Tensor,
    transform: torch.Tensor,
    pos_radius: float,
    ref_masks: torch.Tensor | None = None,
    src_masks: torch.Tensor | None = None,
    ref_knn_masks: torch.Tensor | None = None,
    src_knn_masks: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-truth node pairs and their patch overlap (GeoTransformer's ``get_node_correspondences``).

    Src nodes and patches are moved by the GT ``transform (4, 4)`` (src → ref). A pair (i, j) is a candidate when
    both nodes are valid and their enclosing spheres (node-to-farthest-valid-patch-point radius) come closer than
    ``pos_radius``. Its overlap is the mean over both sides of the fraction of valid patch points that have a
    valid partner at squared distance ``< pos_radius²``.

    Args:
        ref_nodes (M, 3), src_nodes (S, 3); ref_knn_points (M, K, 3), src_knn_points (S, K, 3);
        ref_masks (M,) / src_masks (S,) bool node masks; ref_knn_masks (M, K) / src_knn_masks (S, K) bool.

    Returns:
        corr_indices (G, 2) int64 (ref, src) in row-major order, and corr_overlaps (G,) float, all > 0.
    """
    device = ref_nodes.device
    src_nodes = apply_transform(src_nodes, transform)
    src_knn_points = apply_transform(src_knn_points, transform)
    if ref_masks is None:
        ref_masks = torch.ones(ref_nodes.shape[0], dtype=torch.bool, device=device)
    if src_masks is None:
        src_masks = torch.ones(src_nodes.shape[0], dtype=torch.bool, device=device)
    if ref_knn_masks is None:
        ref_knn_masks = torch.ones(ref_knn_points.shape[:2], dtype=torch.bool, device=device)
    if src_knn_masks is None:
        src_knn_masks = torch.ones(src_knn_points.shape[:2], dtype=torch.bool, device=device)

    # Enclosing-sphere test on node pairs.
    ref_radii = torch.linalg.norm(ref_knn_points - ref_nodes.unsqueeze(1), dim=-1).masked_fill(~ref_knn_masks, 0.0)
    src_radii = torch.linalg.norm(src_knn_points - src_nodes.unsqueeze(1), dim=-1).masked_fill(~src_knn_masks, 0.0)
    node_dists = torch.sqrt(pairwise_sq_distance(ref_nodes, src_nodes))
    reach = ref_radii.max(1)[0].unsqueeze(1) + src_radii.max(1)[0].unsqueeze(0)
    intersect = torch.gt(reach + pos_radius - node_dists, 0)
    intersect &= ref_masks.unsqueeze(1) & src_masks.unsqueeze(0)
    sel_ref, sel_src = torch.nonzero(intersect, as_tuple=True)

    # Point-level overlap of the candidate pairs, in chunks of pairs to bound the (B, K, K) distance matrix.
    step = max(1, _CHUNK_ELEMENTS // (ref_knn_points.shape[1] * src_knn_points.shape[1]))
    chunks = [
        _patch_overlaps(ref_knn_points[r], src_knn_points[s], ref_knn_masks[r], src_knn_masks[s], pos_radius)
        for r, s in zip(sel_ref.split(step), sel_src.split(step))
    ]
    overlaps = torch.cat(chunks) if chunks else ref_knn_points.new_zeros(0)
    keep = torch.gt(overlaps, 0)
    return torch.stack([sel_ref[keep], sel_src[keep]], dim=1), overlaps[keep]


def _patch_overlaps(
    ref_points: torch.Tensor, src_points: torch.Tensor, ref_masks: torch.Tensor, src_masks: torch.Tensor,
    pos_radius: float,
) -> torch.Tensor:
    """(B,) mean of both sides' fractions of valid patch points with a valid partner closer than ``pos_radius``."""
    sq = pairwise_sq_distance(ref_points, src_points)  # (B, K, K)
    sq.masked_fill_(~(ref_masks.unsqueeze(2) & src_masks.unsqueeze(1)), 1e12)
    close = torch.lt(sq, pos_radius**2)
    ref_overlaps = torch.count_nonzero(close.sum(-1), dim=-1).float() / ref_masks.sum(-1).float()
    src_overlaps = torch.count_nonzero(close.sum(-2), dim=-1).float() / src_masks.sum(-1).float()
    return (ref_overlaps + src_overlaps) / 2
