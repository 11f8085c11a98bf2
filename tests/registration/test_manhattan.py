"""Plane-frame rotation hypotheses: frames from normals, the cube group between them, ranking by overlap."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from hybridpoint.registration import manhattan as mh
from tests.helpers import room_cloud

GRID, CELL = 0.05, 0.15


def _degrees(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(A.T @ B).magnitude()))


def _frame(points: np.ndarray) -> mh.PlaneFrame | None:
    _, normals, planar = mh.planar_normals(points, GRID)
    return mh.plane_frame(normals[planar])


def test_a_room_frame_lies_along_its_walls():
    R = Rotation.from_rotvec([0.4, -1.1, 0.7]).as_matrix()
    frame = _frame(room_cloud(0) @ R.T)
    assert frame is not None and not frame.free
    signed_permutation = R.T @ frame.axes  # the room's own axes, up to order and sign
    assert np.allclose(np.abs(signed_permutation).max(axis=0), 1.0, atol=1e-3)


def test_the_true_rotation_ranks_first_for_a_turned_part_of_the_room():
    room = room_cloud(0)
    src = room[room[:, 0] < 2.0]  # a partial view: two walls, the floor and the first box
    R = Rotation.from_rotvec(np.radians(135.0) * np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5]))
    hypotheses = mh.plane_hypotheses(room, src @ R.as_matrix().T, GRID, CELL).rotations
    assert len(hypotheses) == 24  # both frames fixed: the cube group between them
    # The hypotheses turn the turned source back onto the room: the first one undoes R.
    assert _degrees(hypotheses[0], R.inv().as_matrix()) < 2.0
    assert all(_degrees(H, R.inv().as_matrix()) > 80.0 for H in hypotheses[1:])


def test_a_single_plane_leaves_the_frame_free_to_turn_about_its_normal():
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(0, 3, (4000, 2)), rng.normal(scale=0.002, size=4000)]
    frame = _frame(floor)
    assert frame is not None and frame.free and abs(frame.axes[2, 0]) > 0.999  # first axis: the floor's normal
    room = _frame(room_cloud(0))
    rotations = mh.frame_rotations(room, frame)
    assert len(rotations) == 48  # the cube group and its half-steps about the free axis
    # Whatever the floor's turn about its normal, a hypothesis lies within half a step of it.
    for yaw in (10.0, 100.0, 200.0):
        truth = Rotation.from_euler("z", yaw, degrees=True).as_matrix()
        assert min(_degrees(H, truth) for H in rotations) <= mh.TURN_DEGREES / 2 + 1.0


def test_no_hypotheses_without_planes():
    rng = np.random.default_rng(1)
    sphere = rng.normal(size=(5000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    assert mh.plane_hypotheses(sphere, sphere, GRID, CELL) is None


def test_rivals_are_half_turns_about_the_plane_axes_then_distinct_hypotheses():
    room = room_cloud(0)
    R = Rotation.from_rotvec([0.3, -0.9, 0.4]).as_matrix()
    planes = mh.plane_hypotheses(room, room @ R.T, GRID, CELL)
    estimate = planes.rotations[0]
    assert _degrees(estimate, R.T) < 2.0
    rivals = planes.rivals(estimate, count=2)
    assert len(rivals) == 5
    for axis, rival in zip(planes.ref_axes.T, rivals[:3]):  # rival = half-turn about a plane axis, after R
        half = Rotation.from_matrix(rival @ estimate.T)
        assert np.isclose(half.magnitude(), np.pi) and abs(half.as_rotvec() @ axis) > np.pi - 1e-6
    assert all(_degrees(H, estimate) >= 15.0 for H in rivals[3:])


def test_yaw_turns_rank_the_true_one_first_for_a_turned_street():
    from hybridpoint.data.io import read_points

    samples = Path(__file__).resolve().parents[2] / "samples"
    src, ref = read_points(samples / "street_src.ply"), read_points(samples / "street_ref.ply")
    T_gt = np.loadtxt(samples / "street_gt.txt")
    for degrees in (90.0, 135.0, 180.0):
        turn = Rotation.from_euler("z", degrees, degrees=True).as_matrix()
        turns = mh.ranked_yaw_turns(ref, src @ turn.T, 0.6, 1.8)
        assert len(turns) == 36 and all(np.allclose(R[2], [0.0, 0.0, 1.0]) for R in turns)  # about +z only
        truth = T_gt[:3, :3] @ turn.T  # maps the turned source's orientation onto the reference's
        errors = [_degrees(R, truth) for R in turns]
        assert errors[0] == min(errors) and errors[0] <= mh.YAW_STEP_DEGREES / 2 + 1.0, errors[:3]
