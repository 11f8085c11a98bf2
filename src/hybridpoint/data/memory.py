"""Memory guard: estimate what registering two clouds will allocate, from their point counts and densities,
BEFORE the pyramid and the model are built, and refuse with one line naming the fix when it would not fit.

The two terms that grow without bound (everything else is linear in the points with a small constant):

- the level-0 radius search (:mod:`.neighbors`) enumerates every candidate pair within the radius: a dense
  cloud fed as is (``voxelize=False``) gives thousands of pairs per point;
- the geometric transformer builds an (N, N, hidden) embedding per cloud: quadratic in the node count.

The limit is ``memory_limit`` (bytes, or a string such as ``"8G"``), else the environment variable
``HYBRIDPOINT_MEMORY_LIMIT``, else :data:`DEFAULT_SHARE` of the memory available now; ``"off"`` disables it.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..errors import ConfigError, PointCloudError

__all__ = ["MEMORY_ENV", "DEFAULT_SHARE", "MemoryEstimate", "available_memory", "parse_memory", "memory_limit",
           "estimate_pairs", "estimate_nodes", "estimate_memory", "transformer_bytes", "check_memory", "check_nodes"]

MEMORY_ENV = "HYBRIDPOINT_MEMORY_LIMIT"
DEFAULT_SHARE = 0.75  # of the memory available when register starts

# Measured peak of a level-0 self search: ~110 bytes per unordered candidate pair (scipy's pair list, its
# transposed copy, float32 distances, two packed uint64 keys per pair); the rest covers the concurrent searches.
_BYTES_PER_PAIR = 128
# Ordered pairs within r ≈ _PAIR_FACTOR · Σ_v c_v² over voxels of side r (c_v points each): the ball of radius r
# holds π (surfaces) to 4.19 (volumes) voxels' worth of points. Estimate / actual count: 0.93 (uniform cube) to
# 1.23 (KITTI-like street sample) on the samples, 3DMatch fragments, an axis-aligned synthetic room and a plane.
_PAIR_FACTOR = 3.5
# Everything linear in the level-0 points (neighbour rows, features, KPConv blocks). Measured peaks of the room
# sample upsampled 4x / 6x (150 k / 230 k points, voxelize=False): 0.84x / 0.85x of the estimate (linear + search).
_BYTES_PER_POINT = 2048
_SAMPLE = 1_000_000  # points used for the pair estimate of a larger cloud
_NODE_SHARE = 0.5

_UNITS = {"": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}


def available_memory() -> int:
    """Bytes of memory available now: ``MemAvailable`` of /proc/meminfo (page cache counts as free), else the
    free physical pages (``os.sysconf``); 0 when neither can be read."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 0


def parse_memory(value: int | float | str) -> int | None:
    """Bytes from ``8589934592``, ``"8G"``, ``"8GB"``, ``"8GiB"``, ``"512M"``, ``"1.5g"``; None for ``"off"``."""
    if isinstance(value, str):
        text = value.strip().lower()
        if text in ("off", "none", "no", "0"):
            return None
        match = re.fullmatch(r"(\d+(?:\.\d*)?|\.\d+)\s*([kmgt]?)(?:i?b)?", text)
        if match is None:
            raise ConfigError(f"memory limit '{value}' is not a size (use bytes or e.g. 8G, 512M, or 'off')")
        number, unit = float(match.group(1)), _UNITS[match.group(2)]
    elif isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool):
        number, unit = float(value), 1
    else:
        raise ConfigError(f"memory limit must be a number of bytes or a string like '8G', got {value!r}")
    if not math.isfinite(number) or number <= 0:
        raise ConfigError(f"memory limit must be a positive size, got {value!r}")
    return int(number * unit)


def memory_limit(limit: int | float | str | None = None) -> int | None:
    """The limit in bytes: ``limit``, else ``$HYBRIDPOINT_MEMORY_LIMIT``, else DEFAULT_SHARE of the available
    memory; None means no limit (``"off"``, or the available memory cannot be read)."""
    if limit is not None:
        return parse_memory(limit)
    env = os.environ.get(MEMORY_ENV, "").strip()
    if env:
        try:
            return parse_memory(env)
        except ConfigError as exc:
            raise ConfigError(f"${MEMORY_ENV}: {exc}") from None
    available = available_memory()
    return int(DEFAULT_SHARE * available) if available > 0 else None


