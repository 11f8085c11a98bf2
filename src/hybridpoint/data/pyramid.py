"""The preprocessing pyramid (ARCHITECTURE.md §1; the reference's ``precompute_data_stack_mode`` + HybridPoint).

Level 0 is the input, level i a grid subsampling of level i-1 at ``init_voxel_size * 2**i``; the last level's
grid points are replaced, per cloud, by the node sampler's nodes (hybrid: ``[salient; non-salient]``) BEFORE
the radius searches, so the last encoder stage pools onto the nodes. Any number of clouds can be stacked
(``[ref0, src0, ref1, src1, ...]``; the reference handles one pair).

Coordinates are float32, as in the reference: a cloud far from the origin (UTM, map tiles) must be centred by
the caller in float64 first (:func:`center_clouds`), otherwise float32 rounding (0.06 m at 1e6 m) breaks the
grid and the neighbour radii.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from ..config import Config, SamplerConfig
from ..errors import ConfigError, PointCloudError
from .grid import GridOrder, grid_subsample
from .neighbors import build_trees, down_up_neighbors, radius_neighbors

__all__ = ["Pyramid", "build_pyramid", "calibrate_neighbor_limits", "center_clouds", "NodeSampler"]

NodeSampler = Callable[[np.ndarray, np.ndarray, SamplerConfig], "tuple[np.ndarray, int]"]


@dataclass
class Pyramid:
    """Stacked multi-level point clouds and their neighbour matrices (indices are global per level).

    Attributes:
        points: S arrays (N_i, 3) float32; the last level holds the nodes.
        lengths: S arrays (C,) int64, points per cloud.
        neighbors: S arrays (N_i, W) int64 into level i, padded with N_i.
        subsampling: S-1 arrays (N_{i+1}, W) int64 into level i, padded with N_i.
        upsampling: S-1 arrays (N_i, W) int64 into level i+1, padded with N_{i+1}.
        num_salient: (C,) int64; the first ``num_salient[c]`` last-level nodes of cloud c are salient.
        grid_last: C arrays (M_c, 3) float32, the last-level grid points before the node replacement.
    """

    points: list[np.ndarray]
    lengths: list[np.ndarray]
    neighbors: list[np.ndarray]
    subsampling: list[np.ndarray]
    upsampling: list[np.ndarray]
    num_salient: np.ndarray
    grid_last: list[np.ndarray]

    @property
    def num_clouds(self) -> int:
        return len(self.lengths[0])

    @property
    def num_stages(self) -> int:
        return len(self.points)

    def to_torch(self, device: Any = "cpu") -> dict[str, Any]:
        """The model's input dict: ``points``, ``lengths``, ``neighbors``, ``subsampling``, ``upsampling``
        (lists of tensors), ``num_salient`` (C,) int64 and ``features`` (N_0, 1) float32 ones (the reference's
        input feature)."""
        import torch

        def conv(arrays: Sequence[np.ndarray]) -> list[torch.Tensor]:
            return [torch.from_numpy(a).to(device) for a in arrays]

        return {
            "points": conv(self.points),
            "lengths": conv(self.lengths),
            "neighbors": conv(self.neighbors),
            "subsampling": conv(self.subsampling),
            "upsampling": conv(self.upsampling),
            "num_salient": torch.from_numpy(self.num_salient).to(device),
            "features": torch.ones((len(self.points[0]), 1), dtype=torch.float32, device=device),
        }


def _role(index: int) -> str:
    return "ref" if index % 2 == 0 else "src"


def _as_cloud(cloud: Any, index: int) -> np.ndarray:
    arr = np.asarray(cloud)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise PointCloudError(f"cloud {index} ({_role(index)}) has shape {arr.shape}; expected (N, 3)")
    if len(arr) == 0:
        raise PointCloudError(f"cloud {index} ({_role(index)}) is empty")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.isfinite(arr).all():
        raise PointCloudError(f"cloud {index} ({_role(index)}) contains NaN or Inf coordinates")
    return arr


def _limits(config: Config, neighbor_limits: Sequence[int] | None) -> list[int]:
    limits = neighbor_limits if neighbor_limits is not None else config.pyramid.neighbor_limits
    stages = config.pyramid.num_stages
    if limits is None:
        raise ConfigError("neighbour limits are not set: pass neighbor_limits (e.g. from the checkpoint) or "
                          "compute them with calibrate_neighbor_limits() on training pairs")
    limits = list(limits)
    if len(limits) != stages:
        raise ConfigError(f"{len(limits)} neighbour limits given for a {stages}-stage pyramid: {limits}")
    if not all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x >= 1 for x in limits):
        raise ConfigError(f"neighbour limits must be positive integers, got {limits}")
    return [int(x) for x in limits]


def _default_sampler(config: Config) -> NodeSampler | None:
    """``None`` means "the grid points are the nodes" (superpoint mode needs no ISS)."""
    if config.sampler.node_mode == "superpoint":
        return None
    from .hybrid import sample_nodes

    return sample_nodes


def _split(points: np.ndarray, lengths: np.ndarray) -> list[np.ndarray]:
    return np.split(points, np.cumsum(lengths)[:-1])


def _workers(workers: int | None) -> int:
    return max(1, min(4, os.cpu_count() or 1) if workers is None else workers)


def _grid_levels(arrays: list[np.ndarray], config: Config,
                 grid_order: GridOrder) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Level 0 = the stacked clouds; level i = grid subsampling of level i-1 at ``voxel_size(i)``."""
    points = [np.concatenate(arrays)]
    lengths = [np.array([len(a) for a in arrays], dtype=np.int64)]
    for level in range(1, config.pyramid.num_stages):
        pts, lens = grid_subsample(points[-1], lengths[-1], config.pyramid.voxel_size(level), order=grid_order)
        points.append(pts)
        lengths.append(lens)
    min_nodes = config.transformer.angle_k + 1  # the angular embedding needs k neighbours besides the node
    last_voxel = config.pyramid.voxel_size(config.pyramid.num_stages - 1)
    for index, count in enumerate(lengths[-1].tolist()):
        if count < min_nodes:
            raise PointCloudError(
                f"cloud {index} ({_role(index)}) has only {count} point{'s' * (count != 1)} after grid subsampling "
                f"at {last_voxel:g} m; the '{config.name}' pyramid needs at least {min_nodes} there (cloud too "
                f"small or sparse, or not in metres? try a preset with a smaller voxel)")
    return points, lengths


