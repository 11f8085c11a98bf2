"""Synthetic 3DMatch/KITTI-like pair generator: ray caster, sensors, pairs, dataset and exporters.

Small settings keep this fast (fewer frames / azimuth steps); one default-size indoor pair checks counts."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from hybridpoint.data.synthetic import (
    IndoorConfig,
    OutdoorConfig,
    SceneBuilder,
    SyntheticPairDataset,
    export_3dmatch,
    export_kitti,
    make_indoor_pair,
    make_outdoor_pair,
    overlap_ratio,
    raycast,
)
from hybridpoint.data.synthetic.indoor import visible_from
from hybridpoint.data.synthetic.negatives import INDOOR_CASES, OUTDOOR_CASES, negative_pair, negative_pairs
from hybridpoint.data.synthetic.outdoor import render_scan
from hybridpoint.data.synthetic.scenes import grid_barycentre, grid_first, tile_order
from hybridpoint.errors import ConfigError
from hybridpoint.geometry import apply_transform, relative_transform

# Small indoor settings: 80x60 rays per frame, 10 frames, no count window (counts are checked at defaults).
SMALL = dict(num_frames=10, point_range=None)
CLEAN = dict(noise=False, dropout=0.0, edge_dropout=0.0, dark_dropout=0.0)
SMALL_OUT = dict(azimuth_steps=360)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


# ------------------------------------------------------------------------------------------ ray caster


def test_raycast_box_face_and_rotated_box():
    b = SceneBuilder().add_box((5, 0, 0), (2, 2, 2)).add_box((0, 6, 0), (2, 2, 2), yaw=np.pi / 4).build()
    depth, hit = raycast(np.zeros((2, 3)), [[1, 0, 0], [0, 1, 0]], b)
    # axis-aligned face at x = 4; the 45-degree box shows its edge at 6 - sqrt(2)
    np.testing.assert_allclose(depth, [4.0, 6.0 - np.sqrt(2.0)], atol=1e-12)
    assert hit.all()
    # oblique ray onto the face x = 4: t = 4 / cos(angle)
    d = _unit([1.0, 0.2, 0.1])
    depth, _ = raycast(np.zeros((1, 3)), d[None], b)
    np.testing.assert_allclose(depth, [4.0 / d[0]], atol=1e-12)


def test_raycast_inside_box_hits_inner_face():
    room = SceneBuilder().add_box((0, 0, 1.5), (6, 4, 3)).build()
    depth, hit = raycast(np.array([[1.0, 0.0, 1.0]] * 3), [[1, 0, 0], [0, 0, -1], [0, -1, 0]], room)
    np.testing.assert_allclose(depth, [2.0, 1.0, 2.0], atol=1e-12)


def test_raycast_cylinder_side_and_cap():
    s = SceneBuilder().add_cylinder(3.0, 0.0, 0.5, -1.0, 1.0).build()
    o = np.array([[0.0, 0.0, 0.0], [3.0, 0.2, 5.0], [0.0, 0.0, 1.5], [0.0, 0.3, 0.0]])
    d = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    depth, hit = raycast(o, d, s)
    # side at x = 2.5; top cap at z = 1 from z = 5; above the cylinder: miss; off-axis: 3 - sqrt(0.25 - 0.09)
    np.testing.assert_allclose(depth[[0, 1, 3]], [2.5, 4.0, 3.0 - np.sqrt(0.16)], atol=1e-12)
    assert hit.tolist() == [True, True, False, True]


def test_raycast_sphere_and_ellipsoid():
    s = SceneBuilder().add_sphere((0, 0, 10), 2.0).add_ellipsoid((10, 0, 0), (1.0, 3.0, 0.5), yaw=np.pi / 2).build()
    depth, hit = raycast(np.zeros((3, 3)), [[0, 0, 1], [1, 0, 0], _unit([10.0, 0.0, 0.4])], s)
    np.testing.assert_allclose(depth[:2], [8.0, 7.0], atol=1e-12)  # the yawed ellipsoid's 3 m axis is along x
    # off-axis ray: the hit point must satisfy the ellipsoid equation in its (rotated) frame
    p = depth[2] * _unit([10.0, 0.0, 0.4]) - np.array([10.0, 0.0, 0.0])
    assert np.isclose((p[0] / 3.0) ** 2 + (p[1] / 1.0) ** 2 + (p[2] / 0.5) ** 2, 1.0)


def test_raycast_rect_plane_nearest_maxdepth_and_ids():
    b = SceneBuilder()
    b.add_rect((0, 0, 0), (0, 0, 1), (1, 0, 0), np.inf, np.inf)  # ground plane
    b.add_rect((4, 0, 1), (-1, 0, 0), (0, 1, 0), 0.5, 0.5)  # 1 x 1 m panel facing -x
    b.add_box((6, 0, 1), (1, 1, 1))  # behind the panel
    s = b.build()
    o = np.array([[0.0, 0.0, 1.0]] * 4)
    d = np.array([[1.0, 0.0, 0.0], [1.0, 0.7, 0.0], _unit([1.0, 0.0, -1.0]), [0.0, 0.0, 1.0]])
    depth, hit, ids = raycast(o, d, s, return_ids=True)
    # ids: boxes first (0), then rects (1: plane, 2: panel)
    np.testing.assert_allclose(depth[0], 4.0)
    assert ids.tolist() == [2, -1, 1, -1] and hit.tolist() == [True, False, True, False]
    np.testing.assert_allclose(depth[2], np.sqrt(2.0))
    depth, hit = raycast(o, d, s, max_depth=1.0)
    assert not hit.any() and np.isinf(depth).all()


def test_raycast_culling_is_exact():
    """Bundled culling must give the same nearest hits as testing every primitive (bundle of one ray)."""
    rng = np.random.default_rng(3)
    b = SceneBuilder()
    for _ in range(40):
        b.add_box(rng.uniform(-5, 5, 3), rng.uniform(0.1, 2, 3), rng.uniform(0, np.pi))
        b.add_cylinder(*rng.uniform(-5, 5, 2), rng.uniform(0.05, 0.5), *np.sort(rng.uniform(-3, 3, 2)))
        b.add_ellipsoid(rng.uniform(-5, 5, 3), rng.uniform(0.1, 1, 3), rng.uniform(0, np.pi))
        b.add_rect(rng.uniform(-5, 5, 3), rng.normal(size=3), rng.normal(size=3), *rng.uniform(0.1, 1, 2))
    s = b.build()
    h, w = 40, 50
    yaw, pitch = np.meshgrid(np.linspace(-1.2, 1.2, w), np.linspace(-0.8, 0.8, h))
    d = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], -1).reshape(-1, 3)
    d = d[tile_order(h, w)]
    o = np.array([-9.0, 0.0, 0.0]) + rng.normal(0, 0.05, d.shape)
    ref, ref_hit, ref_ids = raycast(o, d, s, bundle_size=1, return_ids=True)
    got, got_hit, got_ids = raycast(o, d, s, bundle_size=64, max_pairs=5000, return_ids=True)
    assert ref_hit.mean() > 0.3  # the test sees a real mix of hits and misses
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(got_ids, ref_ids)


def test_tile_order_is_a_tiled_permutation():
    order = tile_order(10, 13, tile=4)
    assert np.array_equal(np.sort(order), np.arange(130))
    r, c = np.divmod(order[:16], 13)
    assert r.max() < 4 and c.max() < 4  # the first 16 rays are the top-left 4x4 tile


def test_grid_first_and_barycentre():
    p = np.array([[0.01, 0.01, 0.01], [0.02, 0.0, 0.0], [0.03, 0.0, 0.0], [0.012, 0.02, 0.001], [0.06, 0.0, 0.0]])
    assert grid_first(p, 0.025).tolist() == [0, 2, 4]  # cells (0,0,0) (1,0,0) (2,0,0): first member each
    bary = grid_barycentre(p, 0.025)
    np.testing.assert_allclose(bary[0], p[[0, 1, 3]].mean(0))
    assert len(bary) == 3


def test_overlap_ratio_min_of_both_sides():
    ref = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    src = np.array([[0.0, 0, 0], [1.0, 0, 0], [9.0, 0, 0]]) - [0.0, 0.0, 0.01]  # src -> ref: shift +1 cm in z
    shift = np.eye(4)
    shift[2, 3] = 0.01
    # src side: 2 of 3 have a partner within 3.75 cm; ref side: 2 of 4 -> min = 0.5
    assert overlap_ratio(ref, src, shift, 0.0375) == 0.5
    assert overlap_ratio(ref, src, np.eye(4), 0.005) == 0.0  # without the transform nothing is within 5 mm


# ----------------------------------------------------------------------------------------------- indoor


@pytest.fixture(scope="module")
def clean_indoor():
    return make_indoor_pair(11, config=IndoorConfig(**SMALL, **CLEAN))


def test_indoor_gt_maps_src_onto_ref_surfaces(clean_indoor):
    """Noise-free: src points that the ref trajectory sees must land (under GT) within 5 cm of a ref point
    (>= 90 %; the rest sit at the ref's depth limit or behind grazing edges). A 10 cm / 3 deg error fails."""
    p = clean_indoor
    cfg = IndoorConfig(**SMALL, **CLEAN)
    src_world = apply_transform(p.src_points, p.meta["pose_src"])
    vis = visible_from(p.meta["scene"], src_world, p.meta["poses_ref"], cfg, tol=0.01)
    assert vis.sum() > 1000
    tree = cKDTree(p.ref_points)
    d_gt, _ = tree.query(apply_transform(p.src_points[vis], p.transform))
    assert (d_gt < 0.05).mean() >= 0.9
    c, s = np.cos(np.radians(3)), np.sin(np.radians(3))
    wrong = p.transform @ np.array([[c, -s, 0, 0.1], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    d_bad, _ = tree.query(apply_transform(p.src_points[vis], wrong))
    assert (d_bad < 0.05).mean() < 0.7


def test_indoor_pair_conventions(clean_indoor):
    p = clean_indoor
    assert p.ref_points.dtype == np.float32 and p.src_points.dtype == np.float32
    assert p.transform.dtype == np.float64 and p.transform.shape == (4, 4)
    np.testing.assert_allclose(p.transform, relative_transform(p.meta["pose_ref"], p.meta["pose_src"]), atol=0)
    np.testing.assert_allclose(p.transform[:3, :3] @ p.transform[:3, :3].T, np.eye(3), atol=1e-12)
    # each fragment is in its own first-camera frame: depth (camera z) positive, within the sensor range
    assert p.ref_points[:, 2].min() > 0.25 and p.ref_points[:, 2].max() < 4.1
    # the stored overlap is the documented ratio
    assert p.overlap == pytest.approx(overlap_ratio(p.ref_points, p.src_points, p.transform, 0.0375), abs=1e-12)


@pytest.mark.parametrize("overlap_range", [(0.3, 1.0), (0.1, 0.3)])
def test_indoor_overlap_in_requested_range(overlap_range):
    p = make_indoor_pair(5, overlap_range=overlap_range, config=IndoorConfig(**SMALL))
    assert overlap_range[0] <= p.overlap <= overlap_range[1]
    assert p.overlap == pytest.approx(overlap_ratio(p.ref_points, p.src_points, p.transform, 0.0375), abs=1e-12)


def test_indoor_deterministic_by_seed():
    cfg = IndoorConfig(**SMALL)
    a, b, c = make_indoor_pair(3, config=cfg), make_indoor_pair(3, config=cfg), make_indoor_pair(4, config=cfg)
    assert np.array_equal(a.ref_points, b.ref_points) and np.array_equal(a.src_points, b.src_points)
    assert np.array_equal(a.transform, b.transform) and a.overlap == b.overlap
    assert a.ref_points.shape != c.ref_points.shape or not np.array_equal(a.ref_points, c.ref_points)


def test_indoor_default_point_counts():
    """One default-size pair (640x480 / 8, 30 frames): both fragments in 3DMatch's 15k-30k range, on the 2.5 cm
    grid (at most one point per cell)."""
    p = make_indoor_pair(0)
    for pts in (p.ref_points, p.src_points):
        assert 15000 <= len(pts) <= 30000
        assert len(grid_first(pts.astype(np.float64), 0.025)) >= 0.99 * len(pts)  # float32 rounding at cell borders
    assert 0.3 <= p.overlap <= 1.0


def test_indoor_barycentre_grid_mode():
    p = make_indoor_pair(2, config=IndoorConfig(**SMALL, grid="barycentre"))
    cells = np.floor(p.ref_points.astype(np.float64) / 0.025)
    assert len(np.unique(cells, axis=0)) >= 0.99 * len(p.ref_points)  # one barycentre per cell
    with pytest.raises(ConfigError, match="grid mode"):
        make_indoor_pair(2, config=IndoorConfig(**SMALL, grid="median"))


def test_indoor_rejects_bad_overlap_range():
    with pytest.raises(ConfigError, match="overlap_range"):
        make_indoor_pair(0, overlap_range=(0.5, 0.2))


# ---------------------------------------------------------------------------------------------- outdoor


@pytest.fixture(scope="module")
def outdoor_pair():
    return make_outdoor_pair(2, config=OutdoorConfig(**SMALL_OUT))


def test_outdoor_pair_distance_and_conventions(outdoor_pair):
    p = outdoor_pair
    assert np.linalg.norm(p.transform[:3, 3]) >= 10.0
    assert p.ref_points.dtype == np.float32 and len(p.ref_points) > 1000 and len(p.src_points) > 1000
    np.testing.assert_allclose(p.transform, relative_transform(p.meta["pose_ref"], p.meta["pose_src"]), atol=0)
    # sensor 1.73 m above the ground: the ground voxels within 8 m lie ~1.73 m below it (tolerance: the
    # scan's tilt of <= 0.5 deg moves the ground by <= 7 cm there; voxel barycentres stay on the plane)
    near = np.linalg.norm(p.ref_points[:, :2], axis=1) < 8.0
    assert np.percentile(p.ref_points[near, 2], 5) == pytest.approx(-1.73, abs=0.1)
    assert np.linalg.norm(p.ref_points, axis=1).max() <= 80.0 + 0.2  # range limit (+ noise and voxel averaging)


def test_outdoor_gt_maps_src_onto_surfaces_seen_by_ref(outdoor_pair):
    """Raw noise-free src returns mapped by GT into the ref frame never float in free space seen by the ref
    LiDAR: a ray from the ref sensor towards each such point stops at it (visible) or before it (occluded),
    never beyond (1 mm float tolerance). A 0.5 m error puts many points in free space."""
    p = outdoor_pair
    cfg = OutdoorConfig(**SMALL_OUT, noise=False)
    scene, pose_ref = p.meta["scene"], p.meta["pose_ref"]
    raw_src = render_scan(scene, p.meta["pose_src"], cfg, np.random.default_rng(0))

    def free_space_fraction(transform):
        world = apply_transform(apply_transform(raw_src, transform), pose_ref)
        delta = world - pose_ref[:3, 3]
        dist = np.linalg.norm(delta, axis=1)
        depth, _ = raycast(np.broadcast_to(pose_ref[:3, 3], delta.shape), delta, scene)
        return np.mean(depth > dist + 1e-3), np.mean(np.abs(depth - dist) < 1e-3)

    bad, on_surface = free_space_fraction(p.transform)
    assert bad == 0.0 and on_surface > 0.5
    wrong = p.transform.copy()
    wrong[:3, 3] += [0.5, 0.0, 0.0]
    assert free_space_fraction(wrong)[0] > 0.05


def test_outdoor_deterministic_by_seed(outdoor_pair):
    again = make_outdoor_pair(2, config=OutdoorConfig(**SMALL_OUT))
    assert np.array_equal(again.ref_points, outdoor_pair.ref_points)
    assert np.array_equal(again.src_points, outdoor_pair.src_points)
    assert np.array_equal(again.transform, outdoor_pair.transform)


# ---------------------------------------------------------------------------------------- dataset, export


def test_dataset_items_and_cache(tmp_path):
    ds = SyntheticPairDataset("outdoor", num_pairs=2, seed=7, cache_dir=tmp_path, config=OutdoorConfig(**SMALL_OUT))
    assert len(ds) == 2
    item = ds[1]
    assert set(item) == {"ref_points", "src_points", "transform", "overlap", "index"} and item["index"] == 1
    assert item["ref_points"].dtype == np.float32 and item["transform"].shape == (4, 4)
    assert len(list(tmp_path.glob("*.npz"))) == 1
    cached = SyntheticPairDataset("outdoor", num_pairs=2, seed=7, cache_dir=tmp_path, config=OutdoorConfig(**SMALL_OUT))
    again = cached[-1]
    assert cached.pair(1).meta.get("cached") is True
    for key in ("ref_points", "src_points", "transform"):
        assert np.array_equal(again[key], item[key])
    assert again["overlap"] == item["overlap"]
    with pytest.raises(IndexError):
        ds[2]
    with pytest.raises(ConfigError, match="kind"):
        SyntheticPairDataset("forest")
    with pytest.raises(ConfigError, match="OutdoorConfig"):
        SyntheticPairDataset("outdoor", config=IndoorConfig())


def test_export_3dmatch_round_trip(tmp_path):
    cfg = IndoorConfig(**SMALL)
    meta_path = export_3dmatch(tmp_path, num_pairs=2, seed=1, config=cfg)
    entries = pickle.load(open(meta_path, "rb"))
    assert meta_path == tmp_path / "metadata" / "train.pkl" and len(entries) == 2
    ds = SyntheticPairDataset("indoor", 2, seed=1, config=cfg)
    for i, e in enumerate(entries):
        assert set(e) == {"scene_name", "frag_id0", "frag_id1", "overlap", "pcd0", "pcd1", "rotation", "translation"}
        ref = torch.load(tmp_path / "data" / e["pcd0"], weights_only=False)
        src = torch.load(tmp_path / "data" / e["pcd1"], weights_only=False)
        assert isinstance(ref, np.ndarray) and ref.dtype == np.float64 and ref.shape[1] == 3
        assert e["pcd0"].startswith(f"train/{e['scene_name']}/cloud_bin_")
        item = ds[i]
        np.testing.assert_array_equal(ref, item["ref_points"].astype(np.float64))
        np.testing.assert_array_equal(src, item["src_points"].astype(np.float64))
        np.testing.assert_array_equal(e["rotation"], item["transform"][:3, :3])
        np.testing.assert_array_equal(e["translation"], item["transform"][:3, 3])
        assert e["overlap"] == item["overlap"]


def test_export_kitti_round_trip(tmp_path):
    cfg = OutdoorConfig(**SMALL_OUT)
    meta_path = export_kitti(tmp_path, num_pairs=1, seed=2, split="val", config=cfg)
    (e,) = pickle.load(open(meta_path, "rb"))
    assert set(e) == {"seq_id", "frame0", "frame1", "transform", "pcd0", "pcd1"}
    assert e["pcd0"] == "downsampled/100/000001.npy" and e["pcd1"] == "downsampled/100/000000.npy"
    item = SyntheticPairDataset("outdoor", 1, seed=2, config=cfg)[0]
    np.testing.assert_array_equal(np.load(tmp_path / e["pcd0"]), item["ref_points"])
    np.testing.assert_array_equal(np.load(tmp_path / e["pcd1"]), item["src_points"])
    np.testing.assert_array_equal(e["transform"], item["transform"])


# -------------------------------------------------------------------------------------------- negatives


@pytest.fixture(scope="module")
def indoor_negatives():
    return list(negative_pairs("indoor", len(INDOOR_CASES), seed=4, config=IndoorConfig(**SMALL)))


@pytest.fixture(scope="module")
def outdoor_negatives():
    return list(negative_pairs("outdoor", len(OUTDOOR_CASES), seed=4, config=OutdoorConfig(**SMALL_OUT)))


@pytest.mark.parametrize("which", ["indoor", "outdoor"])
def test_negatives_every_case_once_with_valid_clouds(which, indoor_negatives, outdoor_negatives):
    pairs, cases = (indoor_negatives, INDOOR_CASES) if which == "indoor" else (outdoor_negatives, OUTDOOR_CASES)
    assert [p["case"] for p in pairs] == list(cases)
    assert [p["name"] for p in pairs] == [f"{c}-{i:03d}" for i, c in enumerate(cases)]
    for p in pairs:
        for key in ("ref_points", "src_points"):
            pts = p[key]
            assert pts.dtype == np.float64 and pts.ndim == 2 and pts.shape[1] == 3 and len(pts) > 500, p["name"]
            assert np.isfinite(pts).all()
        assert (p["transform"] is None) == (p["case"] != "halves")


def test_negatives_indoor_shapes_have_scan_density(indoor_negatives):
    """The analytic shapes sit on ~2.5 cm spacing with 10-25k points (the lines: thin rods, fewer)."""
    for p in indoor_negatives:
        if p["case"] not in ("planes", "spheres"):
            continue
        for pts in (p["ref_points"], p["src_points"]):
            assert 10000 <= len(pts) <= 25000, p["name"]
            spacing = np.median(cKDTree(pts).query(pts, k=2)[0][:, 1])
            assert 0.01 < spacing < 0.035, (p["name"], spacing)
    planes = indoor_negatives[INDOOR_CASES.index("planes")]
    assert len(planes["ref_points"]) < len(planes["src_points"])  # different sizes


def test_negatives_outdoor_scans_are_lidar_like(outdoor_negatives):
    for p in outdoor_negatives:
        for pts in (p["ref_points"], p["src_points"]):
            extent = pts.max(0) - pts.min(0)
            assert extent[:2].max() > 30.0 and extent[2] < 20.0, p["name"]  # wide, flat, gravity-aligned
            spacing = np.median(cKDTree(pts).query(pts, k=2)[0][:, 1])
            assert 0.1 < spacing < 0.6, (p["name"], spacing)  # barycentres of the 0.3 m grid


@pytest.mark.parametrize("which, gap", [("indoor", 0.3), ("outdoor", 3.0)])
def test_negative_halves_do_not_overlap(which, gap, indoor_negatives, outdoor_negatives):
    """Under their true placement the halves are at least the cut gap apart, yet adjacent (one scene)."""
    pairs = indoor_negatives if which == "indoor" else outdoor_negatives
    (p,) = [p for p in pairs if p["case"] == "halves"]
    moved = apply_transform(p["src_points"], p["transform"])
    d, _ = cKDTree(p["ref_points"]).query(moved)
    assert d.min() >= gap - 1e-9
    assert d.min() < gap + (0.2 if which == "indoor" else 2.0)
    # and not trivially placed: the src half is in a frame of its own
    assert np.abs(p["transform"] - np.eye(4)).max() > 0.1


def test_negatives_deterministic_by_seed(indoor_negatives):
    again = list(negative_pairs("indoor", len(INDOOR_CASES), seed=4, config=IndoorConfig(**SMALL)))
    other = list(negative_pairs("indoor", 3, seed=5))
    for a, b in zip(indoor_negatives, again):
        assert a["name"] == b["name"]
        assert np.array_equal(a["ref_points"], b["ref_points"]) and np.array_equal(a["src_points"], b["src_points"])
    for a, c in zip(indoor_negatives, other):
        assert a["ref_points"].shape != c["ref_points"].shape or not np.array_equal(a["ref_points"], c["ref_points"])
    # pair i does not depend on how many are drawn, nor on the pairs before it
    assert np.array_equal(list(negative_pairs("indoor", 1, seed=5))[0]["src_points"], other[0]["src_points"])
    assert np.array_equal(negative_pair("indoor", 2, seed=5)["ref_points"], other[2]["ref_points"])


def test_negatives_reject_bad_arguments():
    with pytest.raises(ConfigError, match="kind"):
        list(negative_pairs("forest", 1))
    with pytest.raises(ConfigError, match=">= 0"):
        list(negative_pairs("indoor", -1))
    with pytest.raises(ConfigError, match="OutdoorConfig"):
        list(negative_pairs("outdoor", 1, config=IndoorConfig()))
    with pytest.raises(ConfigError, match="index"):
        negative_pair("indoor", -1)
