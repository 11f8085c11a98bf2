"""The geometry ops: NumPy and torch give the same answers, points first, then the transform."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hybridpoint.geometry import (
    apply_transform,
    inverse_transform,
    make_pose,
    pairwise_sq_distance,
    relative_transform,
)


def _pose(seed: int) -> np.ndarray:
    return make_pose(Rotation.random(random_state=seed).as_matrix(), np.random.default_rng(seed).normal(size=3))


@pytest.mark.parametrize("lib", ["numpy", "torch"])
def test_apply_and_inverse_transform(lib):
    rng = np.random.default_rng(0)
    T = np.tile(np.eye(4), (2, 1, 1))
    T[:, :3, :3] = Rotation.random(2, random_state=1).as_matrix()
    T[:, :3, 3] = rng.normal(size=(2, 3))
    points = rng.normal(size=(2, 7, 3))
    expected = np.einsum("bij,bnj->bni", T[:, :3, :3], points) + T[:, None, :3, 3]
    if lib == "torch":
        T, points = torch.from_numpy(T), torch.from_numpy(points)
    moved = apply_transform(points, T)
    np.testing.assert_allclose(np.asarray(moved), expected, atol=1e-12)
    back = apply_transform(moved, inverse_transform(T))
    np.testing.assert_allclose(np.asarray(back), np.asarray(points), atol=1e-12)
    np.testing.assert_allclose(np.asarray(inverse_transform(T) @ T), np.tile(np.eye(4), (2, 1, 1)), atol=1e-12)
    # one (4, 4) transform broadcasts over a batch of point sets
    broadcast, single = apply_transform(points, T[0])[1], apply_transform(points[1], T[0])
    np.testing.assert_allclose(np.asarray(broadcast), np.asarray(single))


def test_numpy_inputs_are_float64_and_lists_work():
    out = apply_transform(np.ones((2, 3), dtype=np.float32), np.eye(4, dtype=np.float32).tolist())
    assert out.dtype == np.float64
    assert inverse_transform(np.eye(4, dtype=np.float32)).dtype == np.float64


def test_tensor_points_take_a_float64_transform_in_their_dtype():
    T = _pose(3)
    points = torch.randn(5, 4, 3, generator=torch.Generator().manual_seed(0))
    moved = apply_transform(points, torch.from_numpy(T))
    assert moved.dtype == torch.float32 and moved.shape == (5, 4, 3)
    np.testing.assert_allclose(moved.numpy(), apply_transform(points.numpy(), T), atol=1e-5)


def test_relative_transform_maps_src_frame_into_ref_frame():
    pose_ref, pose_src = _pose(1), _pose(2)
    points = np.random.default_rng(0).normal(size=(6, 3))
    world = apply_transform(points, pose_src)
    np.testing.assert_allclose(apply_transform(points, relative_transform(pose_ref, pose_src)),
                               apply_transform(world, inverse_transform(pose_ref)), atol=1e-12)


def test_make_pose_keeps_tensor_dtype():
    pose = make_pose(torch.eye(3, dtype=torch.float32), torch.tensor([1.0, 2.0, 3.0]))
    assert pose.dtype == torch.float32
    np.testing.assert_array_equal(pose.numpy()[:3, 3], [1, 2, 3])


def test_pairwise_sq_distance_formula() -> None:
    x, y = torch.tensor([[0.0, 0, 0], [1, 2, 2]]), torch.tensor([[1.0, 0, 0], [1, 2, 2]])
    np.testing.assert_allclose(pairwise_sq_distance(x, y).numpy(), [[1, 9], [8, 0]], atol=1e-6)
    u = torch.nn.functional.normalize(torch.randn(4, 8, generator=torch.Generator().manual_seed(0)), dim=1)
    np.testing.assert_allclose(pairwise_sq_distance(u, u, normalized=True).diag().numpy(), 0, atol=1e-6)


def test_pairwise_sq_distance_numpy_matches_torch() -> None:
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(2, 9, 3)).astype(np.float32), rng.normal(size=(2, 5, 3)).astype(np.float32)
    got = pairwise_sq_distance(x, y)
    assert got.shape == (2, 9, 5) and got.dtype == np.float32 and (got >= 0).all()
    want = pairwise_sq_distance(torch.from_numpy(x), torch.from_numpy(y)).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
