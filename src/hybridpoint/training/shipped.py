"""How the shipped models are trained: presets, synthetic training and held-out pairs (one place for the
training scripts, the learning curves and the weight installer)."""

from __future__ import annotations

from pathlib import Path

from ..config import Config, get_config
from ..data.datasets import SyntheticDataset
from ..data.synthetic import OutdoorConfig, SyntheticPairDataset

PRESETS = {"indoor": "indoor-small", "outdoor": "outdoor-small"}
NUM_TRAIN_PAIRS = {"indoor": 500, "outdoor": 600}
TRAIN_SEED, HELD_OUT_SEED = 1000, 9000
TRAIN_OVERLAP, HELD_OUT_OVERLAP = (0.25, 1.0), (0.3, 1.0)  # indoor only; outdoor pairs are set by distance
OUTDOOR_PAIR_DISTANCE = (2.0, 12.0)  # metres: KITTI's benchmark pairs are >= 10 m, the real scans here 1-6 m


Distance = tuple[float, float] | None


def generator_config(kind: str, pair_distance: Distance = OUTDOOR_PAIR_DISTANCE) -> OutdoorConfig | None:
    """The scene generator's config: outdoor pairs ``pair_distance`` metres apart (None: its default 10-12 m)."""
    if kind != "outdoor" or pair_distance is None:
        return None
    return OutdoorConfig(pair_distance=(float(pair_distance[0]), float(pair_distance[1])))


def _cache(root: str | Path, kind: str, split: str, pair_distance: Distance) -> Path:
    tag = "" if generator_config(kind, pair_distance) is None else f"_{pair_distance[0]:g}-{pair_distance[1]:g}m"
    return Path(root) / f"{kind}{tag}_{split}"


def training_sets(kind: str, cache_root: str | Path, num_pairs: int | None = None, config: Config | None = None,
                  pair_distance: Distance = OUTDOOR_PAIR_DISTANCE) -> tuple[SyntheticDataset, SyntheticDataset]:
    """(train with augmentation, validation) synthetic datasets of the shipped model ``kind`` (or, with other
    ``config`` / ``num_pairs`` / ``pair_distance``, of any model trained on synthetic pairs)."""
    cfg = config or get_config(PRESETS[kind])
    n = num_pairs or NUM_TRAIN_PAIRS[kind]
    generator = generator_config(kind, pair_distance)
    train = SyntheticDataset(kind, n, seed=TRAIN_SEED, overlap_range=TRAIN_OVERLAP,
                             cache_dir=_cache(cache_root, kind, "train", pair_distance), config=cfg, augment=True,
                             generator=generator)
    val = SyntheticDataset(kind, max(8, n // 50), seed=HELD_OUT_SEED, overlap_range=HELD_OUT_OVERLAP,
                           cache_dir=_cache(cache_root, kind, "val", pair_distance), config=cfg, generator=generator)
    return train, val


def held_out_pairs(kind: str, num_pairs: int, cache_root: str | Path = "runs/cache") -> SyntheticPairDataset:
    """Held-out synthetic pairs (never trained on): items ``ref_points``, ``src_points``, ``transform``."""
    return SyntheticPairDataset(kind, num_pairs, seed=HELD_OUT_SEED, overlap_range=HELD_OUT_OVERLAP,
                                cache_dir=_cache(cache_root, kind, "val", OUTDOOR_PAIR_DISTANCE),
                                config=generator_config(kind))
