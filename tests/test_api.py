"""The public API: load_model / register, their result object and their error behaviour."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
import torch

import hybridpoint
import hybridpoint.api as api
import hybridpoint.search as search
from hybridpoint.errors import CheckpointError, ConfigError, FileFormatError, PointCloudError
from hybridpoint.model.checkpoint import load_checkpoint
from hybridpoint.data.io import read_points
from tests.conftest import PARITY, REPO, require
from tests.helpers import estimate_at, room_cloud, room_pair, tiny_checkpoint

SAMPLES = REPO / "samples"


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
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_millimetre_input_is_explained(tiny_model):
    src, ref, _ = room_pair(0)
    with pytest.raises(PointCloudError, match="millimetres"):
        hybridpoint.register(src * 1000, ref * 1000, tiny_model)


def test_centimetres_read_as_metres_fail_fast_with_advice():
    """The room sample in centimetres spans ~400 "m", so the outdoor model is chosen, and its points are 1.4 "m"
    apart: without the density check a single pass took 3 minutes (5,600 nodes instead of ~350)."""
    src, ref = (read_points(SAMPLES / f"room_{n}.ply") for n in ("src", "ref"))
    started = time.perf_counter()
    with pytest.raises(PointCloudError) as err:
        hybridpoint.register((src * 100).astype(np.int32), (ref * 100).astype(np.int32))
    message = str(err.value)
    assert "apart" in message and "as centimetres" in message and "--scale 0.01" in message
    assert "millimetres" not in message and "\n" not in message
    assert time.perf_counter() - started < 30
    with pytest.raises(PointCloudError, match="coarser input grid .the outdoor model's is 0.3 m"):
        street = read_points(SAMPLES / "street_src.ply")
        hybridpoint.register(street, street, hybridpoint.api.shipped_model("indoor"))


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


# --------------------------------------------------------------------------- Open3D semantics, refinement


@pytest.fixture(scope="module")
def tiny_result(tiny_model):
    src, ref, _ = room_pair(0)
    return src, ref, hybridpoint.register(src, ref, tiny_model)


def test_fitness_is_open3d_evaluate_registration(tiny_result):
    o3d = pytest.importorskip("open3d")
    src, ref, r = tiny_result
    s, t = (o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)) for p in (src, ref))
    expected = o3d.pipelines.registration.evaluate_registration(s, t, r.max_correspondence_distance, r.transform)
    assert r.max_correspondence_distance == pytest.approx(0.05)  # 2 x the tiny model's 2.5 cm input grid
    assert r.fitness == pytest.approx(expected.fitness, abs=1e-12) and r.fitness > 0
    assert r.inlier_rmse == pytest.approx(expected.inlier_rmse, rel=1e-9)
    ours = set(map(tuple, r.correspondence_set.tolist()))
    assert ours == set(map(tuple, np.asarray(expected.correspondence_set).tolist()))


def test_open3d_style_fields(tiny_result):
    src, ref, r = tiny_result
    assert r.transformation is r.transform and r.T_ref_src is r.transform
    k = len(r.correspondence_set)
    assert r.correspondence_set.dtype == np.int64 and r.correspondence_set.shape == (k, 2)
    assert r.fitness == pytest.approx(k / len(src))
    s_idx, r_idx = r.correspondence_set.T
    assert s_idx.max() < len(src) and r_idx.max() < len(ref) and len(np.unique(s_idx)) == k
    gaps = np.linalg.norm(r.apply(src[s_idx]) - ref[r_idx], axis=1)
    assert gaps.max() < r.max_correspondence_distance
    # the model's correspondences as input indices: the nearest input point of each correspondence point
    c = len(r.corr_scores)
    assert r.corr_indices.shape == (c, 2) and r.corr_indices.dtype == np.int64
    np.testing.assert_allclose(src[r.corr_indices[:, 0]], r.src_corr_points, atol=0.03)  # within a 2.5 cm voxel
    np.testing.assert_allclose(ref[r.corr_indices[:, 1]], r.ref_corr_points, atol=0.03)
    assert 0 <= r.inlier_ratio <= 1 and r.inlier_ratio == pytest.approx(r.inlier_mask.mean())
    d = r.to_dict()
    for key in ("fitness", "inlier_rmse", "inlier_ratio", "max_correspondence_distance", "refinement"):
        assert key in d
    import json

    json.dumps(d)


def test_to_open3d_and_tensor_clouds(tiny_model, tiny_result):
    from hybridpoint.registration import metrics as M

    o3d = pytest.importorskip("open3d")
    src, ref, r = tiny_result
    out = r.to_open3d()
    assert isinstance(out, o3d.pipelines.registration.RegistrationResult)
    np.testing.assert_array_equal(np.asarray(out.transformation), r.transform)
    assert out.fitness == r.fitness and out.inlier_rmse == r.inlier_rmse
    np.testing.assert_array_equal(np.asarray(out.correspondence_set), r.correspondence_set)
    # open3d.t clouds in (float32 positions) and out
    t_src, t_ref = (o3d.t.geometry.PointCloud(o3d.core.Tensor(p.astype(np.float32))) for p in (src, ref))
    rt = hybridpoint.register(t_src, t_ref, tiny_model, refine=None, max_correspondence_distance=0.2)
    assert np.all(np.isfinite(rt.transform)) and rt.max_correspondence_distance == 0.2
    wide = M.evaluate_registration(src, ref, 0.2, rt.transform)
    assert rt.fitness == pytest.approx(wide[0]) and rt.inlier_rmse == pytest.approx(wide[1]) and rt.fitness > 0
    moved = r.apply(t_src)
    assert isinstance(moved, o3d.t.geometry.PointCloud)
    np.testing.assert_allclose(moved.point.positions.numpy(), r.apply(src).astype(np.float32), atol=1e-5)
    legacy = r.apply(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src)))
    np.testing.assert_allclose(np.asarray(legacy.points), r.apply(src), atol=1e-12)


def test_to_open3d_without_open3d_is_explained(tiny_result, monkeypatch):
    import builtins

    real_import = builtins.__import__
    monkeypatch.setattr(builtins, "__import__", lambda name, *a, **k: (_ for _ in ()).throw(ImportError(name))
                        if name == "open3d" else real_import(name, *a, **k))
    with pytest.raises(hybridpoint.HybridPointError, match="pip install open3d"):
        tiny_result[2].to_open3d()


def test_refine_options(tiny_model, tiny_result):
    from hybridpoint.errors import ConfigError

    src, ref, r = tiny_result
    # A random-weight model is never confident, and only successful estimates are refined.
    assert not r.success and r.refinement is None and "refine" not in r.timings
    plain = hybridpoint.register(src, ref, tiny_model, refine=None)
    assert plain.refinement is None and not plain.refined and "refine" not in plain.timings
    np.testing.assert_array_equal(r.transform, plain.transform)
    with pytest.raises(ConfigError, match="refine"):
        hybridpoint.register(src, ref, tiny_model, refine="ndt")
    with pytest.raises(ConfigError, match="max_correspondence_distance"):
        hybridpoint.register(src, ref, tiny_model, max_correspondence_distance=-1.0)


def test_default_call_refines_the_room_sample():
    """The issue's target: the bundled room pair within 0.2° / 1 cm of its ground truth with the default call."""
    from pathlib import Path

    from hybridpoint.registration.metrics import isotropic_transform_error

    samples = Path(__file__).resolve().parents[1] / "samples"
    if not (samples / "room_src.ply").exists():
        pytest.skip("samples missing")
    try:
        r = hybridpoint.register(samples / "room_src.ply", samples / "room_ref.ply", device="cpu")
    except hybridpoint.HybridPointError as exc:  # shipped weights absent in this checkout
        pytest.skip(str(exc))
    rre, rte = isotropic_transform_error(np.loadtxt(samples / "room_gt.txt"), r.transform)
    assert r.refined and rre < 0.2 and rte < 0.01, (rre, rte)


