"""Metrics: hand-computed cases and the reference Evaluator's ``metrics.json`` of every parity case."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hybridpoint.registration.metrics import (
    inlier_ratio,
    isotropic_transform_error,
    kitti_success,
    point_inlier_ratio,
    registration_error_3dmatch,
    relative_rotation_error,
    relative_translation_error,
    rmse_src,
)


def _transform(rotvec=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def test_rotation_error_hand_cases():
    assert relative_rotation_error(np.eye(3), np.eye(3)) == 0.0
    assert relative_rotation_error(np.eye(3), _transform([0, 0, np.pi / 2])) == pytest.approx(90.0, abs=1e-12)
    # 180 degrees: the arccos argument is -1 up to round-off; it must be clipped, not NaN
    assert relative_rotation_error(_transform([np.pi, 0, 0]), np.eye(4)) == pytest.approx(180.0, abs=1e-6)
    rotations = Rotation.from_rotvec([[0, 0.1, 0], [0, 0, 0.2]]).as_matrix()
    batch = relative_rotation_error(np.stack([np.eye(3)] * 2), rotations)
    np.testing.assert_allclose(batch, np.degrees([0.1, 0.2]), atol=1e-10)


def test_translation_error_and_isotropic():
    assert relative_translation_error(np.array([1.0, 2, 3]), np.array([1.0, 2, 5])) == pytest.approx(2.0)
    rre, rte = isotropic_transform_error(torch.eye(4), torch.from_numpy(_transform([0, 0, np.pi / 2], [3, 4, 0])))
    assert rre == pytest.approx(90.0) and rte == pytest.approx(5.0)


def test_inlier_ratio_hand():
    T = _transform([0, 0, np.pi / 2], [1, 0, 0])
    src = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [2, 0, 0]])
    ref = src @ T[:3, :3].T + T[:3, 3]
    ref[2] += [0.0999, 0, 0]  # inside 0.1 (strict <)
    ref[3] += [0, 0.2, 0]  # outside
    ref[1] += [0, 0, 0.1000001]  # just outside
    assert inlier_ratio(ref, src, T, 0.1) == pytest.approx(0.5)
    assert inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), T, 0.1) == 0.0


def test_point_inlier_ratio_hand():
    gt = np.array([[0, 0], [1, 2], [3, 1], [2, 2]])
    overlaps = np.array([0.5, 0.2, 0.0, 0.1])  # (3, 1) has overlap 0 -> not a GT pair with acceptance 0
    ref, src = np.array([0, 1, 3, 2, 2]), np.array([0, 2, 1, 1, 2])
    assert point_inlier_ratio(ref, src, gt, overlaps) == pytest.approx(3 / 5)
    assert point_inlier_ratio(ref, src, gt) == pytest.approx(4 / 5)


def test_rmse_src_pure_translation():
    src = np.random.default_rng(0).normal(size=(100, 3))
    T_gt = _transform([0.1, 0.2, 0.3], [1, 2, 3])
    T_est = T_gt @ _transform(t=[0.03, 0, 0.04])  # inv(T_gt) T_est is a translation of length 0.05
    assert rmse_src(src, T_gt, T_est) == pytest.approx(0.05, abs=1e-12)


def _info_from_points(points: np.ndarray) -> np.ndarray:
    """gt.info construction, verified on real fragments: Σ_p A^T A with A = [I | -[p]x]."""
    A = np.zeros((len(points), 3, 6))
    A[:, :, :3] = np.eye(3)
    x, y, z = points.T
    A[:, 0, 4], A[:, 0, 5], A[:, 1, 3], A[:, 1, 5], A[:, 2, 3], A[:, 2, 4] = z, -y, -z, x, y, -x
    return np.einsum("nki,nkj->ij", A, A)


def test_3dmatch_error_translation_and_identity():
    info = _info_from_points(np.random.default_rng(1).normal(size=(50, 3)))
    T_gt = _transform([0.3, -0.2, 0.5], [0.4, 1.0, -2.0])
    assert registration_error_3dmatch(T_gt, T_gt, info) == pytest.approx(0.0, abs=1e-20)
    # a pure relative translation d: xi = (d, 0) and the t-block of info is N * I -> error = |d|^2
    assert registration_error_3dmatch(T_gt, T_gt @ _transform(t=[0.1, -0.2, 0.05]), info) == pytest.approx(0.0525)


@pytest.mark.parametrize("angle", [10.0, -10.0, 350.0, 190.0])
def test_3dmatch_error_quaternion_convention(angle):
    # error = mean |t + q x p|^2, q the active unit quaternion's vector part with w >= 0 (350 deg == -10 deg;
    # at 190 deg scipy's from_matrix alone returns w < 0)
    points = np.random.default_rng(2).normal(size=(30, 3)) + [0, 0, 2.5]
    axis = np.array([0.6, 0.0, 0.8])
    relative = _transform(np.radians(angle) * axis, [0.02, -0.01, 0.03])
    T_gt = _transform([0.1, 0.2, 0.3], [1.0, 0.0, 0.5])
    half = np.radians(angle if angle < 180 else angle - 360) / 2
    q = np.sin(half) * axis
    expected = np.mean(np.sum((relative[:3, 3] + np.cross(q, points)) ** 2, axis=1))
    error = registration_error_3dmatch(T_gt, T_gt @ relative, _info_from_points(points))
    assert error == pytest.approx(expected, rel=1e-10)


def test_3dmatch_error_batched():
    info = np.stack([_info_from_points(np.random.default_rng(i).normal(size=(20, 3))) for i in range(3)])
    T_gt = np.stack([_transform([0.1 * i, 0, 0]) for i in range(3)])
    T_est = T_gt @ _transform(t=[0.2, 0, 0])
    np.testing.assert_allclose(registration_error_3dmatch(T_gt, T_est, info), [0.04] * 3)


def test_kitti_success():
    assert kitti_success(np.eye(4), _transform([0, 0, np.radians(4.9)], [1.9, 0, 0]))
    assert not kitti_success(np.eye(4), _transform([0, 0, np.radians(5.1)]))
    assert not kitti_success(np.eye(4), _transform(t=[0, 2.01, 0]))


def test_metrics_json(case):
    """Reproduce the reference Evaluator from the stored outputs (README §4: PIR/IR exact, RRE/RTE rtol 1e-4)."""
    reference = json.loads((case.root / "metrics.json").read_text())
    metrics, thresholds = reference["metrics"], reference["thresholds"]
    out, inp = case.npz("model_eval"), case.npz("input")
    T_gt, T_est = inp["transform"], out["estimated_transform"]

    pir = point_inlier_ratio(
        out["ref_node_corr_indices"], out["src_node_corr_indices"], out["gt_node_corr_indices"],
        out["gt_node_corr_overlaps"], thresholds["acceptance_overlap"],
    )
    ir = inlier_ratio(out["ref_corr_points"], out["src_corr_points"], T_gt, thresholds["acceptance_radius"])
    # exact: same counts (the reference's values are float32 means of 0/1)
    assert np.float32(pir) == np.float32(metrics["PIR"])
    assert np.float32(ir) == np.float32(metrics["IR"])

    rre, rte = isotropic_transform_error(T_gt, T_est)
    assert rte == pytest.approx(metrics["RTE"], rel=1e-4)
    # The reference takes arccos of a float32 trace: near 0 degrees arccos amplifies its round-off by
    # 1/sin(RRE) (1.48 deg: our float64 RRE is 1.25e-4 relative off). Compare the cosine to 2 float32 ulps.
    assert abs(np.cos(np.radians(rre)) - np.cos(np.radians(metrics["RRE"]))) <= 2 * np.finfo(np.float32).eps
    assert rre == pytest.approx(metrics["RRE"], rel=1e-3)

    if "RMSE" in metrics:  # 3DMatch Evaluator
        rmse = rmse_src(inp["src_points"], T_gt, T_est)
        # float32 (reference) vs float64: <= 1.1e-6 relative here. A rigid inverse instead of the reference's
        # general inverse of the non-orthonormal GT would be 3.8e-4 off (geotransformer case).
        assert rmse == pytest.approx(metrics["RMSE"], rel=1e-5)
        assert float(rmse < thresholds["rmse_threshold"]) == metrics["RR"]
    else:  # KITTI Evaluator
        success = kitti_success(T_gt, T_est, thresholds["rre_threshold"], thresholds["rte_threshold"])
        assert float(success) == metrics["RR"]
