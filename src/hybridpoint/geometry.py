"""Rigid-transform and distance operations, the one home for both NumPy and torch.

Every function takes NumPy arrays or torch tensors and answers in kind: NumPy inputs (and lists) are computed in
float64; a tensor keeps its dtype and device, and a transform passed with tensor points follows the points'
(a float64 / CPU ground-truth transform is allowed). Points come first, then the transform. All transforms are
(4, 4) (or batched (..., 4, 4)) and map *src* into the *ref* frame: ``ref ≈ R @ src + t``.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

Array = TypeVar("Array", np.ndarray, torch.Tensor)


def apply_transform(points: Array, transform: Array | np.ndarray) -> Array:
    """``points @ R^T + t``: (..., N, 3) points mapped by a (4, 4) transform, or by (..., 4, 4) transforms
    broadcast against the points' leading dimensions. Returns (..., N, 3).

    With tensor points and one (4, 4) transform the points are flattened to (-1, 3) first, as the reference.
    """
    if isinstance(points, torch.Tensor):
        transform = torch.as_tensor(transform).to(points)
        if transform.ndim == 2:
            flat = points.reshape(-1, 3)
            return (torch.matmul(flat, transform[:3, :3].transpose(-1, -2)) + transform[:3, 3]).reshape(points.shape)
    else:
        points, transform = np.asarray(points, dtype=np.float64), np.asarray(transform, dtype=np.float64)
    rotation = transform[..., :3, :3]
    translation = transform[..., None, :3, 3]
    return points @ rotation.swapaxes(-1, -2) + translation


def inverse_transform(transform: Array) -> Array:
    """Inverse of rigid transform(s) (..., 4, 4): ``[R^T, -R^T t]`` (the last row is kept)."""
    if not isinstance(transform, torch.Tensor):
        transform = np.asarray(transform, dtype=np.float64)
    rotation = transform[..., :3, :3].swapaxes(-1, -2)
    translation = -(rotation @ transform[..., :3, 3:])
    inverse = transform.clone() if isinstance(transform, torch.Tensor) else transform.copy()
    inverse[..., :3, :3] = rotation
    inverse[..., :3, 3:] = translation
    return inverse


def relative_transform(pose_ref: np.ndarray, pose_src: np.ndarray) -> np.ndarray:
    """(4, 4) transform mapping src-frame points into the ref frame, given both sensor-to-world poses (4, 4)."""
    return inverse_transform(pose_ref) @ np.asarray(pose_src, dtype=np.float64)


def make_pose(rotation: Array, translation: Array) -> Array:
    """(4, 4) rigid transform from a (3, 3) rotation and a (3,) translation (float64 for NumPy input; a tensor
    rotation keeps its dtype and device)."""
    if isinstance(rotation, torch.Tensor):
        pose = torch.eye(4, dtype=rotation.dtype, device=rotation.device)
    else:
        pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


def pairwise_sq_distance(x: Array, y: Array, normalized: bool = False) -> Array:
    """Squared distances ``|x|² − 2 x·y + |y|²`` clamped at 0 (the reference's ``pairwise_distance``):
    (..., N, C), (..., M, C) -> (..., N, M).

    ``normalized=True`` assumes unit-norm rows and returns ``2 − 2 x·y``.
    """
    if not isinstance(x, torch.Tensor):
        x, y = np.asarray(x), np.asarray(y)
    xy = x @ y.swapaxes(-1, -2)  # (..., N, M)
    if normalized:
        sq = 2.0 - 2.0 * xy
    else:
        sq = (x**2).sum(-1)[..., :, None] - 2 * xy + (y**2).sum(-1)[..., None, :]
    return sq.clamp(min=0.0) if isinstance(sq, torch.Tensor) else np.maximum(sq, 0)