@pytest.mark.parametrize("kwargs,needle", [
    ({"scale": float("nan")}, "scale"), ({"scale": float("inf")}, "scale"), ({"scale": -1.0}, "scale"),
    ({"scale": 0}, "scale"), ({"scale": "0.001"}, "scale"), ({"scale": True}, "scale"),
    ({"num_correspondences": 0}, "num_correspondences"), ({"num_correspondences": -5}, "num_correspondences"),
    ({"num_correspondences": 2.5}, "num_correspondences"), ({"num_correspondences": True}, "num_correspondences"),
    ({"voxelize": "yes"}, "voxelize"), ({"voxelize": None}, "voxelize"), ({"memory_limit": "lots"}, "memory limit"),
])
def test_invalid_options_are_config_errors(tiny_model, kwargs, needle):
    src, ref, _ = room_pair(0)
    with pytest.raises(ConfigError) as err:
        hybridpoint.register(src, ref, tiny_model, **kwargs)
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_five_million_points_without_voxelize_fail_fast(tiny_model, monkeypatch):
    """The issue's case: 5 M points with voxelize=False used to pass 8 GB of RSS; now a one-line refusal before
    anything is built (traced peak well under the ~2 TB the search would need)."""
    import tracemalloc

    monkeypatch.delenv("HYBRIDPOINT_MEMORY_LIMIT", raising=False)
    ref = room_cloud(0)
    rng = np.random.default_rng(0)
    dense = ref[rng.integers(0, len(ref), 5_000_000)] + rng.normal(0, 0.01, (5_000_000, 3))
    tracemalloc.start()
    try:
        with pytest.raises(PointCloudError) as err:
            hybridpoint.register(dense, dense, tiny_model, voxelize=False)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    message = str(err.value)
    assert "\n" not in message and "neighbour search" in message and "voxelize" in message
    assert peak < 2 * 2**30, peak