def _sample_nodes(pool: ThreadPoolExecutor, sampler: NodeSampler, iss_inputs: list[np.ndarray],
                  grids: list[np.ndarray], config: Config) -> tuple[list[np.ndarray], np.ndarray]:
    """Per-cloud nodes (in threads) and their salient counts, validated."""
    min_nodes = config.transformer.angle_k + 1
    jobs = [pool.submit(sampler, iss, grid, config.sampler) for iss, grid in zip(iss_inputs, grids)]
    nodes, num_salient = [], np.zeros(len(jobs), dtype=np.int64)
    for index, job in enumerate(jobs):
        try:
            cloud_nodes, salient = job.result()
        except PointCloudError as exc:
            raise PointCloudError(f"cloud {index} ({_role(index)}): {exc}") from None
        cloud_nodes = np.ascontiguousarray(cloud_nodes, dtype=np.float32).reshape(-1, 3)
        if len(cloud_nodes) < min_nodes:
            raise PointCloudError(
                f"cloud {index} ({_role(index)}) has only {len(cloud_nodes)} nodes after "
                f"'{config.sampler.node_mode}' node sampling; at least {min_nodes} are needed")
        if not 0 <= int(salient) <= len(cloud_nodes):
            raise ConfigError(f"node sampler returned num_salient={salient} for {len(cloud_nodes)} nodes")
        nodes.append(cloud_nodes)
        num_salient[index] = int(salient)
    return nodes, num_salient


