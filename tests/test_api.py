"""The public API: load_model / register, their result object and their error behaviour."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import hybridpoint
from hybridpoint.errors import CheckpointError, PointCloudError
from hybridpoint.model.checkpoint import load_checkpoint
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
    np.testing.assert_allclose(r.T_src_ref @ r.transform, np.eye(4), atol=1e-6)  # float32 rotation
    np.testing.assert_allclose(r.apply(src[:5]), src[:5] @ r.transform[:3, :3].T + r.transform[:3, 3])


def test_accepts_tensors_and_open3d_like_objects(tiny_model):
    src, ref, _ = room_pair(0)

    class Cloud:  # duck-typed Open3D PointCloud
        def __init__(self, pts):
            self.points = pts

    a = hybridpoint.register(torch.from_numpy(src), Cloud(ref), tiny_model)
    b = hybridpoint.register(src, ref, tiny_model)
    np.testing.assert_array_equal(a.transform, b.transform)


def test_far_from_origin_keeps_precision(kitti_case):
    """Georeferenced coordinates (~1e6 m) are shifted in float64 by a multiple of the coarsest voxel before the
    float32 model: the pyramid is the one of the unshifted cloud (float32 alone would keep only ~0.25 m), and
    results come back in the input frame. Exact equality is not asked for: on KITTI-like data the reference's
    ISS ranks degenerate candidates by pure round-off (parity README §5), so 1e-5 m changes some salient nodes."""
    from hybridpoint.api import prepare_cloud
    from hybridpoint.data.pyramid import build_pyramid

    model, inp = kitti_case
    cfg = model.cfg
    coarse = cfg.pyramid.voxel_size(cfg.pyramid.num_stages - 1)
    offset = np.array([833334.0, -250000.0, 62.0]) * coarse  # a multiple of the coarsest voxel, about 4e6 m
    src, ref = inp["src_points"].astype(np.float64), inp["ref_points"].astype(np.float64)
    moved = [prepare_cloud(c + offset, "cloud", cfg, voxelize=False) for c in (ref, src)]
    base = [prepare_cloud(c, "cloud", cfg, voxelize=False) for c in (ref, src)]
    assert np.all(np.abs(moved[0][0]) < 1e3)
    grid_moved = build_pyramid([m[0] for m in moved], cfg).points
    grid_base = build_pyramid([b[0] for b in base], cfg).points
    shift = moved[0][1] - offset  # the extra whole-voxel shift of the moved ref cloud
    n_ref = len(base[0][0])
    for level in range(cfg.pyramid.num_stages - 1):  # the grid levels (the last holds the nodes)
        assert len(grid_moved[level]) == len(grid_base[level])
        if level == 0:
            np.testing.assert_allclose(grid_moved[0][:n_ref] + shift, grid_base[0][:n_ref], atol=1e-5)
    result = hybridpoint.register(src + offset, ref + offset, model, voxelize=False)
    assert np.all(np.isfinite(result.transform))
    # outputs are in the input (world) frame
    assert np.abs(result.ref_nodes.mean(0) - (ref + offset).mean(0)).max() < 20.0
    residuals = np.linalg.norm(result.ref_corr_points - result.apply(result.src_corr_points), axis=1)
    np.testing.assert_allclose(result.inlier_ratio, np.mean(residuals < cfg.fine.acceptance_radius))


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
    with pytest.raises(CheckpointError, match="weights are missing"):
        hybridpoint.load_model()


def test_corrupt_checkpoint(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(CheckpointError, match="bad.safetensors"):
        hybridpoint.load_model(weights=bad)