def test_memory_limit_argument_and_environment(tiny_model, monkeypatch):
    src, ref, _ = room_pair(0)
    monkeypatch.delenv("HYBRIDPOINT_MEMORY_LIMIT", raising=False)
    with pytest.raises(PointCloudError, match="memory_limit"):
        hybridpoint.register(src, ref, tiny_model, memory_limit="1M")
    monkeypatch.setenv("HYBRIDPOINT_MEMORY_LIMIT", "1M")
    with pytest.raises(PointCloudError, match="HYBRIDPOINT_MEMORY_LIMIT"):
        hybridpoint.register(src, ref, tiny_model)


def test_units_hint_tells_an_outlier_from_millimetres(tiny_model):
    src, ref, _ = room_pair(0)
    far = ref.copy()
    far[7] = [1e9, 0.0, 0.0]
    with pytest.raises(PointCloudError) as err:
        hybridpoint.register(src, far, tiny_model)
    assert "1 far outlier" in str(err.value) and "row 7" in str(err.value) and "millimetres" not in str(err.value)
    with pytest.raises(PointCloudError) as err:
        hybridpoint.register(src * 1000, ref * 1000, tiny_model)
    message = str(err.value)
    assert "outlier" not in message and "as millimetres it spans 3" in message and "--scale 0.001" in message


def test_crafted_pth_runs_nothing_through_register(tiny_model, tmp_path):
    import os

    class Payload:
        def __reduce__(self):
            return os.system, (f"touch '{tmp_path / 'marker'}'",)

    torch.save({"points": np.random.rand(100, 3), "x": Payload()}, tmp_path / "evil.pth")
    _, ref, _ = room_pair(0)
    for model in (tiny_model, None):
        with pytest.raises(FileFormatError, match="refused to unpickle"):
            hybridpoint.register(tmp_path / "evil.pth", ref, model)
    assert not (tmp_path / "marker").exists()


def test_devices_the_machine_lacks_are_config_errors():
    from hybridpoint.api import resolve_device

    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ConfigError, match="unknown device"):
        resolve_device("gpu-please")
    if torch.cuda.device_count() < 8:
        with pytest.raises(ConfigError, match="cuda:7"):
            hybridpoint.load_model(device="cuda:7")


