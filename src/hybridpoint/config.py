"""Typed configuration: one dataclass per stage, presets for datasets and the paper's ablations.

Every constant is the published reference's (see ``docs/ARCHITECTURE.md``). A dataset or an ablation is a
preset, never a copy of code::

    cfg = get_config("3dmatch")                 # HybridPoint, official 3DMatch model
    cfg = get_config("3dmatch-superpoint")      # Table 2, row 1 (GeoTransformer nodes)
    cfg = get_config("kitti", coarse={"spectral": "both"})   # override any field
    cfg = get_config("3dmatch", pyramid={"init_voxel_size": 0.05})   # radii and sigmas follow (below)

Lengths of the model and its losses (neighbour, ISS, NMS and non-salient radii, KPConv sigma, the embedding's
``sigma_d``, the spectral-matching, LGR and ground-truth radii; fields marked ``_length``) are multiples of
``pyramid.init_voxel_size`` by construction: :meth:`Config.replace`, :func:`get_config` overrides and
:meth:`Config.from_dict` rescale every one of them that is not given in the same call when the voxel size
changes, so overriding the voxel size alone keeps the model coherent. Evaluation thresholds and augmentation
magnitudes are a benchmark's protocol and stay in metres. (Assigning ``cfg.pyramid.init_voxel_size`` directly
rescales nothing.)
"""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from .errors import ConfigError

def _length(default: float) -> Any:
    """A field in metres that scales with ``pyramid.init_voxel_size`` (see the module docstring)."""
    return field(default=default, metadata={"scales_with_voxel": True})


NodeMode = Literal["hybrid", "superpoint", "salient", "nonsalient"]
SpectralBranches = Literal["none", "salient", "nonsalient", "both"]


@dataclass
class PyramidConfig:
    """Grid pyramid and radius neighbours (ARCHITECTURE.md §1)."""

    num_stages: int = 4
    init_voxel_size: float = 0.025  # level-0 grid; level i uses init_voxel_size * 2**i
    init_radius: float = _length(0.0625)  # neighbour radius of level 0 (2.5 voxels); doubles per level
    neighbor_limits: list[int] | None = field(default_factory=lambda: [38, 36, 36, 38])

    def voxel_size(self, level: int) -> float:
        return self.init_voxel_size * 2**level

    def radius(self, level: int) -> float:
        return self.init_radius * 2**level


@dataclass
class SamplerConfig:
    """Hybrid point sampler (paper §2.2, ARCHITECTURE.md §2). ISS runs on level ``num_stages - 2``."""

    node_mode: NodeMode = "hybrid"
    iss_radius: float = _length(0.15)
    nms_radius: float = _length(0.15)
    gamma21: float = 0.6
    gamma32: float = 0.6
    max_num: int = 5000
    sigma_nonsalient: float = _length(0.15)


@dataclass
class BackboneConfig:
    """KPConv-FPN (ARCHITECTURE.md §3)."""

    kernel_size: int = 15
    init_sigma: float = _length(0.05)  # KPConv influence radius of level 0, doubling per level
    group_norm: int = 32
    input_dim: int = 1
    init_dim: int = 64
    output_dim: int = 256
    # Not in the paper: each KPConv sees its neighbours relative to the query's normal (signed towards its cloud's
    # centroid), as distance from the normal line and height along it, so the features do not depend on the
    # clouds' orientation (model/kpconv.py: query_normals).
    local_frames: bool = False
    # Not in the paper: three more input channels, each point's linearity, planarity and scattering over its
    # level-0 neighbours (model/kpconv.py: local_shape); rotation-invariant like local_frames.
    shape_features: bool = False


@dataclass
class TransformerConfig:
    """Geometric transformer (ARCHITECTURE.md §3)."""

    input_dim: int = 1024
    hidden_dim: int = 256
    output_dim: int = 256
    num_heads: int = 4
    blocks: list[str] = field(default_factory=lambda: ["self", "cross"] * 3)
    sigma_d: float = _length(0.2)
    sigma_a: float = 15.0
    angle_k: int = 3
    reduction_a: Literal["max", "mean"] = "max"