def _voxel_counts(points: np.ndarray, size: float) -> np.ndarray:
    """Points per occupied voxel of side ``size``: (V,) int64."""
    cells = np.floor(points / size).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    if float(np.prod(span.astype(np.float64))) < 2.0**62:
        key = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
        return np.unique(key, return_counts=True)[1]
    return np.unique(cells, axis=0, return_counts=True)[1]


def _sample(points: np.ndarray, seed: int = 0) -> np.ndarray:
    """At most :data:`_SAMPLE` of (N, 3) points, drawn uniformly with replacement (fast, and unbiased below)."""
    if len(points) <= _SAMPLE:
        return points
    return points[np.random.default_rng(seed).integers(0, len(points), _SAMPLE)]


def _pairs(sample: np.ndarray, n: int, radius: float) -> float:
    m = len(sample)
    if n == 0:
        return 0.0
    # A plane lying on a voxel boundary (a floor at z = 0) splits into two layers and halves Σ c²: the larger
    # of two grids half a voxel apart never sees that.
    sample_sq = max(float(np.square(_voxel_counts(sample + shift, radius).astype(np.float64)).sum())
                    for shift in (0.0, np.float32(radius / 2)))
    sum_sq = sample_sq if m == n else (sample_sq - m) * n * n / (m * (m - 1.0))
    return max(_PAIR_FACTOR * sum_sq, float(n))


def _nodes(sample: np.ndarray, cfg: Config) -> int:
    coarse = cfg.pyramid.voxel_size(cfg.pyramid.num_stages - 1)
    return int(_NODE_SHARE * len(_voxel_counts(sample, coarse))) if len(sample) else 0


def estimate_pairs(points: np.ndarray, radius: float) -> float:
    """Expected number of ordered pairs (i, j), i itself included, within ``radius`` of (N, 3) points.

    :data:`_PAIR_FACTOR` · Σ c² over the voxels of side ``radius``; for a cloud over :data:`_SAMPLE` points Σ c²
    comes from m points drawn with replacement: E[Σ c_s²] = m + m (m - 1) Σ c² / N², solved for Σ c²."""
    return _pairs(_sample(points), len(points), radius)


def estimate_nodes(points: np.ndarray, cfg: Config) -> int:
    """A low estimate of one cloud's node count: :data:`_NODE_SHARE` of its occupied voxels at the model's
    coarsest grid (0.53-0.74 of them became nodes on 3DMatch, KITTI and the samples; a large cloud's voxels are
    counted on a sample, which can only miss some), so that a refusal made on it before the pyramid is built is
    certain; the exact count is checked after (:func:`check_nodes`)."""
    return _nodes(_sample(points), cfg)


def transformer_bytes(node_counts: tuple[int, ...] | list[int], cfg: Config) -> float:
    """The geometric transformer's large buffers: per cloud the (N, N, hidden) embedding plus its (N, N) distance
    and (N, N, k) angle indices, and the attention scores (heads, N, M) of every self/cross pair, float32."""
    t = cfg.transformer
    n = [int(x) for x in node_counts]
    per_cloud = sum(4.0 * x * x * (t.hidden_dim + 1 + t.angle_k) for x in n)
    attention = 4.0 * t.num_heads * 2 * sum(n) ** 2
    return per_cloud + attention


@dataclass
class MemoryEstimate:
    """Bytes each stage needs at its peak, and the sizes they come from (one entry per cloud)."""

    points: tuple[int, ...]
    pairs: tuple[float, ...]
    nodes: tuple[int, ...]
    neighbor_search: float
    transformer: float
    linear: float

    @property
    def total(self) -> float:
        # The searches are done before the model runs: the peak is the larger stage on top of the linear part.
        return self.linear + max(self.neighbor_search, self.transformer)


def estimate_memory(clouds: list[np.ndarray], cfg: Config) -> MemoryEstimate:
    """Estimate, before anything is built, the memory of registering (N_i, 3) ``clouds`` (as fed to the model)."""
    points = tuple(len(c) for c in clouds)
    samples = [_sample(np.asarray(c, dtype=np.float32)) for c in clouds]
    pairs = tuple(_pairs(c, n, cfg.pyramid.radius(0)) for c, n in zip(samples, points))
    nodes = tuple(_nodes(c, cfg) for c in samples)
    # Clouds are searched one after the other: the largest one's pairs are the peak.
    search = _BYTES_PER_PAIR / 2 * max(pairs, default=0.0)
    return MemoryEstimate(points=points, pairs=pairs, nodes=nodes, neighbor_search=search,
                          transformer=transformer_bytes(nodes, cfg), linear=_BYTES_PER_POINT * float(sum(points)))


