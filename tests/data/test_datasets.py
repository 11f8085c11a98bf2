"""Pair datasets on synthetic files written in the 3DMatch / KITTI / CSV formats, and on the real 3DMatch mini set.

Tolerances: transforms are stored in float64 and returned in float32, so comparisons use atol 1e-6 (float32
resolution at unit scale); point residuals after an augmentation use atol 1e-4 m (float32 coordinates of
~1-30 m clouds rounded once, ~1e-6 relative).
"""

from __future__ import annotations

import importlib.util
import logging
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from hybridpoint.config import get_config
from hybridpoint.data.collate import collate_pairs
from hybridpoint.data.datasets import (
    KittiDataset,
    PairsCSVDataset,
    SkippedSample,
    ThreeDMatchDataset,
)
from hybridpoint.data.kitti import FCGF_VELO_TO_CAM, build_kitti_pairs, voxel_downsample_open3d
from hybridpoint.errors import FileFormatError, PointCloudError
from tests.conftest import DATA, require

TINY_LIMITS = [20, 20, 20, 20]


# ------------------------------------------------------------------------------------ synthetic scenes


def _box_surface(lo: np.ndarray, hi: np.ndarray, step: float) -> np.ndarray:
    """Points on the six faces of an axis-aligned box on a ``step`` grid, (N, 3) float64."""
    faces = []
    for ax in range(3):
        u, v = [a for a in range(3) if a != ax]
        U, V = np.meshgrid(np.arange(lo[u], hi[u], step), np.arange(lo[v], hi[v], step), indexing="ij")
        for c in (lo[ax], hi[ax]):
            P = np.empty((U.size, 3))
            P[:, u], P[:, v], P[:, ax] = U.ravel(), V.ravel(), c
            faces.append(P)
    return np.concatenate(faces)


def synthetic_scene(rng: np.random.Generator, boxes: int = 4) -> np.ndarray:
    """A few random boxes' surfaces sampled at 2.5 cm (corners give salient points), (N, 3) float64."""
    parts = []
    for _ in range(boxes):
        lo = rng.uniform(-0.6, 0.4, 3)
        parts.append(_box_surface(lo, lo + rng.uniform(0.15, 0.5, 3), 0.025))
    return np.concatenate(parts)


