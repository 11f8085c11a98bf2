"""The public API: ``load_model`` and ``register``.

    import hybridpoint
    model = hybridpoint.load_model()                       # shipped indoor model, CPU or GPU
    result = hybridpoint.register("src.ply", "ref.ply", model)
    result.transform                                       # (4, 4) float64, maps src into ref
"""

from __future__ import annotations

import logging
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import Config
from .data.grid import bounds, grid_subsample, voxel_keys
from .data.io import as_points
from .data.neighbors import kd_tree
from .errors import ConfigError, HybridPointError, PointCloudError
from .model.backbone import ReferenceCache
from .model.checkpoint import load_checkpoint
from .model.hybridpoint import HybridPoint
from .geometry import apply_transform, inverse_transform
from .registration.metrics import correspondence_inliers, evaluate_registration
from .runtime import tune_allocator_unless_opted_out
from . import search as S

logger = logging.getLogger("hybridpoint")

# Coordinates beyond this (in metres) lose float32 precision; such clouds are shifted before the model.
_CENTER_BEYOND = 1e3
DEFAULT_REFINE = "gicp"  # register's local refinement (None: the model's transform as is)
_MCD_GRID_FACTOR = 2.0  # the default max_correspondence_distance in model input voxels


@dataclass
class RegistrationResult:
    """What ``register`` returns. All arrays are NumPy, in the input clouds' own frames and units.

    Directions: ``transform`` is ``T_ref_src`` (``ref ≈ R @ src + t``). In Open3D's words src is the *source* and
    ref the *target* (``evaluate_registration(source=src, target=ref, d, transform)``); small_gicp calls the same
    matrix ``T_target_source`` and takes ``align(target=ref, source=src, ...)``.

    Attributes:
        transform: (4, 4) float64 ``T_ref_src``; also ``transformation`` (Open3D's name) and ``T_ref_src``.
        fitness / inlier_rmse: exactly Open3D's ``evaluate_registration(src, ref, max_correspondence_distance,
            transform)`` on the clouds as passed in: the share of src points whose nearest ref point is closer
            than the distance, and the RMSE of those distances (input units).
        correspondence_set: (K, 2) int64 ``(src index, ref index)`` of those pairs (Open3D's order and meaning).
        max_correspondence_distance: the distance used (input units).
        ref_corr_points / src_corr_points: (C, 3) the model's dense correspondences; ``corr_scores`` (C,) their
            probability.
        corr_indices: (C, 2) int64 ``(src index, ref index)`` into the input clouds: the input point nearest to
            each model correspondence point (the same point when the clouds were not voxelised; otherwise the
            model saw voxel centroids and this is the closest original point).
        inlier_mask: (C,) bool, model correspondences within the model's acceptance radius under ``transform``;
            ``inlier_ratio`` their share (what ``fitness`` meant in earlier development versions).
        ref_nodes / src_nodes: (N, 3) / (M, 3) nodes (salient first, see ``num_salient``).
        node_corr: (P, 2) int64 matched (ref, src) node indices.
        num_salient: (ref, src) number of salient nodes.
        timings: seconds per stage.
        refinement: what the local refinement did (``Refinement.to_dict()``: method, backend, accepted, fitness
            and RMSE before / after, seconds, message), or None when it did not run (it runs only on successful
            estimates). When the refined fit was worse the unrefined transform is kept and
            ``refinement["accepted"]`` is False.
        success: whether the estimate passed the calibrated checks of
            :mod:`hybridpoint.registration.confidence` (False also when no transform could be estimated).
        confidence: 0-1, the calibrated score behind ``success`` (of the model's estimate, before refinement).
        failure_reason / message: why ``success`` is False (empty when it is True).
        diagnostics: the criterion's inputs (inlier_ratio, num_inliers, inlier_cells, overlap, constraint).
        num_hypotheses: network passes run (1 without rotation search); search_rotation: (3, 3) the rotation
            of the source (about its centroid) under which the chosen estimate was found; search_log: one dict
            per pass (role: first / follow-up / seed / rival / resample, its source rotation and angle, transform,
            confidence, success and criterion inputs; rival_margin when a rival capped the confidence).
    """

    transform: np.ndarray
    ref_corr_points: np.ndarray
    src_corr_points: np.ndarray
    corr_scores: np.ndarray
    ref_nodes: np.ndarray
    src_nodes: np.ndarray
    node_corr: np.ndarray
    num_salient: tuple[int, int]
    timings: dict[str, float] = field(default_factory=dict)
    inlier_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    fitness: float = 0.0
    inlier_rmse: float = 0.0
    success: bool = True
    message: str = ""
    inlier_ratio: float = 0.0
    max_correspondence_distance: float = 0.0
    correspondence_set: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    corr_indices: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    refinement: dict[str, Any] | None = None
    confidence: float = 0.0
    diagnostics: dict[str, float] = field(default_factory=dict)
    num_hypotheses: int = 1
    search_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    search_log: list[dict] = field(default_factory=list)

    @property
    def failure_reason(self) -> str:
        return self.message

    @property
    def transformation(self) -> np.ndarray:
        """Open3D's name for ``transform``."""
        return self.transform

    @property
    def T_ref_src(self) -> np.ndarray:
        return self.transform

    @property
    def T_src_ref(self) -> np.ndarray:
        """The inverse transform: maps ref into src."""
        return invert_transform(self.transform)

    @property
    def refined(self) -> bool:
        """The returned transform is the refined one."""
        return bool(self.refinement and self.refinement["accepted"])

    def apply(self, points: Any) -> Any:
        """Map src-frame points into the ref frame: (N, 3) array -> (N, 3) float64 array; an Open3D
        ``geometry.PointCloud`` or ``t.geometry.PointCloud`` -> a transformed copy of the same type."""
        if hasattr(points, "transform") and hasattr(points, "clone"):  # open3d.t.geometry.PointCloud
            import open3d as o3d

            return points.clone().transform(o3d.core.Tensor(self.transform))
        if hasattr(points, "transform") and hasattr(points, "points"):  # open3d.geometry.PointCloud
            return type(points)(points).transform(self.transform)
        return apply_transform(points, self.transform)

    def to_open3d(self) -> Any:
        """An ``open3d.pipelines.registration.RegistrationResult`` with this transformation, fitness, inlier_rmse
        and correspondence_set."""
        try:
            import open3d as o3d
        except ImportError:
            raise HybridPointError("to_open3d needs Open3D: pip install open3d (or open3d-cpu)") from None
        out = o3d.pipelines.registration.RegistrationResult()
        out.transformation = self.transform
        out.fitness, out.inlier_rmse = self.fitness, self.inlier_rmse
        out.correspondence_set = o3d.utility.Vector2iVector(self.correspondence_set.astype(np.int32))
        return out

    def to_dict(self) -> dict[str, Any]:
        """A JSON-friendly summary (no point arrays)."""
        return {
            "transform": self.transform.tolist(),
            "convention": "maps src into ref (ref = R @ src + t)",
            "num_correspondences": int(len(self.corr_scores)),
            "num_node_correspondences": int(len(self.node_corr)),
            "num_nodes": [int(len(self.ref_nodes)), int(len(self.src_nodes))],
            "num_salient": list(self.num_salient),
            "fitness": self.fitness,
            "inlier_rmse": self.inlier_rmse,
            "max_correspondence_distance": self.max_correspondence_distance,
            "num_correspondence_set": int(len(self.correspondence_set)),
            "inlier_ratio": self.inlier_ratio,
            "refinement": self.refinement,
            "success": self.success,
            "confidence": self.confidence,
            "failure_reason": self.message,
            "diagnostics": self.diagnostics,
            "num_hypotheses": self.num_hypotheses,
            "timings": self.timings,
        }


