"""KITTI pair preparation: GeoTransformer-style training data (downsampled scans and a pair pickle) from raw
velodyne scans and a KITTI ``poses.txt`` (:func:`build_kitti_pairs`); read back by
:class:`~hybridpoint.data.datasets.KittiDataset`.
"""

from __future__ import annotations

import logging
import pickle
from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from ..utils.files import atomic_write
from .io import read_points

log = logging.getLogger("hybridpoint.data")

__all__ = ["FCGF_VELO_TO_CAM", "build_kitti_pairs", "voxel_downsample_open3d"]

# KITTI velodyne -> rectified camera 0, the constant FCGF / GeoTransformer's pair lists were made with.
FCGF_VELO_TO_CAM = np.array([
    [7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03],
    [1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02],
    [9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01],
    [0.0, 0.0, 0.0, 1.0],
])


def voxel_downsample_open3d(points: np.ndarray, voxel: float) -> np.ndarray:
    """Open3D's ``voxel_down_sample``: barycentre per cell of a grid anchored at ``min - voxel / 2``.

    Args: points (N, 3) float; voxel > 0. Returns (M, 3) float64, cells in ascending key order (Open3D's
    order is that of a hash map, i.e. arbitrary).
    """
    points = np.asarray(points, dtype=np.float64)
    cells = np.floor((points - (points.min(axis=0) - voxel / 2)) / voxel).astype(np.int64)
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.reshape(-1), points)
    return sums / counts[:, None]


def _read_poses(path: Path) -> np.ndarray:
    try:
        data = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"{path}: not a readable KITTI poses file ({exc})") from None
    if data.shape[1] != 12:
        raise FileFormatError(f"{path}: expected 12 numbers per line (3x4 row-major poses), got {data.shape[1]}")
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, :] = data.reshape(-1, 3, 4)
    return poses


def _read_velo_to_cam(calib_txt: Path | None) -> np.ndarray:
    if calib_txt is None:
        return FCGF_VELO_TO_CAM.copy()
    for line in Path(calib_txt).read_text().splitlines():
        if line.startswith("Tr:"):
            T = np.eye(4)
            T[:3, :] = np.array(line.split()[1:], dtype=np.float64).reshape(3, 4)
            return T
    raise FileFormatError(f"{calib_txt}: no 'Tr:' line (velodyne to camera calibration)")


def _kitti_pairs(frames: list[int], positions: np.ndarray, min_distance: float, window: int) -> list[tuple[int, int]]:
    """FCGF's pair rule: from frame ``cur``, the frame just before the first one > ``min_distance`` away (within
    ``window`` frames), then continue after it. Returns (earlier, later) frame pairs."""
    available = set(frames)
    pairs = []
    cur = frames[0]
    while cur in available:
        dist = np.linalg.norm(positions[cur:cur + window] - positions[cur], axis=1)
        far = np.flatnonzero(dist > min_distance)
        if len(far) == 0:
            cur += 1
            continue
        nxt = cur + int(far[0]) - 1  # FCGF's "- 1": the last frame within min_distance
        if nxt in available and nxt != cur:
            pairs.append((cur, nxt))
        cur = nxt + 1 if nxt > cur else cur + 1
    return pairs