def _searches(pool: ThreadPoolExecutor, points: list[np.ndarray], lengths: list[np.ndarray], config: Config,
              limits: list[int], neighbors_only: bool,
              full_upsampling: bool) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """All radius searches of the pyramid (ARCHITECTURE.md §1), independent ones in threads."""
    stages, radius = len(points), config.pyramid.radius
    trees = [job.result() for job in [pool.submit(build_trees, p, n) for p, n in zip(points, lengths)]]

    def self_search(i: int) -> np.ndarray:
        return radius_neighbors(points[i], points[i], lengths[i], lengths[i], radius(i), limits[i],
                                trees[i], trees[i])

    def cross_searches(i: int) -> tuple[np.ndarray, np.ndarray]:
        if i == 0 and not full_upsampling:
            down = radius_neighbors(points[1], points[0], lengths[1], lengths[0], radius(0), limits[0],
                                    trees[1], trees[0])
            return down, np.zeros((len(points[0]), 0), dtype=np.int64)
        return down_up_neighbors(points[i], points[i + 1], lengths[i], lengths[i + 1], radius(i), limits[i],
                                 limits[i + 1], trees[i], trees[i + 1])

    # Finest levels first: they dominate, so the threads finish together.
    cross, own = [], []
    for i in range(stages):
        if i < stages - 1 and not neighbors_only:
            cross.append(pool.submit(cross_searches, i))
        own.append(pool.submit(self_search, i))
    down_up = [job.result() for job in cross]
    return [job.result() for job in own], [d for d, _ in down_up], [u for _, u in down_up]


def _build(
    clouds: Sequence[np.ndarray],
    config: Config,
    limits: list[int],
    sampler: NodeSampler | None,
    grid_order: GridOrder,
    neighbors_only: bool = False,
    workers: int | None = None,
    timings: dict[str, float] | None = None,
    full_upsampling: bool = True,
) -> Pyramid:
    clock = [time.perf_counter()]

    def lap(name: str) -> None:
        clock.append(time.perf_counter())
        if timings is not None:
            timings[name] = clock[-1] - clock[-2]

    if config.pyramid.num_stages < 2:
        raise ConfigError(f"the pyramid needs at least 2 stages, got num_stages={config.pyramid.num_stages}")
    if len(clouds) == 0:
        raise PointCloudError("no point cloud given")
    points, lengths = _grid_levels([_as_cloud(c, i) for i, c in enumerate(clouds)], config, grid_order)
    lap("grid")
    grid_last = _split(points[-1], lengths[-1])
    num_salient = np.zeros(len(clouds), dtype=np.int64)
    with ThreadPoolExecutor(_workers(workers)) as pool:
        if sampler is not None:
            nodes, num_salient = _sample_nodes(pool, sampler, _split(points[-2], lengths[-2]), grid_last, config)
            points[-1] = np.concatenate(nodes)
            lengths[-1] = np.array([len(n) for n in nodes], dtype=np.int64)
        lap("nodes")
        neighbors, subsampling, upsampling = _searches(pool, points, lengths, config, limits, neighbors_only,
                                                       full_upsampling)
        lap("neighbors")
    return Pyramid(points, lengths, neighbors, subsampling, upsampling, num_salient, grid_last)


def build_pyramid(
    clouds: Sequence[np.ndarray],
    config: Config,
    neighbor_limits: Sequence[int] | None = None,
    node_sampler: NodeSampler | None = None,
    grid_order: GridOrder = "reference",
    *,
    workers: int | None = None,
    timings: dict[str, float] | None = None,
    full_upsampling: bool = True,
) -> Pyramid:
    """Grid pyramid, node sampling and neighbour matrices of a batch of clouds.

    Args:
        clouds: ``[ref0, src0, ref1, src1, ...]``, each (N_c, 3) float32 (other float dtypes are cast), in
            metres and near the origin (see :func:`center_clouds`).
        config: model config (``pyramid``, ``sampler``, ``transformer.angle_k``).
        neighbor_limits: per-stage limits; default ``config.pyramid.neighbor_limits``.
        node_sampler: ``(iss_points, grid_points, config.sampler) -> (nodes (M, 3) float32, num_salient)``
            called per cloud with its levels S-2 and S-1; default
            :func:`hybridpoint.data.hybrid.sample_nodes` (superpoint mode: the grid points, no ISS).
        grid_order: ``"sorted"`` or ``"reference"`` (the C++ extension's point order; ~5 ms more on the demo
            pair). Barycentres depend on the order of their input points, so in sorted order the levels >= 2
            differ from the reference by float32 round-off and the hybrid nodes may differ where ISS is
            round-off sensitive; use ``"reference"`` for bitwise parity.
        workers: threads for the independent per-cloud / per-level work (default ``min(4, cpu_count)``).
        timings: if given, filled with the wall-clock seconds of the stages ``grid``, ``nodes``, ``neighbors``.
        full_upsampling: ``False`` skips ``upsampling[0]`` (level-0 queries into level 1, about a third of the
            search time), which the KPConv-FPN decoder never reads (it stops at level 1); it is then an
            (N_0, 0) matrix. The reference computes it.

    Raises:
        PointCloudError: a cloud is empty, not (N, 3), non-finite, or too small for the pyramid.
        ConfigError: missing or malformed neighbour limits.
    """
    limits = _limits(config, neighbor_limits)
    sampler = node_sampler if node_sampler is not None else _default_sampler(config)
    return _build(clouds, config, limits, sampler, grid_order, False, workers, timings, full_upsampling)