def test_a_search_success_is_checked_for_rivals_even_when_decisive(tiny_model, monkeypatch):
    """Scripted passes: a failed first pass, then a seed whose raw confidence 0.97 would have ended the search.
    The rival check still runs, finds a distinct fit as good (a symmetric twin) and the answer is ambiguous."""
    from hybridpoint.registration import confidence as C

    src, ref, _ = room_pair(0)
    pts = np.random.default_rng(0).uniform(-2, 2, (200, 3))
    real = search.estimate
    passes = iter([0.0, 100.0, 230.0] + [100.0] * 60)  # each pass's estimate: a turn about z (degrees)
    verdicts = iter([C.Assessment(0.02, False, "weak", {}), C.Assessment(0.97, True, "", {}),
                     C.Assessment(0.96, True, "", {})] + [C.Assessment(0.1, False, "weak", {})] * 60)

    outputs: list = []

    def scripted(*args, **kwargs):
        if not outputs:  # one real pass: the network's outputs, for the result's node fields
            outputs.append(real(*args, **kwargs).out)
        estimate = estimate_at(next(passes), pts)
        estimate.out = outputs[0]
        return estimate

    monkeypatch.setattr(search, "estimate", scripted)
    monkeypatch.setattr(search.Estimate, "composed", lambda self, M: self)  # estimates as scripted
    monkeypatch.setattr(C.Assessor, "assess", lambda self, *a, **k: next(verdicts))
    result = hybridpoint.register(src, ref, tiny_model, rotation_search="auto", refine=None)
    roles = [e["role"] for e in result.search_log]
    assert roles[:2] == ["first", "seed"] and "rival" in roles[2:]
    assert not result.success and result.failure_reason.startswith("ambiguous")
    assert result.num_hypotheses == len(roles) < 48


def _script_failing_passes(monkeypatch, first_degrees: float | None = None) -> None:
    """Every network pass fails ("no agreement") and every verdict is 0, except that with ``first_degrees`` the
    first pass ends at that turn about z (not failed). One real pass supplies the outputs the result needs."""
    from hybridpoint.registration import confidence as C

    real = search.estimate
    outputs: list = []

    def scripted(*args, **kwargs):
        first = not outputs
        if first:
            outputs.append(real(*args, **kwargs))
        out = outputs[0]
        if first and first_degrees is not None:
            estimate = estimate_at(first_degrees, out.src_corr)
            estimate.out = out.out
            return estimate
        return search.Estimate(np.eye(4), out.ref_corr, out.src_corr, out.scores, out.out, "no agreement")

    monkeypatch.setattr(search, "estimate", scripted)
    monkeypatch.setattr(C.Assessor, "assess", lambda self, *a, **k: C.Assessment(0.0, False, "weak", {}))


def test_a_room_search_starts_from_the_plane_frame_hypotheses_and_stops_at_its_budget(tiny_model, monkeypatch):
    """Scripted failing passes on a room pair: the first seed is the best-overlap plane-frame rotation, every
    seed follows the plane hypotheses' order, and a search that never succeeds stops at PLANE_MAX_PASSES."""
    from hybridpoint.registration import rotation_search as rs

    src, ref, _ = room_pair(0)
    _script_failing_passes(monkeypatch)  # failed passes: nothing to follow up
    result = hybridpoint.register(src, ref, tiny_model, rotation_search="auto", refine=None)
    ref_pts, _ = api.prepare_cloud(ref, "ref", tiny_model.cfg)
    src_pts, _ = api.prepare_cloud(src, "src", tiny_model.cfg)
    planes = search.plane_hypotheses(ref_pts, src_pts, tiny_model.cfg, {})
    seeds = [np.asarray(e["rotation"]) for e in result.search_log[1:]]
    assert [e["role"] for e in result.search_log[1:]] == ["seed"] * len(seeds)
    np.testing.assert_allclose(seeds[: len(planes.rotations)], planes.rotations[: len(seeds)], atol=1e-9)
    assert result.num_hypotheses == rs.PLANE_MAX_PASSES and not result.success
    longer = hybridpoint.register(src, ref, tiny_model, rotation_search="auto", refine=None,
                                  max_passes=rs.PLANE_MAX_PASSES + 3)
    assert longer.num_hypotheses == rs.PLANE_MAX_PASSES + 3
    assert [e["rotation"] for e in longer.search_log[:len(seeds) + 1]] == \
        [e["rotation"] for e in result.search_log]  # the same plan, only longer
    assert hybridpoint.register(src, ref, tiny_model, rotation_search="auto", refine=None,
                                max_passes=1).num_hypotheses == 1