def _gb(x: float) -> str:
    return f"{x / 2**30:.1f} GB"


def _budget(limit: int | float | str | None, device: object = None) -> tuple[int | None, str]:
    """(bytes, where they come from) for the model stage on ``device`` (a CUDA device: its free memory)."""
    if limit is not None:
        return parse_memory(limit), "memory_limit"
    if os.environ.get(MEMORY_ENV, "").strip():
        return memory_limit(None), f"${MEMORY_ENV}"
    if device is not None and str(device).startswith("cuda"):
        import torch

        free, _ = torch.cuda.mem_get_info(torch.device(device))
        return int(DEFAULT_SHARE * free), f"{DEFAULT_SHARE:.0%} of the free memory of {device}"
    return memory_limit(None), f"{DEFAULT_SHARE:.0%} of the available memory"


def _sizes(names: tuple[str, ...], points: tuple[int, ...]) -> str:
    return ", ".join(f"{name} {n} points" for name, n in zip(names, points))


def _transformer_error(names: tuple[str, ...], points: tuple[int, ...], nodes: tuple[int, ...], need: float,
                       where: str, cfg: Config, approx: str) -> PointCloudError:
    coarse = cfg.pyramid.voxel_size(cfg.pyramid.num_stages - 1)
    counts = ", ".join(f"{name} {approx}{n}" for name, n in zip(names, nodes))
    return PointCloudError(
        f"{_sizes(names, points)} give {counts} nodes on the model's {coarse:g} m coarsest grid: the geometric "
        f"transformer would need ~{_gb(need)}, over the {where}: is it a large outdoor scan? use the outdoor model "
        "(CLI --model outdoor) or one with a coarser grid, crop the clouds, check the units (--scale), or raise "
        "the limit")


def check_memory(clouds: list[np.ndarray], cfg: Config, limit: int | float | str | None = None,
                 device: object = None, names: tuple[str, ...] = ("ref", "src")) -> MemoryEstimate:
    """Before the pyramid: refuse with a one-line PointCloudError naming the fix when the neighbour search or
    the transformer (at the low node estimate) would need more than the limit (:func:`memory_limit`).

    Args:
        clouds: the (N_i, 3) clouds as they will enter the pyramid (after voxelisation).
        device: where the model runs (a CUDA device budgets the transformer against its free memory).
    Returns:
        the estimate.
    """
    est = estimate_memory(clouds, cfg)
    host, host_where = _budget(limit)
    if host is not None and est.linear + est.neighbor_search > host:
        per_point = max(p / max(n, 1) for p, n in zip(est.pairs, est.points))
        raise PointCloudError(
            f"{_sizes(names, est.points)}, ~{per_point:.0f} neighbours each within {cfg.pyramid.radius(0):g} m: the "
            f"neighbour search would need ~{_gb(est.linear + est.neighbor_search)}, over the limit of {_gb(host)} "
            f"({host_where}): voxelize the input (voxelize='auto', the default, or True), use a model with a "
            "coarser grid (the outdoor model for large scenes), or raise the limit")
    model, model_where = _budget(limit, device) if device is not None else (host, host_where)
    if model is not None and est.linear + est.transformer > model:
        raise _transformer_error(names, est.points, est.nodes, est.linear + est.transformer,
                                 f"limit of {_gb(model)} ({model_where})", cfg, "at least ~")
    return est


def check_nodes(node_counts: list[int] | np.ndarray, points: list[int] | np.ndarray, cfg: Config,
                limit: int | float | str | None = None, device: object = None,
                names: tuple[str, ...] = ("ref", "src")) -> None:
    """After the pyramid, with the exact node counts: the same transformer check as :func:`check_memory`."""
    nodes = tuple(int(n) for n in node_counts)
    sizes = tuple(int(n) for n in points)
    budget, where = _budget(limit, device)
    need = _BYTES_PER_POINT * float(sum(sizes)) + transformer_bytes(nodes, cfg)
    if budget is not None and need > budget:
        raise _transformer_error(names, sizes, nodes, need, f"limit of {_gb(budget)} ({where})", cfg, "")
