"""Rotation search: hypothesis sets, rotating a model batch, composing an estimate back."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hybridpoint.errors import ConfigError
from hybridpoint.registration import rotation_search as rs
from tests.helpers import random_transform, room_cloud


def _is_rotation(R: np.ndarray) -> bool:
    return np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)


def test_so3_hypotheses_cover_every_rotation_within_63_degrees():
    room = room_cloud(0)[::10]
    hyps = rs.so3_hypotheses(room, room)
    assert all(_is_rotation(R) for R in hyps) and len(hyps) == 4 + 23
    grid = Rotation.from_matrix(np.stack([np.eye(3), *hyps[4:]]))
    probe = Rotation.random(3000, random_state=0)
    nearest = np.min([(probe * g.inv()).magnitude() for g in grid], axis=0)
    assert np.degrees(nearest.max()) < 63.0


def test_principal_axes_hypotheses_contain_the_true_rotation():
    src = room_cloud(0)[::5]
    R = Rotation.from_rotvec([0.3, 2.0, -1.0]).as_matrix()
    ref = src @ R.T
    errors = [np.degrees(Rotation.from_matrix(H @ R.T).magnitude()) for H in rs.principal_axes_rotations(ref, src)]
    assert min(errors) < 1.0


def test_yaw_hypotheses():
    hyps = rs.yaw_hypotheses(45.0)
    assert len(hyps) == 7 and all(_is_rotation(R) and np.allclose(R[2], [0, 0, 1]) for R in hyps)
    assert np.isclose(np.degrees(Rotation.from_matrix(hyps[0]).magnitude()), 180.0)  # farthest first


def test_rotate_source_moves_only_the_source():
    ref, src = torch.rand(5, 3), torch.rand(4, 3)
    batch = {"points": [torch.cat([ref, src])], "lengths": [torch.tensor([5, 4])], "neighbors": ["shared"]}
    R = Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()
    c = np.array([0.5, 0.5, 0.0])
    out = rs.rotate_source(batch, R, c)
    assert torch.equal(out["points"][0][:5], ref) and out["neighbors"] is batch["neighbors"]
    expected = (src.double().numpy() - c) @ R.T + c
    np.testing.assert_allclose(out["points"][0][5:].numpy(), expected, atol=1e-6)


def test_rotation_about_and_composition():
    R, c = random_transform(2, 100.0)[:3, :3], np.array([1.0, -2.0, 0.5])
    M = rs.rotation_about(R, c)
    np.testing.assert_allclose(M[:3, :3] @ c + M[:3, 3], c)  # the centre stays
    T_true = random_transform(5, 30.0)
    # The network saw M @ src; its exact answer T' = T_true @ inv(M); composing with M gives T_true back.
    np.testing.assert_allclose((T_true @ np.linalg.inv(M)) @ M, T_true, atol=1e-12)


@pytest.mark.parametrize("value, mode", [(True, "on"), (False, "off"), (None, "off"), ("AUTO", "auto")])
def test_modes(value, mode):
    assert rs.normalize_mode(value) == mode


def test_bad_mode():
    with pytest.raises(ConfigError, match="rotation_search"):
        rs.normalize_mode("sometimes")