@dataclass
class CoarseMatchingConfig:
    """Superpoint / dual-classes patch matching (ARCHITECTURE.md §4)."""

    num_targets: int = 128  # training: sampled GT node pairs
    overlap_threshold: float = 0.1
    num_correspondences: int = 512
    dual_normalization: bool = True
    dual_matching: bool = True  # False: one top-k over all nodes (GeoTransformer)
    spectral: SpectralBranches = "nonsalient"  # branches filtered by spectral matching
    sm_inlier_threshold: float = _length(0.1)
    sm_num_iterations: int = 10
    sm_top_ratio: float = 0.1
    sm_scale_aware: bool = False  # option: threshold = 0.5 * last-level voxel instead of 0.1 m


@dataclass
class FineMatchingConfig:
    """Point matching and LGR (ARCHITECTURE.md §5-6)."""

    num_points_in_patch: int = 64
    num_sinkhorn_iterations: int = 100
    topk: int = 3
    acceptance_radius: float = _length(0.1)
    mutual: bool = True
    confidence_threshold: float = 0.05
    use_dustbin: bool = False
    use_global_score: bool = False
    correspondence_threshold: int = 3
    correspondence_limit: int | None = None
    num_refinement_steps: int = 5
    separate_cost_matrices: bool = False  # the paper's M^sap / M^nsap (not in the reference code)


@dataclass
class LossConfig:
    """Overlap-aware circle loss and point-matching loss (ARCHITECTURE.md §7)."""

    ground_truth_matching_radius: float = _length(0.05)
    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    log_scale: float = 24.0
    positive_overlap: float = 0.1
    positive_radius: float = _length(0.05)
    weight_coarse_loss: float = 1.0
    weight_fine_loss: float = 1.0


@dataclass
class TrainConfig:
    """Optimiser, schedule and augmentation (ARCHITECTURE.md §7)."""

    learning_rate: float = 1e-4
    weight_decay: float = 1e-6
    lr_decay: float = 0.95
    lr_decay_steps: int = 1  # epochs between decays
    max_epoch: int = 40
    batch_size: int = 1
    accumulation_steps: int = 1
    augmentation_rotation: float = 1.0  # full random Euler rotation of one cloud
    # Axis-angle rotation instead of Euler angles (when set): a uniform random axis ("any") or the up axis plus a
    # tilt of up to ``augmentation_tilt`` degrees ("z"), angle uniform in [0, max]; the max grows linearly from
    # ``augmentation_angle_start`` over ``augmentation_angle_epochs`` epochs (a curriculum), then stays.
    augmentation_max_angle: float | None = None
    augmentation_angle_start: float | None = None
    augmentation_angle_epochs: int = 0
    augmentation_axis: str = "any"
    augmentation_tilt: float = 0.0
    augmentation_noise: float = 0.005  # uniform noise of +-noise/2
    augmentation_min_scale: float = 1.0
    augmentation_max_scale: float = 1.0
    augmentation_shift: float = 0.0
    point_limit: int | None = 30000
    seed: int = 7351


@dataclass
class EvalConfig:
    """Metric thresholds (ARCHITECTURE.md §8)."""

    acceptance_overlap: float = 0.0
    acceptance_radius: float = 0.1  # IR threshold
    inlier_ratio_threshold: float = 0.05  # FMR threshold
    rmse_threshold: float = 0.2
    rre_threshold: float = 15.0
    rte_threshold: float = 0.3
    num_correspondences: int | None = None  # "use N correspondences"; the paper uses 1000


