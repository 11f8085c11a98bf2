"""How the shipped models are trained: presets, synthetic training and held-out pairs (one place for the
training script, the learning curves and the weight installer)."""

from __future__ import annotations

from pathlib import Path

from ..config import Config, get_config
from ..data.datasets import SyntheticDataset
from ..data.synthetic import OutdoorConfig, SyntheticPairDataset

PRESETS = {"indoor": "indoor-small", "outdoor": "outdoor-small"}
NUM_TRAIN_PAIRS = {"indoor": 320, "outdoor": 600}
TRAIN_SEED, HELD_OUT_SEED = 1000, 9000
TRAIN_OVERLAP, HELD_OUT_OVERLAP = (0.25, 1.0), (0.3, 1.0)  # indoor only; outdoor pairs are set by distance
OUTDOOR_PAIR_DISTANCE = (2.0, 12.0)  # metres: KITTI's benchmark pairs are >= 10 m, the real scans here 1-6 m


def generator_config(kind: str) -> OutdoorConfig | None:
    return OutdoorConfig(pair_distance=OUTDOOR_PAIR_DISTANCE) if kind == "outdoor" else None


def _cache(root: Path, kind: str, split: str) -> Path:
    tag = "" if kind == "indoor" else f"_{OUTDOOR_PAIR_DISTANCE[0]:g}-{OUTDOOR_PAIR_DISTANCE[1]:g}m"
    return Path(root) / f"{kind}{tag}_{split}"


def training_sets(kind: str, cache_root: str | Path, num_pairs: int | None = None,
                  config: Config | None = None) -> tuple[SyntheticDataset, SyntheticDataset]:
    """(train with augmentation, validation) synthetic datasets of the shipped model ``kind``."""
    cfg = config or get_config(PRESETS[kind])
    n = num_pairs or NUM_TRAIN_PAIRS[kind]
    train = SyntheticDataset(kind, n, seed=TRAIN_SEED, overlap_range=TRAIN_OVERLAP,
                             cache_dir=_cache(cache_root, kind, "train"), config=cfg, augment=True,
                             generator=generator_config(kind))
    val = SyntheticDataset(kind, max(8, n // 50), seed=HELD_OUT_SEED, overlap_range=HELD_OUT_OVERLAP,
                           cache_dir=_cache(cache_root, kind, "val"), config=cfg, generator=generator_config(kind))
    return train, val


def held_out_pairs(kind: str, num_pairs: int, cache_root: str | Path = "runs/cache") -> SyntheticPairDataset:
    """Held-out synthetic pairs (never trained on): items ``ref_points``, ``src_points``, ``transform``."""
    return SyntheticPairDataset(kind, num_pairs, seed=HELD_OUT_SEED, overlap_range=HELD_OUT_OVERLAP,
                                cache_dir=_cache(cache_root, kind, "val"), config=generator_config(kind))
