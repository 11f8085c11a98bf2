"""Weighted Procrustes against the reference's ``units.npz`` group (d)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hybridpoint.registration.procrustes import weighted_procrustes
from tests.conftest import UNITS_CASES, Case
from tests.parity_tolerances import TOLERANCES

ATOL = TOLERANCES["procrustes_units"].atol


@pytest.fixture(params=UNITS_CASES)
def units(request):
    z = Case(request.param).npz("units")
    return {k: torch.from_numpy(z[k]) for k in z.files if k.startswith("procrustes_")}


def test_batched_with_weights(units):
    T = weighted_procrustes(units["procrustes_src"], units["procrustes_ref"], units["procrustes_weights"])
    assert T.shape == (5, 4, 4) and T.dtype == torch.float32
    torch.testing.assert_close(T, units["procrustes_transform_batched"], atol=ATOL, rtol=0)


def test_single_without_weights(units):
    T = weighted_procrustes(units["procrustes_src"][0], units["procrustes_ref"][0])
    assert T.shape == (4, 4)
    torch.testing.assert_close(T, units["procrustes_transform_single_noweights"], atol=ATOL, rtol=0)


def test_weight_threshold(units):
    T = weighted_procrustes(
        units["procrustes_src"][2], units["procrustes_ref"][2], units["procrustes_weights"][2], weight_thresh=0.3
    )
    torch.testing.assert_close(T[:3, :3], units["procrustes_b2_thresh03_R"], atol=ATOL, rtol=0)
    torch.testing.assert_close(T[:3, 3], units["procrustes_b2_thresh03_t"], atol=ATOL, rtol=0)


def test_mirrored_target_gives_a_rotation(units):
    # The stored mirror case is batch 3 without weights (identified by matching: the other batches differ by ~1).
    T = weighted_procrustes(units["procrustes_src"][3], units["procrustes_mirror_ref"])
    torch.testing.assert_close(T, units["procrustes_mirror_transform"], atol=ATOL, rtol=0)
    assert torch.det(T[:3, :3].double()).item() == pytest.approx(1.0, abs=1e-5)  # det-sign fix, not a reflection


def test_all_zero_weights_give_identity_not_nan():
    src = torch.rand(10, 3)
    T = weighted_procrustes(src, src + 1.0, torch.zeros(10))
    assert torch.equal(T, torch.eye(4))  # H = 0 -> LAPACK returns U = V = I, centroids are 0


def test_exact_recovery_float64():
    rng = np.random.default_rng(3)
    R, t = Rotation.random(random_state=4).as_matrix(), rng.normal(size=3)
    src = rng.normal(size=(2, 40, 3))
    ref = src @ R.T + t
    T = weighted_procrustes(torch.from_numpy(src), torch.from_numpy(ref), eps=0.0)
    assert T.dtype == torch.float64 and T.shape == (2, 4, 4)
    np.testing.assert_allclose(T[1, :3, :3].numpy(), R, atol=1e-12)
    np.testing.assert_allclose(T[1, :3, 3].numpy(), t, atol=1e-12)


def test_eps_shrinks_centroids_like_the_reference():
    # Weights are divided by (sum + eps): with eps = 1e-5 and 4 unit weights the centroids scale by 4/(4+1e-5).
    src = torch.tensor([[10.0, 0, 0], [11, 0, 0], [10, 1, 0], [10, 0, 1]], dtype=torch.float64)
    T = weighted_procrustes(src, src + 5.0)
    expected = 5.0 * 4 / (4 + 1e-5)  # 5 - 1.25e-5
    # atol 1e-7: the off-centre points also tilt R by ~1e-9 rad; still 100x finer than the 1.25e-5 shrink.
    np.testing.assert_allclose(T[:3, 3].numpy(), [expected] * 3, rtol=0, atol=1e-7)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_returns_on_device(units):
    T = weighted_procrustes(
        units["procrustes_src"].cuda(), units["procrustes_ref"].cuda(), units["procrustes_weights"].cuda()
    )
    assert T.is_cuda
    # R and t are formed on the GPU (as in the reference): float32 round-off only.
    torch.testing.assert_close(T.cpu(), units["procrustes_transform_batched"], atol=ATOL, rtol=0)