def _icp_refine(ref: np.ndarray, src: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Open3D point-to-point ICP (0.05 m grid, 0.2 m max distance, 200 iterations) as FCGF, src → ref."""
    import open3d as o3d

    def cloud(points):
        pcd = o3d.geometry.PointCloud()
        pcd.points = o3d.utility.Vector3dVector(points)
        return pcd.voxel_down_sample(0.05)

    reg = o3d.pipelines.registration
    result = reg.registration_icp(cloud(src), cloud(ref), 0.2, T, reg.TransformationEstimationPointToPoint(),
                                  reg.ICPConvergenceCriteria(max_iteration=200))
    return np.asarray(result.transformation)


def build_kitti_pairs(velodyne_root: str | Path, poses_txt: str | Path, out_root: str | Path, voxel: float = 0.3,
                      min_distance: float = 10.0, seq: str | int | None = None, calib_txt: str | Path | None = None,
                      icp: str = "auto", window: int = 100, name: str | None = None) -> Path:
    """Make GeoTransformer-style KITTI training data from raw velodyne scans.

    Writes ``out_root/downsampled/<seq>/<frame:06d>.npy`` (float32 barycentres of a ``voxel`` grid, as
    GeoTransformer's ``downsample_pcd.py`` with Open3D) for every frame used, and ``out_root/metadata/<name>.pkl``
    (default ``<seq>``): dicts ``seq_id, frame0, frame1, transform, pcd0, pcd1`` with frame0 the later frame,
    ``transform`` mapping pcd1 into pcd0, pairs chosen by FCGF's rule (:func:`_kitti_pairs`).

    The GT transform is ``inv(Tr) @ inv(P0) @ P1 @ Tr`` (``P`` the camera-0 poses of ``poses.txt``, ``Tr``
    velodyne → camera from ``calib_txt``'s ``Tr:`` line, default FCGF's constant). The reference's ICP refinement
    is NOT reproduced unless Open3D is installed: ``icp="auto"`` refines with Open3D point-to-point ICP when
    importable (and logs that it did not otherwise), ``"open3d"`` requires it, ``"none"`` skips it.

    Args:
        velodyne_root: folder of ``<frame>.bin`` scans (N x 4 float32). poses_txt: KITTI ``poses/<seq>.txt``.
    Returns:
        the path of the written pair pickle.
    """
    velodyne_root, out_root = Path(velodyne_root), Path(out_root)
    bins = sorted(velodyne_root.glob("*.bin"), key=lambda p: p.stem)
    frames = sorted(int(p.stem) for p in bins if p.stem.isdigit())
    if not frames:
        raise FileFormatError(f"{velodyne_root}: no <frame>.bin velodyne scans")
    poses = _read_poses(Path(poses_txt))
    if len(poses) <= frames[-1]:
        raise FileFormatError(f"{poses_txt}: {len(poses)} poses but frame {frames[-1]} exists")
    if seq is None:
        parent = velodyne_root.parent.name if velodyne_root.name == "velodyne" else velodyne_root.name
        seq = parent if parent.isdigit() else "00"
    seq = f"{int(seq):02d}" if str(seq).isdigit() else str(seq)
    velo_to_cam = _read_velo_to_cam(None if calib_txt is None else Path(calib_txt))
    use_icp = _want_icp(icp)
    pairs = _kitti_pairs(frames, poses[:, :3, 3], min_distance, window)
    scan_dir = out_root / "downsampled" / seq
    scan_dir.mkdir(parents=True, exist_ok=True)
    by_frame = {int(p.stem): p for p in bins if p.stem.isdigit()}

    def scan(frame: int) -> np.ndarray:
        points = read_points(by_frame[frame])
        target = scan_dir / f"{frame:06d}.npy"
        if not target.exists():
            with atomic_write(target) as f:
                np.save(f, voxel_downsample_open3d(points, voxel).astype(np.float32))
        return points

    inv_velo = np.linalg.inv(velo_to_cam)
    entries = []
    for earlier, later in pairs:
        T = inv_velo @ np.linalg.inv(poses[later]) @ poses[earlier] @ velo_to_cam  # earlier (src) -> later (ref)
        src, ref = scan(earlier), scan(later)
        if use_icp:
            T = _icp_refine(ref, src, T)
        entries.append({"seq_id": int(seq) if seq.isdigit() else seq, "frame0": later, "frame1": earlier,
                        "transform": T, "pcd0": f"downsampled/{seq}/{later:06d}.npy",
                        "pcd1": f"downsampled/{seq}/{earlier:06d}.npy"})
    meta_dir = out_root / "metadata"
    meta_dir.mkdir(parents=True, exist_ok=True)
    out = meta_dir / f"{name or seq}.pkl"
    with atomic_write(out) as f:
        pickle.dump(entries, f)
    log.info("wrote %d KITTI pairs to %s%s", len(entries), out, "" if use_icp else " (no ICP refinement)")
    return out


def _want_icp(icp: str) -> bool:
    if icp not in ("auto", "open3d", "none"):
        raise FileFormatError(f"icp must be 'auto', 'open3d' or 'none', got {icp!r}")
    if icp == "none":
        return False
    try:
        import open3d  # noqa: F401
    except ImportError:
        if icp == "open3d":
            raise FileFormatError("icp='open3d' needs the 'open3d' package (pip install open3d)") from None
        log.warning("open3d is not installed: KITTI pair transforms are the raw odometry poses, without the "
                    "reference's ICP refinement")
        return False
    return True