# The public names (``hybridpoint.apply_transform`` / ``hybridpoint.invert_transform``) of the geometry ops.
invert_transform = inverse_transform


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``device`` as a torch.device that exists on this machine (None: :func:`default_device`).

    Raises:
        ConfigError: not a device name, or an accelerator this machine does not have (e.g. ``cuda:7``).
    """
    if device is None:
        return default_device()
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ConfigError(f"unknown device '{device}' (use cpu, cuda or cuda:N)") from None
    if dev.type == "cpu":
        return dev
    backend = getattr(torch, dev.type, None) if dev.type != "mps" else torch.backends.mps
    if backend is None or not hasattr(backend, "is_available"):
        raise ConfigError(f"unsupported device '{device}' (use cpu, cuda or cuda:N)")
    if not backend.is_available():
        raise ConfigError(f"device '{device}': {dev.type.upper()} is not available on this machine (use --device cpu)")
    count = backend.device_count() if hasattr(backend, "device_count") else 1
    if dev.index is not None and dev.index >= count:
        raise ConfigError(f"device '{device}': this machine has {count} {dev.type.upper()} device"
                          f"{'s' * (count != 1)} ({dev.type}:0 to {dev.type}:{count - 1})")
    return dev


def load_model(weights: str | Path | None = None, config: str | Path | Config | None = None,
               device: str | torch.device | None = None) -> HybridPoint:
    """A ready model in eval mode.

    Args:
        weights: an official HybridPoint/GeoTransformer ``.pth.tar`` or one of our ``.safetensors``; None → the
            shipped model picked by ``config``: ``indoor`` (default; also for 3DMatch-like presets) or
            ``outdoor`` (for KITTI-like presets), with its own embedded config.
        config: preset name (``3dmatch``, ``kitti``, ``geotransformer-3dmatch``, ...), a ``config.json`` path, or
            a Config; with ``weights=None`` also ``indoor`` / ``outdoor``. None → the checkpoint's own config (or
            guessed from an official checkpoint's keys).
        device: ``cpu``, ``cuda``, ``cuda:1``...; default CUDA when available.
    """
    device = resolve_device(device)
    if weights is None:
        from .weights import default_weights_path

        # The shipped models are smaller variants of the presets: the preset only picks which one.
        weights, config = default_weights_path(config), None
    model = load_checkpoint(weights, config=config)
    return model.to(device).eval()


OUTDOOR_EXTENT = (30.0, 1000.0)  # metres: a scene this large goes to the outdoor model when none is given
_shipped: dict[tuple[str, str], HybridPoint] = {}


def choose_model(src: Any, ref: Any, scale: float = 1.0) -> str:
    """``"outdoor"`` when the larger cloud spans 30-1000 m (LiDAR scans), else ``"indoor"`` (rooms, objects;
    and millimetre input, which the indoor model's scale check then explains)."""
    extent = max(_extent(p) * abs(scale) if len(p) else 0.0 for p in (as_points(src, "src"), as_points(ref, "ref")))
    return "outdoor" if OUTDOOR_EXTENT[0] < extent <= OUTDOOR_EXTENT[1] else "indoor"


def _extent(points: np.ndarray) -> float:
    """The longest side of the (N, 3) points' axis-aligned bounding box."""
    lo, hi = bounds(points)
    return float(np.max(hi - lo))


def shipped_model(name: str, device: str | torch.device | None = None) -> HybridPoint:
    """The shipped ``indoor`` / ``outdoor`` model, loaded once per process and device."""
    dev = resolve_device(device)
    key = (name, str(dev))
    if key not in _shipped:
        _shipped[key] = load_model(config=name, device=dev)
    return _shipped[key]


def prepare_cloud(points: Any, name: str, cfg: Config, voxelize: bool | str = "auto",
                  scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Validate, scale, optionally shift and voxelise one cloud for the model.

    Returns:
        (N, 3) float32 points for the model and the (3,) float64 offset that was subtracted.
    """
    pts, offset = model_frame(points, name, cfg, scale)
    return _model_input(pts, name, cfg, voxelize), offset


def _model_input(pts: np.ndarray, name: str, cfg: Config, voxelize: bool | str) -> np.ndarray:
    """:func:`model_frame` points as the model takes them: float32, checked for scale, voxelised."""
    pts32 = np.ascontiguousarray(pts, dtype=np.float32)
    _check_scale(pts32, name, cfg)
    return voxelized(pts32, cfg, voxelize)


def model_frame(points: Any, name: str, cfg: Config, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """One cloud scaled and, when far from the origin, shifted: (N, 3) points (float64 unless given float32) and
    the (3,) float64 offset that was subtracted (:func:`prepare_cloud` without the checks and the voxelisation)."""
    _check_scale_value(scale)
    pts = as_points(points, name=name)
    if scale != 1.0:
        pts = pts * scale
    offset = np.zeros(3)
    if np.abs(pts).max() > _CENTER_BEYOND:
        # Shift by a multiple of the coarsest voxel so the grid partition stays the same as without the shift.
        coarse = cfg.pyramid.voxel_size(cfg.pyramid.num_stages - 1)
        offset = np.round(pts.mean(axis=0) / coarse) * coarse
        pts = pts - offset
    return pts, offset


def voxelized(pts32: np.ndarray, cfg: Config, voxelize: bool | str = "auto") -> np.ndarray:
    """(N, 3) float32 points grid-subsampled at the model's input voxel: always (``voxelize`` True), never (False)
    or when that removes more than a fifth of them (``"auto"``)."""
    if voxelize:
        down, _ = grid_subsample(pts32, np.array([len(pts32)]), cfg.pyramid.init_voxel_size)
        if voxelize != "auto" or len(down) < 0.8 * len(pts32):
            return np.ascontiguousarray(down, dtype=np.float32)
    return pts32


_UNIT_GUESSES = ((0.001, "millimetres"), (0.01, "centimetres"))


def _check_scale(points: np.ndarray, name: str, cfg: Config) -> None:
    """(N, 3) points in metres for this model? Otherwise say what was seen: a few far outliers, or a whole cloud
    in other units (with the scales whose result fits the model)."""
    extent = _extent(points)
    coarse = cfg.pyramid.voxel_size(cfg.pyramid.num_stages - 1)
    if extent / coarse > 5000:
        raise PointCloudError(_too_large_message(points, name, extent, coarse))
    if extent < 2 * coarse:
        raise PointCloudError(
            f"{name} spans only {extent:.4g} units, less than two of the model's coarsest voxels ({coarse} m): "
            "is the scale right? pass a scale (CLI --scale) so that units are metres, or use the indoor model")
    _check_density(points, name, cfg, extent)


SPARSE_CELL = 4  # input voxels: a cloud whose points mostly sit alone in cells of this many voxels is too sparse
SPARSE_SHARE = 0.5
_SHIPPED_GRIDS = (0.025, 0.3)  # metres: the input grids of the shipped indoor and outdoor models


def _check_density(points: np.ndarray, name: str, cfg: Config, extent: float) -> None:
    """Points far sparser than the model's input grid leave its first convolutions without neighbours and make
    the last level's nodes nearly as many as the points (a transformer pass then takes minutes: centimetres read
    as metres give ~5,600 nodes for a room instead of ~300). Refuse with the spacing seen and a guess at the units."""
    voxel = cfg.pyramid.init_voxel_size
    if len(points) < 100 or len(np.unique(voxel_keys(points, SPARSE_CELL * voxel))) <= SPARSE_SHARE * len(points):
        return
    sample = points[np.random.default_rng(0).choice(len(points), min(2000, len(points)), replace=False)]
    spacing = float(np.median(kd_tree(points).query(sample, k=2)[0][:, 1]))
    # A unit is a plausible guess when it puts the spacing near a shipped model's grid (2.5 cm indoor, 0.3 m outdoor).
    guesses = "; ".join(f"as {unit} its points are {spacing * u:.3g} m apart and it spans {extent * u:.3g} m: pass "
                        f"scale={u:g} (CLI --scale {u:g})" for u, unit in _UNIT_GUESSES
                        if any(0.25 * grid <= spacing * u <= 2 * grid for grid in _SHIPPED_GRIDS))
    coarser = " (the outdoor model's is 0.3 m)" if voxel < _SHIPPED_GRIDS[-1] else ""
    raise PointCloudError(
        f"{name}: its points are a median {spacing:.3g} units apart, {spacing / voxel:.0f}× the model's {voxel} m "
        f"input grid, so the model sees hardly any neighbours (and a pass would take minutes); "
        + (f"are the units wrong? {guesses}; or " if guesses else "")
        + f"use a model with a coarser input grid{coarser}")


def _too_large_message(points: np.ndarray, name: str, extent: float, coarse: float) -> str:
    sample = points[::max(1, len(points) // 200_000)]
    low, high = np.percentile(sample, [1, 99], axis=0)
    margin = float(np.max(high - low))  # the bulk's box grown by its own size: a real scene never reaches past it
    outlier = np.any((points < low - margin) | (points > high + margin), axis=1)
    bulk = points[~outlier]
    bulk_extent = _extent(bulk) if len(bulk) else 0.0
    seen = f"{name} spans {extent:.4g} units, {extent / coarse:.0f}× the model's coarsest voxel ({coarse} m)"
    count = int(outlier.sum())
    if count and 0 < bulk_extent <= 5000 * coarse:
        rows = ", ".join(map(str, np.flatnonzero(outlier)[:3].tolist())) + (", ..." if count > 3 else "")
        return (f"{seen}, but {count} far outlier point{'s make' if count != 1 else ' makes'} that extent "
                f"(row{'s' * (count != 1)} {rows}): the other points span {bulk_extent:.4g} units, so the units "
                "look right; remove the outliers")
    fits = [(u, unit) for u, unit in _UNIT_GUESSES if 2 * coarse <= bulk_extent * u <= OUTDOOR_EXTENT[1]]
    if not fits:
        return (f"{seen}: too large for this model in metres, millimetres or centimetres; crop the scene, or use the "
                "outdoor model (CLI --model outdoor) for large scenes")
    guesses = "; ".join(
        f"as {unit} it spans {bulk_extent * u:.3g} m: pass scale={u:g} (CLI --scale {u:g})"
        + (" with the outdoor model (--model outdoor)" if bulk_extent * u > OUTDOOR_EXTENT[0] else "")
        for u, unit in fits)
    return (f"{seen}: the whole cloud is that large, are the units {' or '.join(n for _, n in fits)}? "
            f"{guesses}; or use the outdoor model for large scenes in metres")


def _check_scale_value(scale: Any) -> None:
    if isinstance(scale, bool) or not isinstance(scale, (int, float, np.integer, np.floating)):
        raise ConfigError(f"scale must be a number, got {scale!r}")
    if not (np.isfinite(scale) and scale > 0):
        raise ConfigError(f"scale must be a finite number > 0 (e.g. 0.001 for millimetres), got {scale}")


def _check_register_options(scale: Any, voxelize: Any, num_correspondences: Any, memory_limit: Any,
                            max_passes: Any = None, search_time_limit: Any = None) -> None:
    """ConfigError (one line) for option values ``register`` cannot honour."""
    from .data.memory import parse_memory

    _check_scale_value(scale)
    if memory_limit is not None:
        parse_memory(memory_limit)
    if not (isinstance(voxelize, (bool, np.bool_)) or (isinstance(voxelize, str) and voxelize == "auto")):
        raise ConfigError(f"voxelize must be True, False or 'auto', got {voxelize!r}")
    for name, value in (("num_correspondences", num_correspondences), ("max_passes", max_passes)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1):
            raise ConfigError(f"{name} must be a positive integer or None, got {value!r}")
    if search_time_limit is not None and (isinstance(search_time_limit, bool)
                                          or not isinstance(search_time_limit, (int, float, np.integer, np.floating))
                                          or not np.isfinite(search_time_limit) or search_time_limit <= 0):
        raise ConfigError(f"search_time_limit must be a number of seconds > 0 or None, got {search_time_limit!r}")


def register(src: Any, ref: Any, model: HybridPoint | None = None, *, device: str | torch.device | None = None,
             voxelize: bool | str = "auto", scale: float = 1.0, neighbor_limits: list[int] | None = None,
             num_correspondences: int | None = None, estimator: str = "lgr", ransac_iterations: int = 1000,
             seed: int | None = 0, memory_limit: int | str | None = None,
             max_correspondence_distance: float | None = None, refine: str | None = DEFAULT_REFINE,
             rotation_search: bool | str | None = None, search_space: str | None = None,
             max_passes: int | None = None, search_time_limit: float | None = None) -> RegistrationResult:
    """Register ``src`` onto ``ref``: the rigid transform that maps src into ref.

    Args:
        src / ref: (N, 3) arrays, torch tensors, Open3D point clouds (legacy or ``open3d.t``) or file paths.
        model: from ``load_model``; default the shipped model that fits the data (:func:`choose_model`: outdoor
            for scenes spanning 30-1000 m, else indoor).
        voxelize: ``"auto"`` grid-subsamples at the model's input voxel when the cloud is denser than it;
            True always, False never (the reference feeds its input as is).
        scale: multiply coordinates by this first (e.g. 0.001 for millimetres); the transform is returned in the
            input's units.
        neighbor_limits: override the model's per-level neighbour limits.
        num_correspondences: keep only the N highest-scoring correspondences for the returned set and for
            RANSAC (the paper evaluates with 1000).
        estimator: ``"lgr"`` (default) or ``"ransac"`` over the same correspondences.
        rotation_search: ``"auto"``: when the first pass is not decisive (confidence < 0.9), register turned
            copies of the source (by each pass's own estimate, then by seed rotations;
            :mod:`.registration.rotation_search`) until one succeeds, check that success against its rivals, and
            keep the most confident result; ``"on"``: run the whole search plan (at most ``max_passes``); ``"off"`` /
            False: the paper's single pass (the reference's computation exactly). A rotation-invariant model
            (``backbone.local_frames``) gives the same answer for the same points turned, so its search registers
            the source resampled instead: turned by each of ``rotation_search.RESAMPLE_TURNS`` and voxelised
            again (a full pass each, after a first pass that is not decisive; ``"on"``: always).
            Either way, when the first pass fails and one cloud on its own is degenerate (a plane, a line, a
            sphere), the result is a failure that says so, without a search. None (default):
            ``$HYBRIDPOINT_ROTATION_SEARCH``, else ``"auto"``.
        search_space: ``"so3"`` (any rotation; default for indoor models) or ``"yaw"`` (about +z, for
            gravity-aligned LiDAR; default for outdoor models, i.e. an input grid of 10 cm or more).
        max_passes: the most network passes a search may run, the first included (default 24 when the clouds'
            plane frames seed it, else 48). More finds more right answers on low-overlap pairs, at ~0.15-0.5 s a
            pass (3DLoMatch mini: 29 right of 55 cases at 24, 33 at 40; ``benchmarks/bench_search_budget.py``).
        search_time_limit: seconds (wall clock, from the call's start) a search may run: no further pass starts
            that would end past the limit if it lasted as long as the last one (the first search pass: as long as
            the preprocessing and the first pass; reading the clouds and loading the model count towards the
            limit but not towards that estimate). The first pass always runs, and the refinement after the
            search (~0.1-0.3 s) is not counted. Default None: no limit, so the answer does not depend on the
            machine's speed. With a limit a slower or busier machine runs fewer passes and may give another
            answer; a failure says when the limit cut the search, and in ``"auto"`` a success whose rival check
            it cut is not flagged (in ``"on"`` an answer is judged against the passes that ran, as without a
            limit).
        memory_limit: refuse (PointCloudError) before building anything when the estimated memory exceeds this
            (bytes or e.g. ``"8G"``; ``"off"`` disables); default ``$HYBRIDPOINT_MEMORY_LIMIT``, else 75 % of the
            available memory (see :mod:`hybridpoint.data.memory`).
        max_correspondence_distance: Open3D's ``d``, in input units: ``fitness`` / ``inlier_rmse`` /
            ``correspondence_set`` are ``evaluate_registration(src, ref, d, transform)`` and refinement pairs
            points closer than it. Default: twice the model's input grid (:func:`default_max_correspondence_distance`:
            5 cm indoor, 0.6 m outdoor), divided by ``scale``.
        refine: ``"gicp"`` (default), ``"icp"`` (point-to-plane) or None (the model's transform as is, the reference
            behaviour): local refinement from the model's transform on the input clouds, first within 4 d on a
            grid of twice the model's input voxel, then within d on the input voxel's grid
            (:func:`hybridpoint.registration.refine.refine`; small_gicp when installed, else NumPy). The refined
            transform is kept only if its fit at d is not worse (``result.refinement`` says which).
    Returns:
        a RegistrationResult; ``success`` / ``confidence`` / ``failure_reason`` say whether to trust it
        (:mod:`hybridpoint.registration.confidence`).
    """
    from .data.memory import check_memory, check_nodes
    from .data.pyramid import build_pyramid
    from .registration.confidence import Assessor
    from .registration import rotation_search as rs

    _check_register_options(scale, voxelize, num_correspondences, memory_limit, max_passes, search_time_limit)
    clock = S.SearchClock(search_time_limit)  # from the call's start: reading the files and the model count too
    tune_allocator_unless_opted_out()
    mode = rs.normalize_mode(os.environ.get("HYBRIDPOINT_ROTATION_SEARCH", "auto") if rotation_search is None
                             else rotation_search)
    src, ref = as_points(src, "src"), as_points(ref, "ref")  # read files once
    if model is None:
        model = shipped_model(choose_model(src, ref, scale), device)
    if estimator not in ("lgr", "ransac"):
        raise ConfigError(f"unknown estimator '{estimator}' (use 'lgr' or 'ransac')")
    _check_refine_options(refine, max_correspondence_distance)
    cfg = model.cfg
    space = search_space or ("yaw" if cfg.pyramid.init_voxel_size >= 0.1 else "so3")
    if space not in ("so3", "yaw"):
        raise ConfigError(f"search_space must be 'so3' or 'yaw', got {search_space!r}")
    dev = next(model.parameters()).device
    timings: dict[str, float] = {}
    start = time.perf_counter()
    clock.begin_preprocessing()
    ref_pts, ref_off = prepare_cloud(ref, "ref", cfg, voxelize, scale)
    src_frame, src_off = model_frame(src, "src", cfg, scale)  # kept: a resampling search turns it
    src_pts = _model_input(src_frame, "src", cfg, voxelize)
    check_memory([ref_pts, src_pts], cfg, memory_limit, dev)
    if neighbor_limits is None and cfg.pyramid.neighbor_limits is None:
        from .data.pyramid import calibrate_neighbor_limits

        # Official KITTI checkpoints ship without limits (the reference calibrates on its training set).
        warnings.warn("the model has no neighbour limits: calibrating them on this pair; pass neighbor_limits "
                      "(or a config that sets pyramid.neighbor_limits) to match a reference run", stacklevel=2)
        neighbor_limits = calibrate_neighbor_limits([[ref_pts, src_pts]], cfg)
    # upsampling[0] is computed by the reference but never read by the decoder.
    pyramid = build_pyramid([ref_pts, src_pts], cfg, neighbor_limits=neighbor_limits, full_upsampling=False)
    check_nodes(pyramid.lengths[-1], pyramid.lengths[0], cfg, memory_limit, dev)
    batch = pyramid.to_torch(dev)
    timings["preprocess"] = time.perf_counter() - start

    # A search turns only the source: its passes reuse the reference's backbone share of the first pass.
    assessor = Assessor(ref_pts, src_pts, 2.0 * cfg.pyramid.init_voxel_size, cfg.fine.acceptance_radius,
                        cfg.pyramid.voxel_size(cfg.pyramid.num_stages - 1))
    passes = S.Passes(model, timings, num_correspondences, estimator, ransac_iterations, seed,
                      ReferenceCache() if mode != "off" else None, assessor)
    first = passes.run(batch)
    search = S.Search(first, passes.assess(first), clock)
    t0 = time.perf_counter()
    degenerate = None if search.verdict.success else assessor.degenerate(search.verdict)
    timings["assessment"] += time.perf_counter() - t0
    searching = mode == "on" or (mode == "auto" and search.verdict.confidence < rs.DECISIVE)
    clock.begin_search()
    if degenerate is not None:  # a plane, a line, a sphere: no rotation can help
        search.verdict = degenerate
    elif searching and cfg.backbone.local_frames:  # an invariant model answers the same turned: resample instead
        def resample(turned: np.ndarray) -> dict:
            clouds = [ref_pts, voxelized(turned, cfg, voxelize)]
            return build_pyramid(clouds, cfg, neighbor_limits=neighbor_limits, full_upsampling=False).to_torch(dev)

        S.search_resampled(search, passes, src_frame, resample, max_passes)
    elif searching:
        S.search_turned(search, passes, batch, ref_pts, src_pts, cfg, space, mode, max_passes)
    return _result(search.best, search.stopped_verdict(), search.log, timings, start, cfg, ref_off, src_off, scale,
                   src, ref, max_correspondence_distance, refine)


def _result(best: S.Estimate, verdict, log: list[dict], timings: dict, start: float, cfg: Config, ref_off: np.ndarray,
            src_off: np.ndarray, scale: float, src: np.ndarray, ref: np.ndarray,
            max_correspondence_distance: float | None, refine: str | None) -> RegistrationResult:
    """The chosen estimate back in the input frames: undo the per-cloud offsets, then the scale."""
    out = best.out
    np_ = lambda x: x.detach().cpu().numpy().astype(np.float64)  # noqa: E731
    M = best.search_rotation
    transform = _unshift(best.transform, ref_off, src_off)
    ref_corr, src_corr = best.ref_corr + ref_off, best.src_corr + src_off
    ref_nodes = np_(out.nodes.ref_points_c) + ref_off
    src_nodes = apply_transform(np_(out.nodes.src_points_c), inverse_transform(M)) + src_off
    if scale != 1.0:
        transform[:3, 3] /= scale
        ref_corr, src_corr, ref_nodes, src_nodes = (x / scale for x in (ref_corr, src_corr, ref_nodes, src_nodes))
    for entry in log:  # each pass's transform in the input frames too
        T = _unshift(entry["transform"], ref_off, src_off)
        T[:3, 3] /= scale
        entry["transform"] = T.tolist()
    node_corr = np.stack([out.node_corr.ref_indices.cpu().numpy(), out.node_corr.src_indices.cpu().numpy()], 1)
    d = max_correspondence_distance or default_max_correspondence_distance(cfg) / abs(scale)
    fit = _fit_and_refine(src, ref, transform, ref_corr, src_corr, d, refine if verdict.success else None,
                          cfg.pyramid.init_voxel_size / abs(scale), cfg.fine.acceptance_radius / scale, timings)
    timings["total"] = time.perf_counter() - start
    return RegistrationResult(
        ref_corr_points=ref_corr, src_corr_points=src_corr, corr_scores=best.scores,
        ref_nodes=ref_nodes, src_nodes=src_nodes, node_corr=node_corr.astype(np.int64),
        num_salient=(out.nodes.ref_num_salient, out.nodes.src_num_salient), timings=timings,
        success=verdict.success, message=verdict.failure_reason, max_correspondence_distance=d,
        confidence=verdict.confidence, diagnostics=dict(verdict.features), num_hypotheses=len(log),
        search_rotation=M[:3, :3].copy(), search_log=log, **fit)


def default_max_correspondence_distance(cfg: Config) -> float:
    """Twice the model's input grid (``cfg.pyramid.init_voxel_size``): 5 cm indoor, 0.6 m outdoor (metres).

    On correctly aligned pairs a point's nearest neighbour on the other cloud lies within about one voxel
    diagonal (1.7 voxels) of it at the model's own grid; twice the voxel keeps those pairs and little more
    (``benchmarks/bench_refine.py --distances`` prints fitness under the ground truth against the distance).
    """
    return _MCD_GRID_FACTOR * cfg.pyramid.init_voxel_size


def _check_refine_options(refine: str | None, max_correspondence_distance: float | None) -> None:
    from .registration.refine import REFINE_METHODS

    if refine is not None and refine not in REFINE_METHODS:
        raise ConfigError(f"unknown refine '{refine}' (use {', '.join(REFINE_METHODS)} or None)")
    if max_correspondence_distance is not None and not (np.isfinite(max_correspondence_distance)
                                                        and max_correspondence_distance > 0):
        raise ConfigError(f"max_correspondence_distance must be a positive number, got {max_correspondence_distance}")


def _fit_and_refine(src: np.ndarray, ref: np.ndarray, transform: np.ndarray, ref_corr: np.ndarray,
                    src_corr: np.ndarray, d: float, refine: str | None, grid: float, acceptance_radius: float,
                    timings: dict[str, float]) -> dict[str, Any]:
    """Refine ``transform`` (when ``refine``), then the Open3D metrics and index correspondences on the
    input clouds src (M, 3) / ref (N, 3): the RegistrationResult fields that depend on the final transform."""
    t0 = time.perf_counter()
    ref_tree = kd_tree(ref)
    refinement = None
    if refine is not None:
        from .registration.refine import refine as run_refine

        outcome = run_refine(src, ref, transform, d, method=refine, voxel_size=grid, ref_tree=ref_tree)
        transform, refinement = outcome.transform, outcome.to_dict()
        timings["refine"] = time.perf_counter() - t0
        if not outcome.accepted:  # a routine outcome (result.refinement says so): no warning
            logger.info(outcome.message)
        # refine scored the transform it returns with the same clouds, distance and tree
        if outcome.accepted:
            fitness, rmse = outcome.fitness_after, outcome.rmse_after
        else:
            fitness, rmse = outcome.fitness_before, outcome.rmse_before
        pairs = outcome.correspondence_set
    else:
        fitness, rmse, pairs = evaluate_registration(src, ref, d, transform, ref_tree=ref_tree)
    corr_indices = np.stack([kd_tree(src).query(src_corr)[1], ref_tree.query(ref_corr)[1]], axis=1) \
        if len(src_corr) else np.zeros((0, 2))
    inliers = correspondence_inliers(ref_corr, src_corr, transform, acceptance_radius)
    ratio = float(inliers.mean()) if len(inliers) else 0.0
    timings["evaluate"] = time.perf_counter() - t0 - timings.get("refine", 0.0)
    return dict(transform=transform, fitness=fitness, inlier_rmse=rmse, correspondence_set=pairs,
                corr_indices=corr_indices.astype(np.int64), inlier_mask=inliers, inlier_ratio=ratio,
                refinement=refinement)


def _unshift(transform: np.ndarray, ref_off: np.ndarray, src_off: np.ndarray) -> np.ndarray:
    """T maps (src - src_off) to (ref - ref_off); return the map from src to ref."""
    out = transform.copy()
    out[:3, 3] = transform[:3, 3] + ref_off - transform[:3, :3] @ src_off
    return out