def calibrate_neighbor_limits(
    clouds_pairs: Iterable[Sequence[np.ndarray]],
    config: Config,
    keep_ratio: float = 0.8,
    sample_threshold: int = 2000,
    node_sampler: NodeSampler | None = None,
    grid_order: GridOrder = "reference",
) -> list[int]:
    """Per-stage neighbour limits, as GeoTransformer's ``calibrate_neighbors_stack_mode``.

    Pyramids are built batch by batch with every limit at ``ceil(4/3·π·(r/v + 1)**3)`` (the histogram cap,
    r = init_radius, v = init_voxel_size), histogramming each level's self-neighbour counts, until every level
    has more than ``sample_threshold`` samples. A level's limit is the first count at which the cumulative
    histogram reaches ``keep_ratio`` of its total.

    Args:
        clouds_pairs: batches of clouds (e.g. ``[ref, src]`` training pairs), consumed lazily.
        config: model config; keep_ratio, sample_threshold: as the reference (0.8, 2000).
        node_sampler, grid_order: as :func:`build_pyramid` (the nodes are part of the last level).
    """
    if not 0 < keep_ratio <= 1:
        raise ConfigError(f"keep_ratio must be in (0, 1], got {keep_ratio}")
    pyr = config.pyramid
    stages = pyr.num_stages
    cap = int(np.ceil(4 / 3 * np.pi * (pyr.init_radius / pyr.init_voxel_size + 1) ** 3))
    hists = np.zeros((stages, cap), dtype=np.int64)
    sampler = node_sampler if node_sampler is not None else _default_sampler(config)
    seen = 0
    for clouds in clouds_pairs:
        pyramid = _build(clouds, config, [cap] * stages, sampler, grid_order, neighbors_only=True)
        for level, nbrs in enumerate(pyramid.neighbors):
            counts = np.sum(nbrs < nbrs.shape[0], axis=1)
            hists[level] += np.bincount(counts, minlength=cap)[:cap]
        seen += 1
        if hists.sum(axis=1).min() > sample_threshold:
            break
    if seen == 0:
        raise PointCloudError("no point clouds given to calibrate the neighbour limits on")
    cum = np.cumsum(hists, axis=1)
    return [int(x) for x in np.sum(cum < keep_ratio * cum[:, -1:], axis=1)]


def center_clouds(clouds: Sequence[np.ndarray], shared: bool = False) -> tuple[list[np.ndarray], np.ndarray]:
    """Centre clouds in float64 before the float32 pipeline.

    Args:
        clouds: C arrays (N_c, 3), any float dtype (keep far-from-origin data in float64).
        shared: subtract one common offset (the mean of all points) instead of one per cloud, so relative
            poses between the clouds are unchanged.

    Returns:
        ``(centred, offsets)``: C float32 arrays ``cloud - offset`` and (C, 3) float64 offsets. A transform
        ``T`` estimated on centred clouds (src -> ref) maps the originals as
        ``translate(offsets[ref]) @ T @ translate(-offsets[src])``.
    """
    arrays = [np.asarray(c, dtype=np.float64) for c in clouds]
    for index, arr in enumerate(arrays):
        if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
            raise PointCloudError(f"cloud {index} ({_role(index)}) has shape {arr.shape}; expected non-empty (N, 3)")
    if shared:
        offsets = np.repeat(np.concatenate(arrays).mean(axis=0, keepdims=True), len(arrays), axis=0)
    else:
        offsets = np.stack([a.mean(axis=0) for a in arrays]) if arrays else np.zeros((0, 3))
    return [(a - o).astype(np.float32) for a, o in zip(arrays, offsets)], offsets
