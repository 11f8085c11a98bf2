"""Training augmentation of a pair (GeoTransformer's, ARCHITECTURE.md §7) and the axis-angle rotation curriculum.

Every function draws from the generator it is given; :func:`sample_rng` makes that generator a function of
``(seed, epoch, index)`` only, so a sample never depends on DataLoader worker scheduling.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..config import TrainConfig
from ..geometry import make_pose

__all__ = ["sample_rng", "random_rotation", "random_subset", "max_rotation_angle", "axis_angle_rotation",
           "augment_rigid", "augment_kitti"]


def sample_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The augmentation generator of one sample: a function of ``(seed, epoch, index)`` only."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(epoch), int(index)])


def random_rotation(rng: np.random.Generator, rotation_factor: float = 1.0) -> np.ndarray:
    """GeoTransformer's ``random_sample_rotation``: ZYX Euler angles uniform in [0, 2π / factor). (3, 3)."""
    euler = rng.random(3) * 2 * np.pi / rotation_factor
    return Rotation.from_euler("zyx", euler).as_matrix()


def random_subset(points: np.ndarray, limit: int | None, rng: np.random.Generator) -> np.ndarray:
    """At most ``limit`` points chosen uniformly without replacement (order random, as the reference)."""
    if limit is None or len(points) <= limit:
        return points
    return points[rng.permutation(len(points))[:limit]]


def max_rotation_angle(cfg: TrainConfig, epoch: int) -> float:
    """The largest augmentation angle (degrees) of ``epoch`` under the axis-angle curriculum."""
    final = float(cfg.augmentation_max_angle)
    if cfg.augmentation_angle_start is None or cfg.augmentation_angle_epochs <= 0:
        return final
    start = float(cfg.augmentation_angle_start)
    return min(final, start + (final - start) * epoch / cfg.augmentation_angle_epochs)


def axis_angle_rotation(rng: np.random.Generator, cfg: TrainConfig, epoch: int) -> np.ndarray:
    """A rotation about a random axis (or the up axis, tilted) by an angle uniform in [0, max]. (3, 3)."""
    angle = np.deg2rad(rng.random() * max_rotation_angle(cfg, epoch))
    if cfg.augmentation_axis == "z":
        tilt = np.deg2rad(cfg.augmentation_tilt) * rng.random()
        tilt_axis = np.array([np.cos(a := rng.random() * 2 * np.pi), np.sin(a), 0.0])
        yaw = angle * (1.0 if rng.random() < 0.5 else -1.0)
        return (Rotation.from_rotvec(tilt * tilt_axis) * Rotation.from_rotvec([0.0, 0.0, yaw])).as_matrix()
    axis = rng.normal(size=3)
    return Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()


def _rotate_one_cloud(ref: np.ndarray, src: np.ndarray, R: np.ndarray, t: np.ndarray, rng: np.random.Generator,
                      cfg: TrainConfig, epoch: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rotate ref or src (probability 0.5 each) by a random rotation and keep ``ref = R @ src + t`` true."""
    if cfg.augmentation_rotation > 0 or cfg.augmentation_max_angle is not None:
        if cfg.augmentation_max_angle is not None:
            aug = axis_angle_rotation(rng, cfg, epoch)
        else:
            aug = random_rotation(rng, cfg.augmentation_rotation)
        if rng.random() > 0.5:
            ref = ref @ aug.T
            R, t = aug @ R, aug @ t
        else:
            src = src @ aug.T
            R = R @ aug.T
    return ref, src, R, t


def augment_rigid(ref: np.ndarray, src: np.ndarray, transform: np.ndarray, rng: np.random.Generator,
                  cfg: TrainConfig, epoch: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GeoTransformer 3DMatch ``_augment_point_cloud``: rotate ONE cloud (ref or src, probability 0.5 each) by
    a random Euler rotation, then add uniform noise ``(rand - 0.5) * augmentation_noise`` to both.

    Args: ref (N, 3), src (M, 3) float64; transform (4, 4) src → ref. Returns the three updated (float64).
    """
    R, t = transform[:3, :3], transform[:3, 3]
    ref, src, R, t = _rotate_one_cloud(ref, src, R, t, rng, cfg, epoch)
    ref = ref + (rng.random(ref.shape) - 0.5) * cfg.augmentation_noise
    src = src + (rng.random(src.shape) - 0.5) * cfg.augmentation_noise
    return ref, src, make_pose(R, t)


def augment_kitti(ref: np.ndarray, src: np.ndarray, transform: np.ndarray, rng: np.random.Generator,
                  cfg: TrainConfig, epoch: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GeoTransformer KITTI ``_augment_point_cloud``: noise, optional one-cloud rotation, a common random scale
    in ``[min_scale, max_scale]`` and an independent uniform shift of ±``augmentation_shift`` per cloud.

    Args: ref (N, 3), src (M, 3) float64; transform (4, 4) src → ref. Returns the three updated (float64).
    """
    R, t = transform[:3, :3], transform[:3, 3]
    ref = ref + (rng.random(ref.shape) - 0.5) * cfg.augmentation_noise
    src = src + (rng.random(src.shape) - 0.5) * cfg.augmentation_noise
    ref, src, R, t = _rotate_one_cloud(ref, src, R, t, rng, cfg, epoch)
    scale = cfg.augmentation_min_scale + (cfg.augmentation_max_scale - cfg.augmentation_min_scale) * rng.random()
    ref, src, t = ref * scale, src * scale, t * scale
    ref_shift = rng.uniform(-cfg.augmentation_shift, cfg.augmentation_shift, 3)
    src_shift = rng.uniform(-cfg.augmentation_shift, cfg.augmentation_shift, 3)
    ref, src = ref + ref_shift, src + src_shift
    t = t - R @ src_shift + ref_shift
    return ref, src, make_pose(R, t)