def _script_invariant_passes(monkeypatch, confidences: list[float]) -> list[np.ndarray]:
    """Every pass returns the identity (the real first pass's outputs) and the k-th verdict has confidence
    ``confidences[k]``; returns the list that receives each pyramid's source cloud."""
    import hybridpoint.data.pyramid as pyramid
    from hybridpoint.registration import confidence as C

    real_estimate, real_build = search.estimate, pyramid.build_pyramid
    outputs: list = []
    clouds: list[np.ndarray] = []
    verdicts = iter(confidences)

    def scripted(*args, **kwargs):
        if not outputs:
            outputs.append(real_estimate(*args, **kwargs))
        out = outputs[0]
        return search.Estimate(np.eye(4), out.ref_corr, out.src_corr, out.scores, out.out, "")

    def build(clouds_in, *args, **kwargs):
        clouds.append(np.array(clouds_in[1]))
        return real_build(clouds_in, *args, **kwargs)

    def assess(self, *args, **kwargs):
        c = next(verdicts)
        return C.Assessment(c, c >= 0.5, "" if c >= 0.5 else "weak", {})

    monkeypatch.setattr(search, "estimate", scripted)
    monkeypatch.setattr(pyramid, "build_pyramid", build)
    monkeypatch.setattr(C.Assessor, "assess", assess)
    return clouds


def test_a_rotation_invariant_model_searches_over_resampled_sources(monkeypatch):
    """A local-frames model answers the same for the same points turned, so its search registers the source
    turned by each of RESAMPLE_TURNS and voxelised again (a pyramid of its own), and keeps the most confident
    estimate, composed back into the source's frame and held to the search bar."""
    from hybridpoint.model.checkpoint import create_model
    from hybridpoint.registration import confidence as C
    from hybridpoint.registration import rotation_search as rs
    from tests.helpers import tiny_config

    model = create_model(tiny_config().replace(backbone={"local_frames": True}), seed=0).eval()
    src, ref, _ = room_pair(0)
    clouds = _script_invariant_passes(monkeypatch, [0.2, 0.9, 0.4])
    result = hybridpoint.register(src, ref, model, rotation_search="auto", refine=None)
    turns = rs.resample_rotations()
    assert [e["role"] for e in result.search_log] == ["first"] + ["resample"] * len(turns)
    np.testing.assert_allclose([e["rotation"] for e in result.search_log[1:]], turns, atol=1e-12)
    raw, _ = api.model_frame(src, "src", model.cfg)
    center = raw.mean(axis=0)
    M = rs.rotation_about(turns[0], center)
    expected = api.voxelized(np.ascontiguousarray(raw @ turns[0].T + M[:3, 3], dtype=np.float32), model.cfg)
    np.testing.assert_array_equal(clouds[1], expected)  # the turned source, voxelised again
    assert len(clouds[1]) != len(clouds[0]) or not np.allclose(clouds[1], clouds[0])
    np.testing.assert_allclose(result.transformation, M, atol=1e-9)  # identity on the turned source, composed
    np.testing.assert_allclose(result.search_rotation, turns[0], atol=1e-12)
    assert result.success and result.confidence == pytest.approx(0.5 + 0.5 * (0.9 - C.SEARCH_BAR) / (1 - C.SEARCH_BAR))