@dataclass
class Config:
    """The whole model and pipeline. ``variant`` decides only the unused ``in_project`` layer."""

    name: str = "3dmatch"
    variant: Literal["hybridpoint", "geotransformer"] = "hybridpoint"
    pyramid: PyramidConfig = field(default_factory=PyramidConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    coarse: CoarseMatchingConfig = field(default_factory=CoarseMatchingConfig)
    fine: FineMatchingConfig = field(default_factory=FineMatchingConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    @property
    def iss_level(self) -> int:
        return self.pyramid.num_stages - 2

    @property
    def has_in_project(self) -> bool:
        return self.variant == "hybridpoint"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Config":
        """A config from (part of) ``to_dict()``'s output; missing fields take the defaults, lengths among them
        scaled to the given voxel size."""
        return cls().replace(**data)

    def replace(self, **overrides: Any) -> "Config":
        """A copy with nested overrides, e.g. ``cfg.replace(coarse={"spectral": "none"})``; a new
        ``pyramid.init_voxel_size`` rescales the lengths not overridden alongside it."""
        cfg = _merge(copy.deepcopy(self), overrides)
        _rescale_lengths(cfg, cfg.pyramid.init_voxel_size / self.pyramid.init_voxel_size, overrides)
        return cfg

    def length_fields(self) -> dict[str, float]:
        """``{"section.field": metres}`` of every length that scales with the voxel size."""
        return {f"{section.name}.{f.name}": getattr(getattr(self, section.name), f.name)
                for section in dataclasses.fields(self) if dataclasses.is_dataclass(getattr(self, section.name))
                for f in dataclasses.fields(getattr(self, section.name)) if f.metadata.get("scales_with_voxel")}


def _merge(obj: Any, overrides: dict[str, Any]) -> Any:
    if not isinstance(overrides, dict):
        raise ConfigError(f"config overrides for {type(obj).__name__} must be a mapping")
    names = {f.name: f for f in dataclasses.fields(obj)}
    for key, value in overrides.items():
        if key not in names:
            raise ConfigError(f"unknown config field '{key}' in {type(obj).__name__}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            _merge(current, value)
        else:
            setattr(obj, key, list(value) if isinstance(value, tuple) else value)
    return obj


def _rescale_lengths(cfg: Config, factor: float, overrides: dict[str, Any]) -> None:
    """Multiply every length field of ``cfg`` that ``overrides`` does not set by ``factor``."""
    if factor == 1.0:
        return
    for key in cfg.length_fields():
        section, name = key.split(".")
        given = overrides.get(section)
        if not (isinstance(given, dict) and name in given):
            sub = getattr(cfg, section)
            setattr(sub, name, getattr(sub, name) * factor)


# ----------------------------------------------------------------------------------------------- presets


def _3dmatch() -> Config:
    return Config(name="3dmatch")


def _kitti() -> Config:
    return Config(
        name="kitti",
        pyramid=PyramidConfig(num_stages=5, init_voxel_size=0.3, init_radius=1.275, neighbor_limits=None),
        sampler=SamplerConfig(iss_radius=3.0, nms_radius=3.0, sigma_nonsalient=3.0),
        backbone=BackboneConfig(init_sigma=0.6, init_dim=64, output_dim=256),
        transformer=TransformerConfig(input_dim=2048, hidden_dim=128, output_dim=256, sigma_d=4.8),
        fine=FineMatchingConfig(num_points_in_patch=128, topk=2, acceptance_radius=0.6),
        loss=LossConfig(ground_truth_matching_radius=0.6, log_scale=40.0, positive_radius=0.6),
        train=TrainConfig(
            lr_decay_steps=4,
            max_epoch=160,
            augmentation_rotation=0.0,
            augmentation_noise=0.01,
            augmentation_min_scale=0.8,
            augmentation_max_scale=1.2,
            augmentation_shift=2.0,
            point_limit=None,
        ),
        eval=EvalConfig(acceptance_radius=1.0, rmse_threshold=0.2, rre_threshold=5.0, rte_threshold=2.0),
    )


def _geotransformer(base: Config, name: str) -> Config:
    return base.replace(
        name=name,
        variant="geotransformer",
        sampler={"node_mode": "superpoint"},
        coarse={"num_correspondences": 256, "dual_matching": False, "spectral": "none"},
    )


def _ablation(base: Config, name: str, **overrides: Any) -> Config:
    return base.replace(name=name, **overrides)


def _presets() -> dict[str, Config]:
    presets: dict[str, Config] = {}
    for dataset, make in (("3dmatch", _3dmatch), ("kitti", _kitti)):
        base = make()
        presets[dataset] = base
        presets[f"geotransformer-{dataset}"] = _geotransformer(base, f"geotransformer-{dataset}")
        # Table 2: node choice (Sup / NSap / Sap / hybrid) with and without dual matching.
        for mode in ("superpoint", "nonsalient", "salient"):
            presets[f"{dataset}-{mode}"] = _ablation(
                base, f"{dataset}-{mode}", sampler={"node_mode": mode},
                coarse={"dual_matching": False, "spectral": "none"},
            )
        presets[f"{dataset}-hybrid-nodm"] = _ablation(
            base, f"{dataset}-hybrid-nodm", coarse={"dual_matching": False, "spectral": "none"}
        )
        # Table 3: which branch spectral matching filters.
        for branches in ("none", "salient", "both"):
            presets[f"{dataset}-sm-{branches}"] = _ablation(
                base, f"{dataset}-sm-{branches}", coarse={"spectral": branches}
            )
    # The shipped models: the 3DMatch / KITTI architectures at a quarter of the widths, trainable on a CPU.
    # The reference's learning rate (1e-4); 5e-4 and 1e-3 stall at a coarse loss of 1.0 (features collapse).
    presets["indoor-small"] = presets["3dmatch"].replace(
        name="indoor-small",
        backbone={"init_dim": 16, "output_dim": 64, "group_norm": 8},
        transformer={"input_dim": 256, "hidden_dim": 64, "output_dim": 64},
        # From scratch, the reference's full random rotation (or Euler angles in [0, 90°)) kept the coarse loss
        # flat at 1.0 for hundreds of CPU steps. So the model is first trained without extra rotation (the
        # synthetic pairs' own 5-60° remain), then warm-started with one cloud turned about a random axis by up
        # to 90°: enough for the rotation search's cube grid (every rotation within 62° of one of its 24).
        train={"augmentation_rotation": 0.0, "augmentation_max_angle": 90.0},
    )
    presets["outdoor-small"] = presets["kitti"].replace(
        name="outdoor-small",
        backbone={"init_dim": 16, "output_dim": 64, "group_norm": 8},
        transformer={"input_dim": 512, "hidden_dim": 32, "output_dim": 64},
        coarse={"num_targets": 64},
        fine={"num_points_in_patch": 64},
        # Warm-started from the run without extra rotation: one cloud turned about the up axis by any yaw (uniform
        # in ±180°) and tilted by up to 3° (a LiDAR's mounting, the road's slope).
        train={"augmentation_max_angle": 180.0, "augmentation_axis": "z", "augmentation_tilt": 3.0},
    )
    # The stages around them: the first, from scratch, without extra rotation (the pairs' own remains), and the
    # indoor model's continuation with one cloud turned about a random axis by up to 180° (the reference's range).
    no_turn = {"augmentation_rotation": 0.0, "augmentation_max_angle": None, "augmentation_axis": "any",
               "augmentation_tilt": 0.0}
    for kind in ("indoor", "outdoor"):
        presets[f"{kind}-small-stage1"] = presets[f"{kind}-small"].replace(name=f"{kind}-small-stage1", train=no_turn)
    presets["indoor-small-180"] = presets["indoor-small"].replace(name="indoor-small-180",
                                                                  train={"augmentation_max_angle": 180.0})
    # A rotation-invariant backbone (``backbone.local_frames``), trained with the reference's full random rotation.
    presets["indoor-small-lrf"] = presets["indoor-small"].replace(
        name="indoor-small-lrf", backbone={"local_frames": True},
        train={"augmentation_rotation": 1.0, "augmentation_max_angle": None})
    presets["indoor-small-lrf-shape"] = presets["indoor-small-lrf"].replace(
        name="indoor-small-lrf-shape", backbone={"shape_features": True})
    return presets


PRESETS: dict[str, Config] = _presets()


def preset_names() -> list[str]:
    return list(PRESETS)


def get_config(name: str | Path | Config = "3dmatch", **overrides: Any) -> Config:
    """A fresh config from a preset name, a reference-style or our own ``config.json`` path, or a Config."""
    if isinstance(name, Config):
        cfg = copy.deepcopy(name)
    elif isinstance(name, Path) or str(name).endswith(".json"):
        cfg = load_config_file(Path(name))
    else:
        key = str(name).lower()
        if key not in PRESETS:
            raise ConfigError(f"unknown preset '{name}' (choose from: {', '.join(PRESETS)})")
        cfg = copy.deepcopy(PRESETS[key])
    return cfg.replace(**overrides) if overrides else cfg


def load_config_file(path: Path) -> Config:
    """Read our own config JSON (``Config.to_json``) or a reference-style ``config.json`` (parity cases)."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: not a readable JSON config ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config must be a JSON object")
    if "geotransformer" in data and "backbone" in data:
        return from_reference_config(data)
    return Config.from_dict(data)


def from_reference_config(ref: dict[str, Any]) -> Config:
    """Translate the reference's ``config.json`` (as stored in ``shared/parity/*/``) into a Config."""
    try:
        bb, gt, cm, fm, md = (ref[k] for k in ("backbone", "geotransformer", "coarse_matching", "fine_matching", "model"))
        is_hybrid = str(ref.get("variant", "HybridPoint")).lower() == "hybridpoint"
        kitti = bb["num_stages"] == 5
        base = _kitti() if kitti else _3dmatch()
        cfg = base.replace(
            name=str(ref.get("case", "reference")),
            variant="hybridpoint" if is_hybrid else "geotransformer",
            pyramid={
                "num_stages": bb["num_stages"],
                "init_voxel_size": bb["init_voxel_size"],
                "init_radius": bb["init_radius"],
                "neighbor_limits": ref.get("neighbor_limits"),
            },
            backbone={
                "kernel_size": bb["kernel_size"],
                "init_sigma": bb["init_sigma"],
                "group_norm": bb["group_norm"],
                "input_dim": bb["input_dim"],
                "init_dim": bb["init_dim"],
                "output_dim": bb["output_dim"],
            },
            transformer={
                k: gt[k]
                for k in ("input_dim", "hidden_dim", "output_dim", "num_heads", "blocks", "sigma_d", "sigma_a",
                          "angle_k", "reduction_a")
            },
            coarse={
                "num_targets": cm["num_targets"],
                "overlap_threshold": cm["overlap_threshold"],
                "num_correspondences": cm["num_correspondences"],
                "dual_normalization": cm["dual_normalization"],
                "dual_matching": is_hybrid,
                "spectral": "nonsalient" if is_hybrid else "none",
            },
            fine={
                **{k: fm[k] for k in ("topk", "acceptance_radius", "mutual", "confidence_threshold", "use_dustbin",
                                      "use_global_score", "correspondence_threshold", "correspondence_limit",
                                      "num_refinement_steps")},
                "num_points_in_patch": md["num_points_in_patch"],
                "num_sinkhorn_iterations": md["num_sinkhorn_iterations"],
            },
        )
        if is_hybrid and "hybrid_sampler" in ref and ref["hybrid_sampler"]:
            hs = ref["hybrid_sampler"]
            cfg.sampler.iss_radius = hs["iss_radius"]
            cfg.sampler.nms_radius = hs["nms_radius"]
            cfg.sampler.gamma21 = hs["gamma21"]
            cfg.sampler.gamma32 = hs["gamma32"]
            cfg.sampler.max_num = hs["max_num"]
            cfg.sampler.sigma_nonsalient = hs["sigma_nonsalient"]
        if not is_hybrid:
            cfg.sampler.node_mode = "superpoint"
        if "spectral_matching" in ref:
            sm = ref["spectral_matching"]
            cfg.coarse.sm_inlier_threshold = sm["inlier_threshold"]
            cfg.coarse.sm_num_iterations = sm["num_power_iterations"]
            cfg.coarse.sm_top_ratio = sm["top_ratio"]
        cl = ref.get("coarse_loss", {})
        fl = ref.get("fine_loss", {})
        lw = ref.get("loss", {})
        cfg.loss = LossConfig(
            ground_truth_matching_radius=md["ground_truth_matching_radius"],
            positive_margin=cl.get("positive_margin", 0.1),
            negative_margin=cl.get("negative_margin", 1.4),
            positive_optimal=cl.get("positive_optimal", 0.1),
            negative_optimal=cl.get("negative_optimal", 1.4),
            log_scale=cl.get("log_scale", 24),
            positive_overlap=cl.get("positive_overlap", 0.1),
            positive_radius=fl.get("positive_radius", md["ground_truth_matching_radius"]),
            weight_coarse_loss=lw.get("weight_coarse_loss", 1.0),
            weight_fine_loss=lw.get("weight_fine_loss", 1.0),
        )
        ev = ref.get("eval", {})
        for key, value in ev.items():
            if hasattr(cfg.eval, key):
                setattr(cfg.eval, key, value)
    except (KeyError, TypeError) as exc:
        raise ConfigError(f"reference config is missing or has a malformed field: {exc}") from None
    return cfg
