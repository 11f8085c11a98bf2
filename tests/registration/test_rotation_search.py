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


def _about_z(degrees: float) -> np.ndarray:
    return Rotation.from_euler("z", degrees, degrees=True).as_matrix()


def test_search_plan_follows_an_estimate_before_the_next_seed():
    seeds = [_about_z(180.0), _about_z(90.0)]
    plan = rs.SearchPlan(seeds)
    plan.follow(_about_z(40.0))  # the first pass's estimate
    assert np.allclose(plan.next(), _about_z(40.0))
    plan.follow(None)  # that pass failed: on to the seeds
    assert np.allclose(plan.next(), _about_z(180.0))
    plan.follow(_about_z(180.0 + 3.0))  # barely moved: within revisit_degrees of a tried rotation
    assert np.allclose(plan.next(), _about_z(90.0))
    assert plan.next() is None


def test_a_deferred_follow_up_runs_after_the_next_seed_as_the_same_chain():
    plan = rs.SearchPlan([_about_z(180.0), _about_z(90.0)], max_followups=1)
    plan.defer_followup(_about_z(40.0))  # the first pass's estimate, behind the best seed
    assert np.allclose(plan.next(), _about_z(180.0)) and plan.role == "seed"
    plan.follow(_about_z(150.0))  # the seed's own follow-up comes first
    assert np.allclose(plan.next(), _about_z(150.0)) and plan.role == "follow-up"
    plan.follow(None)
    assert np.allclose(plan.next(), _about_z(40.0)) and plan.role == "follow-up"
    plan.follow(_about_z(60.0))  # depth 1 of max 1: the chain ends, as after follow()
    assert np.allclose(plan.next(), _about_z(90.0)) and plan.role == "seed"
    rivals = rs.SearchPlan([_about_z(180.0)], max_followups=1)
    rivals.defer_followup(_about_z(40.0))
    rivals.next()
    rivals.check_only([_about_z(200.0)])  # a success: the rival check replaces what was queued
    assert np.allclose(rivals.next(), _about_z(200.0)) and rivals.next() is None


def test_search_plan_skips_seeds_near_tried_rotations_and_limits_chains():
    plan = rs.SearchPlan([_about_z(45.0), _about_z(120.0)], max_followups=2, revisit_degrees=10.0)
    plan.follow(_about_z(50.0))
    assert np.allclose(plan.next(), _about_z(50.0))
    plan.follow(_about_z(70.0))
    assert np.allclose(plan.next(), _about_z(70.0))
    plan.follow(_about_z(100.0))  # a third follow-up exceeds max_followups
    assert np.allclose(plan.next(), _about_z(120.0))  # 45° is within 10° of the tried 50°: skipped
    assert plan.next() is None


def test_search_plan_stops_at_max_passes():
    plan = rs.SearchPlan([_about_z(a) for a in range(20, 360, 20)], max_passes=5)
    tried = [plan.next() for _ in range(10)]
    assert sum(R is not None for R in tried) == 4  # the first pass counts


def test_revisit_distance_is_the_angle_between_rotations():
    from hybridpoint.registration.metrics import relative_rotation_error

    assert np.isclose(relative_rotation_error(_about_z(10.0), _about_z(-25.0)), 35.0)


def test_symmetric_alternatives_are_half_turns_about_the_reference_axes():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(2000, 3)) * [3.0, 2.0, 0.5]  # principal axes x, y, z
    R = Rotation.from_rotvec([0.2, -0.4, 1.0]).as_matrix()
    alts = rs.symmetric_alternatives(R, ref)
    assert len(alts) == 3 and all(_is_rotation(A) for A in alts)
    for A in alts:
        half = A @ R.T
        assert np.isclose(np.degrees(Rotation.from_matrix(half).magnitude()), 180.0)
    axes = sorted(int(np.argmax(np.abs(Rotation.from_matrix(A @ R.T).as_rotvec()))) for A in alts)
    assert axes == [0, 1, 2]
    (yaw,) = rs.symmetric_alternatives(R, ref, vertical_only=True)
    np.testing.assert_allclose(yaw @ R.T, np.diag([-1.0, -1.0, 1.0]), atol=1e-12)


def test_rivals_add_the_principal_axes_alignments_except_for_lidar():
    rng = np.random.default_rng(1)
    ref = rng.normal(size=(2000, 3)) * [3.0, 2.0, 0.5]
    src = rng.normal(size=(2000, 3)) * [0.5, 3.0, 2.0]
    R = Rotation.from_rotvec([0.3, 0.1, -0.8]).as_matrix()
    rivals = rs.rival_rotations(R, ref, src)
    assert len(rivals) == 7 and all(_is_rotation(A) for A in rivals)
    for got, want in zip(rivals, rs.symmetric_alternatives(R, ref) + rs.principal_axes_rotations(ref, src)):
        np.testing.assert_allclose(got, want)
    (yaw,) = rs.rival_rotations(R, ref, src, vertical_only=True)
    np.testing.assert_allclose(yaw @ R.T, np.diag([-1.0, -1.0, 1.0]), atol=1e-12)


def test_search_plan_check_only_replaces_the_seeds():
    plan = rs.SearchPlan([_about_z(90.0), _about_z(180.0)])
    plan.check_only([_about_z(270.0)])
    assert np.allclose(plan.next(), _about_z(270.0)) and plan.next() is None


def test_check_only_can_limit_the_rivals_follow_ups():
    plan = rs.SearchPlan([_about_z(90.0)], max_followups=3)
    plan.check_only([_about_z(180.0)], max_followups=1)
    assert np.allclose(plan.next(), _about_z(180.0)) and plan.role == "rival"
    plan.follow(_about_z(200.0))
    assert np.allclose(plan.next(), _about_z(200.0)) and plan.role == "follow-up"
    plan.follow(_about_z(230.0))  # a second follow-up of the rival exceeds the limit
    assert plan.next() is None


def test_resample_rotations_are_the_listed_turns():
    from hybridpoint.registration.metrics import relative_rotation_error

    turns = rs.resample_rotations()
    assert len(turns) == len(rs.RESAMPLE_TURNS)
    for R, (axis, degrees) in zip(turns, rs.RESAMPLE_TURNS):
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert relative_rotation_error(np.eye(3), R) == pytest.approx(degrees)
        np.testing.assert_allclose(R @ np.asarray(axis), axis, atol=1e-7)  # turns about its axis
