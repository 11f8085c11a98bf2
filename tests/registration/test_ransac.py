"""RANSAC ("pose2") on synthetic correspondences with known ground truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hybridpoint.errors import ConfigError, PointCloudError, RegistrationError
from hybridpoint.registration.metrics import isotropic_transform_error
from hybridpoint.registration.ransac import _chunk_size, _draw_samples, _required_iterations, ransac_registration

NOISE = 0.01  # inlier noise (m), per axis
THRESHOLD = 0.05


def _problem(num: int, outlier_ratio: float, seed: int = 0):
    """Correspondences in a 4 m cube: inliers ref = T src + noise, outliers uniform in a 6 m cube."""
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.uniform(-2, 2, size=3)
    src = rng.uniform(-2, 2, size=(num, 3))
    ref = src @ T[:3, :3].T + T[:3, 3] + rng.normal(0, NOISE, size=(num, 3))
    outliers = np.zeros(num, dtype=bool)
    outliers[rng.permutation(num)[: round(outlier_ratio * num)]] = True
    ref[outliers] = rng.uniform(-3, 3, size=(outliers.sum(), 3))
    return ref, src, T, ~outliers


@pytest.mark.parametrize(
    "num, outlier_ratio, iterations",
    # 95 %: a clean sample has probability 1.0e-4, so 1k iterations would fail 9 times in 10;
    # 40k give about 4 clean samples (the 99 % bound is 37k).
    [(1000, 0.70, 1000), (300, 0.95, 40000)],
)
def test_recovers_transform(num, outlier_ratio, iterations):
    ref, src, T, inliers = _problem(num, outlier_ratio)
    T_est, mask = ransac_registration(ref, src, THRESHOLD, num_iterations=iterations, seed=0)
    assert T_est.dtype == np.float64 and T_est.shape == (4, 4) and mask.dtype == bool
    rre, rte = isotropic_transform_error(T, T_est)
    # least squares on >= 15 inliers with 1 cm noise: well under 1 degree / 1 cm
    assert rre < 1.0 and rte < 0.01
    assert (mask & ~inliers).sum() <= 0.02 * num  # a few outliers may fall within 5 cm by chance
    assert (mask & inliers).sum() >= 0.95 * inliers.sum()  # 5 cm = 2.9 sigma per point of 3D noise


def test_deterministic_with_seed_and_torch_io():
    ref, src, _, _ = _problem(500, 0.8, seed=1)
    a = ransac_registration(ref, src, THRESHOLD, seed=7)
    b = ransac_registration(ref, src, THRESHOLD, seed=7)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    T, mask = ransac_registration(torch.from_numpy(ref).float(), torch.from_numpy(src).float(), THRESHOLD, seed=7)
    assert isinstance(T, torch.Tensor) and T.dtype == torch.float64 and mask.dtype == torch.bool
    np.testing.assert_allclose(T.numpy(), a[0], atol=1e-5)  # float32 inputs, same samples


def test_first_hypotheses_do_not_depend_on_iteration_count():
    # 0 % outliers: confidence stops after the first chunk, so the result equals a one-chunk run
    ref, src, _, _ = _problem(4000, 0.0, seed=2)
    chunk = _chunk_size(4000)
    assert chunk == 500
    early = ransac_registration(ref, src, THRESHOLD, num_iterations=10 * chunk, confidence=0.99, seed=3)
    short = ransac_registration(ref, src, THRESHOLD, num_iterations=chunk, seed=3)
    assert np.array_equal(early[0], short[0])
    assert early[1].all()


def test_required_iterations():
    assert _required_iterations(1.0, 3, 0.99, 1000) == 1
    assert _required_iterations(0.5, 3, 0.99, 1000) == 35  # log(0.01) / log(1 - 1/8) = 34.5
    assert _required_iterations(0.0, 3, 0.99, 1000) == 1000
    assert _required_iterations(0.05, 3, 0.99, 1000) == 1000  # capped


def test_samples_are_uniform_without_replacement():
    samples = _draw_samples(np.random.default_rng(0), 5, 20000, 3)
    assert (np.sort(samples, axis=1)[:, 1:] != np.sort(samples, axis=1)[:, :-1]).all()
    counts = np.bincount(samples.ravel(), minlength=5)
    np.testing.assert_allclose(counts / counts.sum(), 0.2, atol=0.01)
    subsets = np.unique(np.sort(samples, axis=1), axis=0, return_counts=True)[1]
    assert len(subsets) == 10 and subsets.min() > 0.08 * 20000  # all C(5,3) subsets, each about 10 %


def test_scores_choose_the_heavier_consensus():
    # two rigid motions: 40 % of the points follow T1, 30 % follow T2 (0.5 m away), 30 % noise
    rng = np.random.default_rng(4)
    src = rng.uniform(-2, 2, size=(400, 3))
    ref = rng.uniform(-3, 3, size=(400, 3))
    ref[:160] = src[:160] + [0.5, 0, 0]
    ref[160:280] = src[160:280] + [0, 0.5, 0]
    T1, _ = ransac_registration(ref, src, THRESHOLD, seed=0)
    scores = np.ones(400)
    scores[160:280] = 10.0
    T2, mask = ransac_registration(ref, src, THRESHOLD, seed=0, scores=scores)
    np.testing.assert_allclose(T1[:3, 3], [0.5, 0, 0], atol=1e-9)
    np.testing.assert_allclose(T2[:3, 3], [0, 0.5, 0], atol=1e-9)
    assert mask[160:280].all() and not mask[:160].any()


def test_errors():
    pts = np.random.default_rng(0).normal(size=(10, 3))
    with pytest.raises(RegistrationError, match="at least 3"):
        ransac_registration(pts[:2], pts[:2], THRESHOLD)
    with pytest.raises(PointCloudError, match=r"\(C, 3\)"):
        ransac_registration(pts, pts[:9], THRESHOLD)
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(PointCloudError, match="NaN"):
        ransac_registration(bad, pts, THRESHOLD)
    with pytest.raises(ConfigError):
        ransac_registration(pts, pts, 0.0)
    with pytest.raises(ConfigError):
        ransac_registration(pts, pts, THRESHOLD, sample_size=2)
    with pytest.raises(ConfigError, match="confidence"):
        ransac_registration(pts, pts, THRESHOLD, confidence=1.0)
    with pytest.raises(PointCloudError, match="scores"):
        ransac_registration(pts, pts, THRESHOLD, scores=np.ones(9))
    line = np.outer(np.linspace(0, 1, 10), [1.0, 2.0, 3.0])
    with pytest.raises(RegistrationError, match="degenerate"):
        ransac_registration(line, line + 1.0, THRESHOLD, num_iterations=50)


def test_degenerate_samples_are_skipped():
    # 6 exact correspondences on a plane plus 20 collinear points: collinear triples must not win
    ref, src, T, _ = _problem(6, 0.0, seed=5)
    line_src = np.outer(np.linspace(-1, 1, 20), [1.0, 0.5, 0.2])
    src_all = np.vstack([src, line_src])
    ref_all = np.vstack([ref, line_src @ T[:3, :3].T + T[:3, 3]])
    T_est, mask = ransac_registration(ref_all, src_all, THRESHOLD, num_iterations=500, seed=0)
    rre, rte = isotropic_transform_error(T, T_est)
    assert rre < 1.0 and rte < 0.02 and mask.all()


def test_larger_samples():
    # sample_size 4 takes the SVD degeneracy test; 0.3^4 = 0.8 % clean samples -> ~8 in 1k
    ref, src, T, _ = _problem(500, 0.7, seed=6)
    T_est, _ = ransac_registration(ref, src, THRESHOLD, sample_size=4, seed=0)
    rre, rte = isotropic_transform_error(T, T_est)
    assert rre < 1.0 and rte < 0.01
