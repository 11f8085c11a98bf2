"""The public API: load_model / register, their result object and their error behaviour."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import hybridpoint
from hybridpoint.errors import CheckpointError, PointCloudError
from hybridpoint.model.checkpoint import load_checkpoint
from hybridpoint.registration.metrics import relative_rotation_error, relative_translation_error
from tests.conftest import PARITY, require
from tests.helpers import room_pair, tiny_checkpoint


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    path = tiny_checkpoint(tmp_path_factory.mktemp("w") / "tiny.safetensors")
    return hybridpoint.load_model(weights=path, device="cpu")


@pytest.fixture(scope="module")
def kitti_case():
    case = require(PARITY / "hybridpoint_kitti_small")
    model = load_checkpoint(case / "weights.pth.tar", config=case / "config.json").eval()
    return model, np.load(case / "input.npz")


def test_result_fields(tiny_model):
    src, ref, _ = room_pair(0)
    r = hybridpoint.register(src, ref, tiny_model)
    assert r.transform.shape == (4, 4) and r.transform.dtype == np.float64 and np.all(np.isfinite(r.transform))
    np.testing.assert_allclose(r.transform[:3, :3] @ r.transform[:3, :3].T, np.eye(3), atol=1e-5)
    c = len(r.corr_scores)
    assert r.ref_corr_points.shape == r.src_corr_points.shape == (c, 3) and r.inlier_mask.shape == (c,)
    assert r.node_corr.shape[1] == 2 and r.node_corr[:, 0].max() < len(r.ref_nodes)
    assert 0 <= r.num_salient[0] <= len(r.ref_nodes)
    for stage in ("preprocess", "backbone", "transformer", "coarse_matching", "fine_matching", "registration"):
        assert r.timings[stage] >= 0
    np.testing.assert_allclose(r.T_src_ref @ r.transform, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(r.apply(src[:5]), src[:5] @ r.transform[:3, :3].T + r.transform[:3, 3])


def test_accepts_tensors_and_open3d_like_objects(tiny_model):
    src, ref, _ = room_pair(0)

    class Cloud:  # duck-typed Open3D PointCloud
        def __init__(self, pts):
            self.points = pts

    a = hybridpoint.register(torch.from_numpy(src), Cloud(ref), tiny_model)
    b = hybridpoint.register(src, ref, tiny_model)
    np.testing.assert_array_equal(a.transform, b.transform)


def test_far_from_origin_gives_the_same_registration(kitti_case):
    """Georeferenced coordinates (1e6 m) are shifted in float64 before the float32 model."""
    model, inp = kitti_case
    src, ref = inp["src_points"].astype(np.float64), inp["ref_points"].astype(np.float64)
    base = hybridpoint.register(src, ref, model, voxelize=False)
    offset = np.array([4.0e6, -1.2e6, 300.0])
    moved = hybridpoint.register(src + offset, ref + offset, model, voxelize=False)
    # T' = shift ∘ T ∘ shift⁻¹
    shift = np.eye(4)
    shift[:3, 3] = offset
    expected = shift @ base.transform @ np.linalg.inv(shift)
    assert relative_rotation_error(expected[:3, :3], moved.transform[:3, :3]) < 0.05
    assert relative_translation_error(expected[:3, 3], moved.transform[:3, 3]) < 1e-3
    assert len(moved.corr_scores) == len(base.corr_scores)


def test_scale_option(kitti_case):
    model, inp = kitti_case
    src, ref = inp["src_points"].astype(np.float64), inp["ref_points"].astype(np.float64)
    base = hybridpoint.register(src, ref, model, voxelize=False)
    mm = hybridpoint.register(src * 1000, ref * 1000, model, voxelize=False, scale=0.001)
    np.testing.assert_allclose(mm.transform[:3, :3], base.transform[:3, :3], atol=1e-6)
    np.testing.assert_allclose(mm.transform[:3, 3], base.transform[:3, 3] * 1000, atol=1e-2)


def test_ransac_estimator_and_top_n(kitti_case):
    model, inp = kitti_case
    r = hybridpoint.register(inp["src_points"], inp["ref_points"], model, voxelize=False, estimator="ransac",
                             num_correspondences=300)
    assert len(r.corr_scores) == 300 and np.all(np.diff(r.corr_scores) <= 0)
    assert np.all(np.isfinite(r.transform)) and r.timings["ransac"] > 0


@pytest.mark.parametrize("bad,needle", [
    (np.zeros((0, 3)), "empty"),
    (np.zeros((2, 3)), "points"),
    (np.full((100, 3), np.nan), "NaN"),
    (np.zeros((100, 2)), "shape"),
])
def test_bad_clouds_raise_typed_errors(tiny_model, bad, needle):
    _, ref, _ = room_pair(0)
    with pytest.raises(PointCloudError) as err:
        hybridpoint.register(bad, ref, tiny_model)
    assert "\n" not in str(err.value)


def test_millimetre_input_is_explained(tiny_model):
    src, ref, _ = room_pair(0)
    with pytest.raises(PointCloudError, match="millimetres"):
        hybridpoint.register(src * 1000, ref * 1000, tiny_model)


def test_disjoint_clouds_never_give_nan(tiny_model):
    src, ref, _ = room_pair(0)
    r = hybridpoint.register(src + np.array([50.0, 0, 0]), ref, tiny_model)
    assert np.all(np.isfinite(r.transform))


def test_missing_default_weights_are_explained(monkeypatch, tmp_path):
    import hybridpoint.weights as w

    monkeypatch.setattr(w, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(CheckpointError, match="not installed"):
        hybridpoint.load_model()


def test_corrupt_checkpoint(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(CheckpointError, match="bad.safetensors"):
        hybridpoint.load_model(weights=bad)