def synthetic_pair(seed: int, n: int = 2000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two independent noisy samplings of one scene; src moved by a random rigid motion.

    Returns ``ref (n, 3), src (n, 3)`` float64 and ``T`` (4, 4) with ``ref ≈ R @ src + t``.
    """
    rng = np.random.default_rng(seed)
    scene = synthetic_scene(rng)
    ref = scene[rng.permutation(len(scene))[:n]] + rng.normal(0, 0.002, (n, 3))
    src_world = scene[rng.permutation(len(scene))[:n]] + rng.normal(0, 0.002, (n, 3))
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.uniform(-0.5, 0.5, 3)
    src = (src_world - T[:3, 3]) @ T[:3, :3]  # so that src_world = R @ src + t
    return ref, src, T


def write_3dmatch(root: Path, pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]], split: str = "train") -> Path:
    """Write pairs as 3DMatch fragments (torch.save'd float64 arrays) + a GeoTransformer metadata pickle."""
    scene = root / "data" / split / "synthetic-scene"
    scene.mkdir(parents=True, exist_ok=True)
    entries = []
    for i, (ref, src, T) in enumerate(pairs):
        torch.save(ref, scene / f"cloud_bin_{2 * i}.pth")
        torch.save(src, scene / f"cloud_bin_{2 * i + 1}.pth")
        entries.append({"scene_name": "synthetic-scene", "frag_id0": 2 * i, "frag_id1": 2 * i + 1, "overlap": 0.9,
                        "pcd0": f"{split}/synthetic-scene/cloud_bin_{2 * i}.pth",
                        "pcd1": f"{split}/synthetic-scene/cloud_bin_{2 * i + 1}.pth",
                        "rotation": T[:3, :3].copy(), "translation": T[:3, 3].copy()})
    (root / "metadata").mkdir(exist_ok=True)
    with open(root / "metadata" / f"{split}.pkl", "wb") as f:
        pickle.dump(entries, f)
    return root


def tiny_config(**overrides):
    return get_config("3dmatch", pyramid={"neighbor_limits": TINY_LIMITS}, **overrides)


def _residual(sample: dict) -> float:
    T = sample["transform"].astype(np.float64)
    moved = sample["src_points"] @ T[:3, :3].T + T[:3, 3]
    return float(np.abs(moved - sample["ref_points"]).max())


@pytest.fixture
def exact_pair_root(tmp_path):
    """One pair whose src is exactly T^-1 of ref (same points), so residuals of augmented samples are 0."""
    ref, _, T = synthetic_pair(3, 1500)
    src = (ref - T[:3, 3]) @ T[:3, :3]
    return write_3dmatch(tmp_path, [(ref, src, T)])


# ------------------------------------------------------------------------------------------- 3DMatch


def test_3dmatch_reads_metadata_and_fragments(tmp_path):
    pairs = [synthetic_pair(s, 1200) for s in (1, 2)]
    root = write_3dmatch(tmp_path, pairs)
    ds = ThreeDMatchDataset(root, split="train", config=tiny_config())
    assert len(ds) == 2
    s = ds[1]
    assert s["ref_points"].dtype == np.float32 and s["transform"].dtype == np.float32
    np.testing.assert_array_equal(s["ref_points"], pairs[1][0].astype(np.float32))
    np.testing.assert_array_equal(s["src_points"], pairs[1][1].astype(np.float32))
    np.testing.assert_allclose(s["transform"], pairs[1][2], atol=1e-6)
    assert s["meta"]["frag_id0"] == 2 and s["meta"]["scene_name"] == "synthetic-scene"
    assert s["meta"]["ref_path"].endswith("cloud_bin_2.pth")
    # the metadata argument may also be a split name or a path
    assert len(ThreeDMatchDataset(root, "train", config=tiny_config())) == 2
    assert len(ThreeDMatchDataset(root, root / "metadata" / "train.pkl", config=tiny_config())) == 2


def test_3dmatch_augmentation_keeps_the_transform_consistent(exact_pair_root):
    cfg = tiny_config(train={"augmentation_noise": 0.0, "point_limit": None})
    ds = ThreeDMatchDataset(exact_pair_root, split="train", config=cfg, augment=True, seed=5)
    plain = ThreeDMatchDataset(exact_pair_root, split="train", config=cfg)[0]
    rotated_ref = rotated_src = 0
    for epoch in range(12):
        s = ds[(0, epoch)]
        assert _residual(s) < 1e-4  # ref == T @ src still holds after rotating one cloud
        R = s["transform"][:3, :3].astype(np.float64)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        ref_same = np.allclose(s["ref_points"], plain["ref_points"], atol=1e-5)
        src_same = np.allclose(s["src_points"], plain["src_points"], atol=1e-5)
        assert ref_same != src_same  # exactly one cloud is rotated
        rotated_ref += src_same
        rotated_src += ref_same
    assert rotated_ref and rotated_src  # both branches of the coin flip occur
    # seeded per (seed, epoch, index): reproducible, and different across epochs
    np.testing.assert_array_equal(ds[(0, 3)]["ref_points"], ds[(0, 3)]["ref_points"])
    assert not np.array_equal(ds[(0, 3)]["transform"], ds[(0, 4)]["transform"])


def test_3dmatch_noise_and_point_limit(exact_pair_root):
    cfg = tiny_config(train={"augmentation_rotation": 0.0, "augmentation_noise": 0.005, "point_limit": None})
    plain = ThreeDMatchDataset(exact_pair_root, config=cfg)[0]
    s = ThreeDMatchDataset(exact_pair_root, config=cfg, augment=True)[(0, 1)]
    noise = s["ref_points"].astype(np.float64) - plain["ref_points"]
    assert np.abs(noise).max() <= 0.0025 + 1e-6  # uniform (rand - 0.5) * 0.005
    assert np.abs(noise).max() > 0.0024 and abs(noise.mean()) < 2e-4
    np.testing.assert_allclose(s["transform"], plain["transform"], atol=1e-7)  # no rotation: T unchanged
    limited = ThreeDMatchDataset(exact_pair_root, config=cfg.replace(train={"point_limit": 500}), augment=True)
    s = limited[(0, 0)]
    assert len(s["ref_points"]) == 500 and len(s["src_points"]) == 500
    # a random subset of the file's points (noise aside)
    dist, _ = cKDTree(plain["ref_points"]).query(s["ref_points"])
    assert dist.max() < 0.0025 * np.sqrt(3) + 1e-6
    # the point limit is a training-time (augment) operation only
    unlimited = ThreeDMatchDataset(exact_pair_root, config=cfg.replace(train={"point_limit": 500}))
    assert len(unlimited[0]["ref_points"]) == 1500


def test_bad_samples_are_skipped_with_a_warning_naming_the_file(tmp_path, caplog):
    pairs = [synthetic_pair(s, 1000) for s in range(3)]
    pairs[1] = (np.full((1000, 3), np.nan), pairs[1][1], pairs[1][2])
    pairs[2] = (pairs[2][0][:10], pairs[2][1], pairs[2][2])
    root = write_3dmatch(tmp_path, pairs)
    corrupt = root / "data" / "train" / "synthetic-scene" / "cloud_bin_1.pth"
    corrupt.write_bytes(b"\x80\x02not a torch file at all")
    ds = ThreeDMatchDataset(root, config=tiny_config())
    with caplog.at_level(logging.WARNING, logger="hybridpoint.data"):
        samples = [ds[i] for i in range(3)]
    assert all(isinstance(s, SkippedSample) for s in samples)
    text = caplog.text
    assert "cloud_bin_1.pth" in text and "cloud_bin_2.pth" in text and "cloud_bin_4.pth" in text
    assert "NaN" in samples[1].reason and "at least" in samples[2].reason
    ds.skip_bad = False
    with pytest.raises(FileFormatError, match="cloud_bin_1.pth"):
        ds[0]
    with pytest.raises(PointCloudError, match="NaN"):
        ds[1]


def test_missing_or_malformed_metadata(tmp_path):
    with pytest.raises(FileFormatError, match="metadata file not found"):
        ThreeDMatchDataset(tmp_path, split="train")
    (tmp_path / "metadata").mkdir()
    (tmp_path / "metadata" / "train.pkl").write_bytes(b"garbage")
    with pytest.raises(FileFormatError, match="not a readable metadata pickle"):
        ThreeDMatchDataset(tmp_path, split="train")
    with open(tmp_path / "metadata" / "train.pkl", "wb") as f:
        pickle.dump([{"pcd0": "a.pth"}], f)
    with pytest.raises(FileFormatError, match="entry 0 lacks pcd1"):
        ThreeDMatchDataset(tmp_path, split="train")


# ------------------------------------------------------------------------------------------- collate


def test_collate_stacks_pairs_and_drops_bad_samples(tmp_path):
    pairs = [synthetic_pair(s, 1500) for s in (1, 2)]
    ds = ThreeDMatchDataset(write_3dmatch(tmp_path, pairs), config=tiny_config())
    cfg = tiny_config()
    out = collate_pairs([ds[0], SkippedSample(7, "cloud_bin_9.pth: broken"), ds[1]], cfg, TINY_LIMITS)
    batch = out["batch"]
    assert batch["lengths"][0].tolist() == [1500, 1500, 1500, 1500]  # [ref0, src0, ref1, src1]
    assert len(batch["points"]) == cfg.pyramid.num_stages and batch["num_salient"].shape == (4,)
    assert batch["neighbors"][0].shape[1] <= TINY_LIMITS[0]
    assert len(out["transforms"]) == 2 and out["transforms"][1].dtype == torch.float32
    np.testing.assert_allclose(out["transforms"][1].numpy(), pairs[1][2], atol=1e-6)
    assert out["skipped"] == ["cloud_bin_9.pth: broken"] and out["metas"][0]["index"] == 0
    # a pair too small for the pyramid is dropped from the batch, the rest survives
    tiny = {"ref_points": np.zeros((3, 3), np.float32) + [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
            "src_points": np.eye(3, dtype=np.float32), "transform": np.eye(4, dtype=np.float32),
            "meta": {"ref_path": "tiny_ref.ply", "src_path": "tiny_src.ply"}}
    out = collate_pairs([tiny, ds[0]], cfg, TINY_LIMITS)
    assert out["batch"]["lengths"][0].tolist() == [1500, 1500] and "tiny_ref.ply" in out["skipped"][0]
    assert collate_pairs([SkippedSample(0, "x")], cfg, TINY_LIMITS)["batch"] is None


# ------------------------------------------------------------------------------------------------ KITTI


def test_kitti_format_and_augmentation(tmp_path):
    rng = np.random.default_rng(0)
    ref = rng.uniform(-30, 30, (2000, 3))
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 0.1).as_matrix()
    T[:3, 3] = [-9.1, 0.2, 0.03]
    src = (ref - T[:3, 3]) @ T[:3, :3]
    (tmp_path / "downsampled" / "00").mkdir(parents=True)
    np.save(tmp_path / "downsampled/00/000011.npy", ref.astype(np.float32))
    np.save(tmp_path / "downsampled/00/000000.npy", src.astype(np.float32))
    (tmp_path / "metadata").mkdir()
    with open(tmp_path / "metadata" / "train.pkl", "wb") as f:
        pickle.dump([{"seq_id": 0, "frame0": np.int64(11), "frame1": 0, "transform": T,
                      "pcd0": "downsampled/00/000011.npy", "pcd1": "downsampled/00/000000.npy"}], f)
    ds = KittiDataset(tmp_path, "train")
    s = ds[0]
    assert s["meta"]["frame0"] == 11 and isinstance(s["meta"]["frame0"], int)
    assert _residual(s) < 1e-4
    cfg = get_config("kitti", train={"augmentation_noise": 0.0})
    aug = KittiDataset(tmp_path, tmp_path / "metadata" / "train.pkl", cfg, augment=True)
    scales = []
    for epoch in range(4):
        a = aug[(0, epoch)]
        assert _residual(a) < 2e-4  # scale + independent shifts are folded into the transform
        span = lambda x: np.linalg.norm(np.diff(x["ref_points"][:2], axis=0))  # noqa: E731
        scale = span(a) / span(s)
        assert 0.8 - 1e-4 <= scale <= 1.2 + 1e-4
        shift = a["ref_points"].mean(0) - scale * s["ref_points"].mean(0)
        assert np.abs(shift).max() <= 2.0 + 1e-3
        scales.append(scale)
    assert np.ptp(scales) > 0.01


def _write_velodyne(folder: Path, world: np.ndarray, poses: np.ndarray, velo_to_cam: np.ndarray) -> None:
    folder.mkdir(parents=True)
    for i, P in enumerate(poses):
        to_velo = np.linalg.inv(P @ velo_to_cam)
        pts = world @ to_velo[:3, :3].T + to_velo[:3, 3]
        scan = np.hstack([pts, np.ones((len(pts), 1))]).astype(np.float32)
        scan.tofile(folder / f"{i:06d}.bin")


def test_build_kitti_pairs(tmp_path, caplog):

    rng = np.random.default_rng(1)
    world = rng.uniform([-20, -3, -20], [20, 3, 60], (3000, 3))  # camera frame: z forward, y down
    poses = np.tile(np.eye(4), (30, 1, 1))
    poses[:, 2, 3] = np.arange(30) * 1.0  # 1 m per frame along the camera's z
    poses[:, :3, :3] = [Rotation.from_euler("y", 0.01 * i).as_matrix() for i in range(30)]
    velo = tmp_path / "sequences" / "05" / "velodyne"
    _write_velodyne(velo, world, poses, FCGF_VELO_TO_CAM)
    poses_txt = tmp_path / "05.txt"
    np.savetxt(poses_txt, poses[:, :3, :].reshape(30, 12))
    with caplog.at_level(logging.WARNING, logger="hybridpoint.data"):
        pkl = build_kitti_pairs(velo, poses_txt, tmp_path / "kitti", voxel=0.3, icp="auto")
    if importlib.util.find_spec("open3d") is None:  # without open3d the transforms are raw odometry, said so
        assert "without the reference's ICP refinement" in caplog.text
    entries = pickle.load(open(pkl, "rb"))
    # FCGF's rule: from frame c, the frame before the first one > 10 m away (11 m): c + 10; then restart at c + 11
    assert [(e["frame1"], e["frame0"]) for e in entries] == [(0, 10), (11, 21)]
    assert entries[0]["pcd0"] == "downsampled/05/000010.npy" and entries[0]["seq_id"] == 5
    for e in entries:  # transform maps the raw scan of frame1 onto the raw scan of frame0 (same world points)
        src = np.fromfile(velo / f"{e['frame1']:06d}.bin", np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        ref = np.fromfile(velo / f"{e['frame0']:06d}.bin", np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        T = e["transform"]
        np.testing.assert_allclose(src @ T[:3, :3].T + T[:3, 3], ref, atol=1e-4)
    down = np.load(tmp_path / "kitti" / "downsampled" / "05" / "000010.npy")
    raw = np.fromfile(velo / "000010.bin", np.float32).reshape(-1, 4)[:, :3]
    np.testing.assert_allclose(down, voxel_downsample_open3d(raw, 0.3), atol=1e-5)
    s = KittiDataset(tmp_path / "kitti", pkl)[1]
    assert len(s["ref_points"]) == len(np.load(tmp_path / "kitti" / "downsampled" / "05" / "000021.npy"))


def test_voxel_downsample_open3d_by_hand():
    # grid anchored at min - v/2 = (-0.15, -0.15, -0.15): cells [-0.15, 0.15) and [0.15, 0.45) along x
    pts = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.4, 0, 0]])
    np.testing.assert_allclose(voxel_downsample_open3d(pts, 0.3), [[0.05, 0, 0], [0.3, 0, 0]])


# -------------------------------------------------------------------------------------------------- CSV


def test_pairs_csv(tmp_path):
    ref, src, T = synthetic_pair(4, 800)
    (tmp_path / "clouds").mkdir()
    np.save(tmp_path / "clouds" / "ref.npy", ref)
    np.save(tmp_path / "clouds" / "src.npy", src)
    np.savetxt(tmp_path / "clouds" / "T.txt", T, fmt="%.10f")
    numbers = " ".join(f"{x:.12g}" for x in T.ravel())
    columns = ",".join(f"{x:.12g}" for x in T.ravel())
    (tmp_path / "pairs.csv").write_text(
        "ref,src,transform\n"
        "clouds/ref.npy,clouds/src.npy,clouds/T.txt\n"
        f"clouds/ref.npy,clouds/src.npy,{numbers}\n"
        f"clouds/ref.npy,clouds/src.npy,{columns}\n"
        "clouds/ref.npy,clouds/src.npy\n")
    ds = PairsCSVDataset(tmp_path / "pairs.csv")
    assert len(ds) == 4
    for i in range(3):
        np.testing.assert_allclose(ds[i]["transform"], T, atol=1e-6)
        T_i = ds[i]["transform"].astype(np.float64)
        moved = ds[i]["src_points"] @ T_i[:3, :3].T + T_i[:3, 3]
        # independent samplings of the same surfaces: most points have a partner within a few grid steps
        assert np.median(cKDTree(ds[i]["ref_points"]).query(moved)[0]) < 0.05
    assert ds[3]["transform"] is None
    np.testing.assert_array_equal(ds[0]["src_points"], src.astype(np.float32))
    # no header, relative paths still resolved against the CSV's folder
    (tmp_path / "clouds" / "noheader.csv").write_text("ref.npy,src.npy,T.txt\n")
    np.testing.assert_allclose(PairsCSVDataset(tmp_path / "clouds" / "noheader.csv")[0]["transform"], T, atol=1e-6)
    (tmp_path / "bad.csv").write_text("ref,src,transform\nclouds/ref.npy,clouds/src.npy,1 2 3\n")
    with pytest.raises(FileFormatError, match="line 2"):
        PairsCSVDataset(tmp_path / "bad.csv")


# --------------------------------------------------------------------------------------------- real data


def test_real_3dmatch_mini_metadata_and_fragments():
    root = require(DATA / "3dmatch_mini")
    ds = ThreeDMatchDataset(root, "3DMatch", split="3DMatch", config="3dmatch")
    assert len(ds) == 17
    raw = pickle.load(open(root / "metadata" / "3DMatch.pkl", "rb"))[0]
    s = ds[0]
    stored = torch.load(root / "data" / raw["pcd0"], weights_only=False)
    np.testing.assert_array_equal(s["ref_points"], stored.astype(np.float32))
    np.testing.assert_allclose(s["transform"][:3, :3], raw["rotation"], atol=1e-6)
    # convention check: ref = R @ src + t brings src onto ref (the inverse would not)
    T = s["transform"].astype(np.float64)
    moved = s["src_points"] @ T[:3, :3].T + T[:3, 3]
    close = cKDTree(s["ref_points"]).query(moved, distance_upper_bound=0.0375)[0] < np.inf
    assert close.mean() > 0.5 * raw["overlap"]
    inv = np.linalg.inv(T)
    wrong = cKDTree(s["ref_points"]).query(s["src_points"] @ inv[:3, :3].T + inv[:3, 3],
                                           distance_upper_bound=0.0375)[0] < np.inf
    assert wrong.mean() < close.mean()