def test_a_decisive_first_pass_of_an_invariant_model_is_not_resampled(monkeypatch):
    from hybridpoint.model.checkpoint import create_model
    from hybridpoint.registration import rotation_search as rs
    from tests.helpers import tiny_config

    model = create_model(tiny_config().replace(backbone={"local_frames": True}), seed=0).eval()
    src, ref, _ = room_pair(0)
    _script_invariant_passes(monkeypatch, [0.95, 0.3, 0.3, 0.2, 0.3, 0.3, 0.99])
    assert hybridpoint.register(src, ref, model, rotation_search="auto", refine=None).num_hypotheses == 1
    on = hybridpoint.register(src, ref, model, rotation_search="on", refine=None)
    assert on.num_hypotheses == 1 + len(rs.RESAMPLE_TURNS) and on.confidence == pytest.approx(0.3)
    assert hybridpoint.register(src, ref, model, rotation_search="on", refine=None, max_passes=2).num_hypotheses == 2
    assert hybridpoint.register(src, ref, model, rotation_search="off", refine=None).num_hypotheses == 1


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "24"])
def test_max_passes_must_be_a_positive_integer(tiny_model, bad):
    src, ref, _ = room_pair(0)
    with pytest.raises(ConfigError, match="max_passes must be a positive integer"):
        hybridpoint.register(src, ref, tiny_model, max_passes=bad)


def _one_second_a_pass(monkeypatch) -> None:
    """The search clock reads a fake time that each network pass (the scripted ``search.estimate``) moves by 1 s."""

    now, scripted = [0.0], search.estimate

    def timed(*args, **kwargs):
        now[0] += 1.0
        return scripted(*args, **kwargs)

    monkeypatch.setattr(search, "estimate", timed)
    monkeypatch.setattr(search, "_now", lambda: now[0])


def test_a_search_stops_before_a_pass_would_end_past_its_time_limit(tiny_model, monkeypatch):
    """Failing passes of 1 s each: with a 5.5 s limit the fifth pass ends at 5 s and a sixth would end at 6 s, so
    the search stops at 5 passes and the failure says why; without a limit it runs to its pass budget."""
    from hybridpoint.registration import rotation_search as rs

    src, ref, _ = room_pair(0)
    _script_failing_passes(monkeypatch)
    _one_second_a_pass(monkeypatch)
    cut = hybridpoint.register(src, ref, tiny_model, rotation_search="auto", refine=None, search_time_limit=5.5)
    assert cut.num_hypotheses == 5 and not cut.success
    assert cut.failure_reason.endswith("(the search stopped at search_time_limit after 5 passes)")
    whole = hybridpoint.register(src, ref, tiny_model, rotation_search="auto", refine=None)
    assert whole.num_hypotheses == rs.PLANE_MAX_PASSES and "search_time_limit" not in whole.failure_reason
    assert [e["rotation"] for e in whole.search_log[:5]] == [e["rotation"] for e in cut.search_log]
    assert hybridpoint.register(src, ref, tiny_model, rotation_search="auto", refine=None,
                                search_time_limit=0.5).num_hypotheses == 1  # the first pass always runs


def test_a_success_whose_rivals_the_time_limit_left_unchecked_is_not_one(tiny_model, monkeypatch):
    """A failed first pass, then a seed that succeeds: its rival check is what the limit cuts, so the answer is
    returned but not flagged (a symmetric twin may not have been tried)."""
    from hybridpoint.registration import confidence as C

    src, ref, _ = room_pair(0)
    pts = np.random.default_rng(0).uniform(-2, 2, (200, 3))
    real, outputs = search.estimate, []
    passes = iter([0.0, 100.0] + [230.0] * 60)
    verdicts = iter([C.Assessment(0.02, False, "weak", {}), C.Assessment(0.97, True, "", {})]
                    + [C.Assessment(0.1, False, "weak", {})] * 60)

    def scripted(*args, **kwargs):
        if not outputs:
            outputs.append(real(*args, **kwargs).out)
        estimate = estimate_at(next(passes), pts)
        estimate.out = outputs[0]
        return estimate

    monkeypatch.setattr(search, "estimate", scripted)
    monkeypatch.setattr(search.Estimate, "composed", lambda self, M: self)
    monkeypatch.setattr(C.Assessor, "assess", lambda self, *a, **k: next(verdicts))
    _one_second_a_pass(monkeypatch)
    result = hybridpoint.register(src, ref, tiny_model, rotation_search="auto", refine=None, search_time_limit=2.5)
    assert [e["role"] for e in result.search_log] == ["first", "seed"]
    assert not result.success and result.confidence < 0.5 and "rivals were all checked" in result.failure_reason
    np.testing.assert_allclose(result.transformation, result.search_log[1]["transform"], atol=1e-12)  # the seed's


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), float("inf"), True, "5"])
def test_search_time_limit_must_be_a_positive_number_of_seconds(tiny_model, bad):
    src, ref, _ = room_pair(0)
    with pytest.raises(ConfigError, match="search_time_limit must be a number of seconds > 0"):
        hybridpoint.register(src, ref, tiny_model, search_time_limit=bad)


