"""Synthetic training pairs that look like 3DMatch (indoor RGB-D fragments) and KITTI (street LiDAR scans).

Scenes are analytic primitives ray-cast in closed form (:mod:`.scenes`); :mod:`.indoor` and :mod:`.outdoor`
simulate the sensors and the datasets' conventions; :mod:`.dataset` wraps them as a torch ``Dataset`` and
exports the public on-disk formats; :mod:`.negatives` makes pairs that cannot be registered. Pure NumPy/SciPy,
deterministic by seed. The real data in ``shared/data`` is only used to compare statistics, never for training.
"""

from .dataset import SyntheticPairDataset, export_3dmatch, export_kitti
from .indoor import IndoorConfig, make_indoor_pair
from .negatives import negative_pairs
from .outdoor import OutdoorConfig, make_outdoor_pair
from .scenes import Scene, SceneBuilder, SyntheticPair, overlap_ratio, raycast

__all__ = [
    "IndoorConfig",
    "OutdoorConfig",
    "Scene",
    "SceneBuilder",
    "SyntheticPair",
    "SyntheticPairDataset",
    "export_3dmatch",
    "export_kitti",
    "make_indoor_pair",
    "make_outdoor_pair",
    "negative_pairs",
    "overlap_ratio",
    "raycast",
]