def test_a_yaw_search_tries_the_best_overlapping_turns_first(tiny_model, monkeypatch):
    """Scripted failing passes, yaw space: the seeds are the RANKED_YAW_SEEDS best-overlapping turns about +z,
    then the 45° steps, each tried once."""
    from hybridpoint.registration import rotation_search as rs

    src, ref, _ = room_pair(0)
    _script_failing_passes(monkeypatch)
    result = hybridpoint.register(src, ref, tiny_model, rotation_search="auto", search_space="yaw", refine=None)
    ref_pts, _ = api.prepare_cloud(ref, "ref", tiny_model.cfg)
    src_pts, _ = api.prepare_cloud(src, "src", tiny_model.cfg)
    ranked = search.ranked_yaw_turns(ref_pts, src_pts, tiny_model.cfg, {})[:rs.RANKED_YAW_SEEDS]
    expected = [R for k, R in enumerate(ranked) if rs.relative_rotation_error(R, np.eye(3)) >= 8.0
                and all(rs.relative_rotation_error(R, Q) >= 8.0 for Q in ranked[:k])]
    seeds = [np.asarray(e["rotation"]) for e in result.search_log[1:]]
    assert [e["role"] for e in result.search_log[1:]] == ["seed"] * len(seeds)
    np.testing.assert_allclose(seeds[: len(expected)], expected, atol=1e-9)
    assert all(np.allclose(R[2], [0.0, 0.0, 1.0]) for R in seeds)  # about +z only
    assert len(seeds) > len(expected)  # the 45° steps follow
    assert "yaw_hypotheses" in result.timings


def test_a_first_pass_that_did_not_succeed_waits_behind_the_best_ranked_seed(tiny_model, monkeypatch):
    """Scripted: the first pass ends 100° about z and fails, every later pass fails. With ranked (yaw) seeds the
    search tries the best-ranked turn first and the first pass's follow-up second."""
    from hybridpoint.registration import rotation_search as rs

    src, ref, _ = room_pair(0)
    _script_failing_passes(monkeypatch, first_degrees=100.0)
    ref_pts, _ = api.prepare_cloud(ref, "ref", tiny_model.cfg)
    src_pts, _ = api.prepare_cloud(src, "src", tiny_model.cfg)
    best_ranked = next(R for R in search.ranked_yaw_turns(ref_pts, src_pts, tiny_model.cfg, {})
                       if rs.relative_rotation_error(R, np.eye(3)) >= 8.0)
    result = hybridpoint.register(src, ref, tiny_model, rotation_search="auto", search_space="yaw", refine=None)
    log = result.search_log
    assert [e["role"] for e in log[:3]] == ["first", "seed", "follow-up"]
    np.testing.assert_allclose(log[1]["rotation"], best_ranked, atol=1e-9)
    assert abs(log[2]["angle"] - 100.0) < 1e-6  # the first pass's estimate


def test_search_passes_run_the_backbone_on_the_source_rows_only(tiny_model, monkeypatch):
    """The first pass runs the whole [ref, src] batch (and records the reference's share); every later pass of a
    search runs the source's rows only. The paper's single pass never touches the cache."""
    from hybridpoint.model.backbone import KPConvFPN
    from hybridpoint.registration import rotation_search as rs

    rows: list[int] = []
    real = KPConvFPN._encode_decode

    def spy(self, feats, *args):
        rows.append(len(feats))
        return real(self, feats, *args)

    monkeypatch.setattr(KPConvFPN, "_encode_decode", spy)
    monkeypatch.setattr(rs, "MAX_PASSES", 3)
    monkeypatch.setattr(rs, "PLANE_MAX_PASSES", 3)
    src, ref, _ = room_pair(0)
    n_ref = len(api.prepare_cloud(ref, "ref", tiny_model.cfg)[0])
    n_src = len(api.prepare_cloud(src, "src", tiny_model.cfg)[0])
    result = hybridpoint.register(src, ref, tiny_model, rotation_search="on", refine=None)
    assert result.num_hypotheses == 3
    assert rows == [n_ref + n_src, n_src, n_src]
    rows.clear()
    monkeypatch.setattr(KPConvFPN, "forward_with_reference", None)  # would raise if called
    hybridpoint.register(src, ref, tiny_model, rotation_search=False, refine=None)
    assert rows == [n_ref + n_src]


@pytest.mark.parametrize("mode", ["auto", "on", "off"])
def test_a_degenerate_cloud_fails_without_a_search(tiny_model, mode):
    """A plane against a room: whatever the first pass says, the result is a failure that names the plane, and no
    rotated hypothesis is tried (none could constrain the motions the plane leaves free)."""
    room = room_cloud(0)
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(0, 2, (4000, 2)), rng.normal(scale=0.002, size=4000)]
    result = hybridpoint.register(plane, room, tiny_model, rotation_search=mode, refine=None)
    assert not result.success and result.num_hypotheses == 1
    assert result.failure_reason.startswith("the source cloud on its own leaves a motion unconstrained")
    assert result.diagnostics["source_constraint"] < 0.005


def test_a_refinement_kept_out_is_reported_in_the_result_not_warned(monkeypatch, caplog):
    """A refined fit worse than the model's is a routine outcome: ``result.refinement`` says so (and the
    ``hybridpoint`` logger at INFO); no warning reaches a caller registering pairs in a loop."""
    import logging
    import warnings

    from hybridpoint.registration import refine as R

    real = R.refine

    def worse(src, ref, transform, d, **kwargs):
        out = real(src, ref, transform, d, **kwargs)
        return dataclasses.replace(out, transform=np.asarray(transform, float), accepted=False,
                                   message="gicp refinement kept out: scripted")

    monkeypatch.setattr(R, "refine", worse)
    rng = np.random.default_rng(0)
    ref = rng.uniform(-1, 1, (400, 3))
    T = np.eye(4)
    with warnings.catch_warnings(), caplog.at_level(logging.INFO, logger="hybridpoint"):
        warnings.simplefilter("error")
        fit = api._fit_and_refine(ref, ref, T, ref[:50], ref[:50], 0.05, "gicp", 0.025, 0.1, {})
    assert fit["refinement"]["accepted"] is False and "scripted" in fit["refinement"]["message"]
    assert "kept out: scripted" in caplog.text


def test_a_first_pass_success_with_no_time_left_for_its_rival_check_is_not_flagged(tiny_model, monkeypatch):
    """A first pass that succeeds but is not decisive (0.7) needs its rival check; with no time left for one pass,
    "auto" does not flag it, while "on" judges it on the one pass that ran."""
    from hybridpoint.registration import confidence as C

    src, ref, _ = room_pair(0)
    monkeypatch.setattr(C.Assessor, "assess", lambda self, *a, **k: C.Assessment(0.7, True, "", {}))
    auto = hybridpoint.register(src, ref, tiny_model, rotation_search="auto", refine=None, search_time_limit=1e-3)
    assert auto.num_hypotheses == 1 and not auto.success and "rivals were all checked" in auto.failure_reason
    on = hybridpoint.register(src, ref, tiny_model, rotation_search="on", refine=None, search_time_limit=1e-3)
    assert on.num_hypotheses == 1 and on.success and "plane_hypotheses" not in on.timings
