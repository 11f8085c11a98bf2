"""Training / evaluation pair datasets and their collate function (REFERENCE §7).

Every dataset returns ``{"ref_points": (N, 3) float32, "src_points": (M, 3) float32, "transform": (4, 4) float32
src → ref (``None`` when unknown), "meta": {...}}``. Formats:

- :class:`ThreeDMatchDataset`: GeoTransformer/HybridPoint metadata (list of dicts ``scene_name, frag_id0,
  frag_id1, overlap, pcd0, pcd1, rotation, translation``; ``pcd0`` is ref, ``pcd1`` src, ``ref = R @ src + t``),
  fragments are ``torch.save``'d NumPy arrays.
- :class:`KittiDataset`: GeoTransformer's KITTI pair pickle (``seq_id, frame0, frame1, transform, pcd0, pcd1``,
  ``transform`` maps pcd1 into pcd0) with ``downsampled/<seq>/<frame>.npy`` scans; :func:`build_kitti_pairs`
  makes both from velodyne scans and a KITTI ``poses.txt``.
- :class:`PairsCSVDataset`: a user's own pairs, CSV columns ``ref,src[,transform]``.

Augmentation follows GeoTransformer's datasets but draws from a generator seeded per ``(seed, epoch, index)``
(index a dataset key ``(index, epoch)``), so a sample never depends on DataLoader worker scheduling and an
interrupted run can be resumed exactly. A bad sample (unreadable file, NaN, too few points) is logged and
returned as a :class:`SkippedSample`, which :func:`collate_pairs` drops; ``skip_bad=False`` raises instead.
"""

from __future__ import annotations

import csv
import logging
import pickle
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
from scipy.spatial.transform import Rotation
from torch.utils.data import Dataset

from ..config import Config, TrainConfig, get_config
from ..errors import FileFormatError, HybridPointError, PointCloudError
from .io import atomic_write, read_points, read_transform, validate_points

log = logging.getLogger("hybridpoint.data")

__all__ = [
    "SkippedSample", "PairDataset", "ThreeDMatchDataset", "KittiDataset", "PairsCSVDataset", "collate_pairs",
    "augment_rigid", "augment_kitti", "build_kitti_pairs", "sample_rng", "voxel_downsample_open3d",
]

MIN_POINTS = 100  # a fragment with fewer points gives a degenerate pyramid (a handful of 0.2 m nodes)
_UNSET: Any = object()

# KITTI velodyne -> rectified camera 0, the constant FCGF / GeoTransformer's pair lists were made with.
FCGF_VELO_TO_CAM = np.array([
    [7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03],
    [1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02],
    [9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01],
    [0.0, 0.0, 0.0, 1.0],
])


@dataclass(frozen=True)
class SkippedSample:
    """Stand-in for a sample that could not be loaded; ``reason`` names the file and the problem."""

    index: int
    reason: str


def sample_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The augmentation generator of one sample: a function of ``(seed, epoch, index)`` only."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(epoch), int(index)])


def _rigid(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation, translation
    return T


def random_rotation(rng: np.random.Generator, rotation_factor: float = 1.0) -> np.ndarray:
    """GeoTransformer's ``random_sample_rotation``: ZYX Euler angles uniform in [0, 2π / factor). (3, 3)."""
    euler = rng.random(3) * 2 * np.pi / rotation_factor
    return Rotation.from_euler("zyx", euler).as_matrix()


def random_subset(points: np.ndarray, limit: int | None, rng: np.random.Generator) -> np.ndarray:
    """At most ``limit`` points chosen uniformly without replacement (order random, as the reference)."""
    if limit is None or len(points) <= limit:
        return points
    return points[rng.permutation(len(points))[:limit]]


def max_rotation_angle(cfg: TrainConfig, epoch: int) -> float:
    """The largest augmentation angle (degrees) of ``epoch`` under the axis-angle curriculum."""
    final = float(cfg.augmentation_max_angle)
    if cfg.augmentation_angle_start is None or cfg.augmentation_angle_epochs <= 0:
        return final
    start = float(cfg.augmentation_angle_start)
    return min(final, start + (final - start) * epoch / cfg.augmentation_angle_epochs)


def axis_angle_rotation(rng: np.random.Generator, cfg: TrainConfig, epoch: int) -> np.ndarray:
    """A rotation about a random axis (or the up axis, tilted) by an angle uniform in [0, max]. (3, 3)."""
    angle = np.deg2rad(rng.random() * max_rotation_angle(cfg, epoch))
    if cfg.augmentation_axis == "z":
        tilt = np.deg2rad(cfg.augmentation_tilt) * rng.random()
        tilt_axis = np.array([np.cos(a := rng.random() * 2 * np.pi), np.sin(a), 0.0])
        yaw = angle * (1.0 if rng.random() < 0.5 else -1.0)
        return (Rotation.from_rotvec(tilt * tilt_axis) * Rotation.from_rotvec([0.0, 0.0, yaw])).as_matrix()
    axis = rng.normal(size=3)
    return Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()


def _rotate_one_cloud(ref: np.ndarray, src: np.ndarray, R: np.ndarray, t: np.ndarray, rng: np.random.Generator,
                      cfg: TrainConfig, epoch: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rotate ref or src (probability 0.5 each) by a random rotation and keep ``ref = R @ src + t`` true."""
    if cfg.augmentation_rotation > 0 or cfg.augmentation_max_angle is not None:
        if cfg.augmentation_max_angle is not None:
            aug = axis_angle_rotation(rng, cfg, epoch)
        else:
            aug = random_rotation(rng, cfg.augmentation_rotation)
        if rng.random() > 0.5:
            ref = ref @ aug.T
            R, t = aug @ R, aug @ t
        else:
            src = src @ aug.T
            R = R @ aug.T
    return ref, src, R, t


def augment_rigid(ref: np.ndarray, src: np.ndarray, transform: np.ndarray, rng: np.random.Generator,
                  cfg: TrainConfig, epoch: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GeoTransformer 3DMatch ``_augment_point_cloud``: rotate ONE cloud (ref or src, probability 0.5 each) by
    a random Euler rotation, then add uniform noise ``(rand - 0.5) * augmentation_noise`` to both.

    Args: ref (N, 3), src (M, 3) float64; transform (4, 4) src → ref. Returns the three updated (float64).
    """
    R, t = transform[:3, :3], transform[:3, 3]
    ref, src, R, t = _rotate_one_cloud(ref, src, R, t, rng, cfg, epoch)
    ref = ref + (rng.random(ref.shape) - 0.5) * cfg.augmentation_noise
    src = src + (rng.random(src.shape) - 0.5) * cfg.augmentation_noise
    return ref, src, _rigid(R, t)


def augment_kitti(ref: np.ndarray, src: np.ndarray, transform: np.ndarray, rng: np.random.Generator,
                  cfg: TrainConfig, epoch: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GeoTransformer KITTI ``_augment_point_cloud``: noise, optional one-cloud rotation, a common random scale
    in ``[min_scale, max_scale]`` and an independent uniform shift of ±``augmentation_shift`` per cloud.

    Args: ref (N, 3), src (M, 3) float64; transform (4, 4) src → ref. Returns the three updated (float64).
    """
    R, t = transform[:3, :3], transform[:3, 3]
    ref = ref + (rng.random(ref.shape) - 0.5) * cfg.augmentation_noise
    src = src + (rng.random(src.shape) - 0.5) * cfg.augmentation_noise
    ref, src, R, t = _rotate_one_cloud(ref, src, R, t, rng, cfg, epoch)
    scale = cfg.augmentation_min_scale + (cfg.augmentation_max_scale - cfg.augmentation_min_scale) * rng.random()
    ref, src, t = ref * scale, src * scale, t * scale
    ref_shift = rng.uniform(-cfg.augmentation_shift, cfg.augmentation_shift, 3)
    src_shift = rng.uniform(-cfg.augmentation_shift, cfg.augmentation_shift, 3)
    ref, src = ref + ref_shift, src + src_shift
    t = t - R @ src_shift + ref_shift
    return ref, src, _rigid(R, t)


# ------------------------------------------------------------------------------------------------ datasets


class PairDataset(Dataset):
    """Base class (a map-style torch ``Dataset``): ``dataset[i]`` or ``dataset[(i, epoch)]`` → a sample dict,
    or a :class:`SkippedSample`.

    Subclasses implement ``__len__`` and ``load(index, rng) -> sample`` (raising a HybridPointError that names
    the file for a bad sample). ``augment`` switches the training augmentation and the random point limit on.
    """

    augment: bool = False
    skip_bad: bool = True
    epoch: int = 0
    seed: int = 0
    min_points: int = MIN_POINTS
    point_limit: int | None = None

    def __len__(self) -> int:
        raise NotImplementedError

    def load(self, index: int, rng: np.random.Generator) -> dict[str, Any]:
        raise NotImplementedError

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any] | SkippedSample:
        index, epoch = (key if isinstance(key, tuple) else (key, 0))
        index = int(index)
        if not -len(self) <= index < len(self):
            raise IndexError(f"pair index {index} out of range for {len(self)} pairs")
        index %= len(self)
        self.epoch = int(epoch)  # read by the augmentation's curriculum; set per item, so workers agree
        try:
            return self.load(index, sample_rng(self.seed, epoch, index))
        except HybridPointError as exc:
            if not self.skip_bad:
                raise
            reason = f"{type(self).__name__}[{index}]: {exc}"
            log.warning("skipping bad sample %s", reason)
            return SkippedSample(index, reason)

    def __iter__(self) -> Iterator[dict[str, Any] | SkippedSample]:
        return (self[i] for i in range(len(self)))

    def _points(self, path: Path, rng: np.random.Generator) -> np.ndarray:
        """Read and validate one cloud (float64); the point limit applies only to augmented (training) samples."""
        points = validate_points(read_points(path), name=str(path), min_points=self.min_points)
        return random_subset(points, self.point_limit, rng) if self.augment else points

    def _sample(self, ref: np.ndarray, src: np.ndarray, transform: np.ndarray | None, meta: dict) -> dict:
        return {
            "ref_points": np.ascontiguousarray(ref, dtype=np.float32),
            "src_points": np.ascontiguousarray(src, dtype=np.float32),
            "transform": None if transform is None else transform.astype(np.float32),
            "meta": meta,
        }

    def pairs(self) -> Iterator[list[np.ndarray]]:
        """``[ref, src]`` of every good sample (epoch 0): the input of ``calibrate_neighbor_limits``."""
        for sample in self:
            if isinstance(sample, dict):
                yield [sample["ref_points"], sample["src_points"]]


def _setup(ds: PairDataset, config: Config | str | None, augment: bool, point_limit: Any, seed: int | None,
           min_points: int, skip_bad: bool) -> None:
    ds.config = get_config(config if config is not None else "3dmatch")
    ds.augment = bool(augment)
    ds.point_limit = ds.config.train.point_limit if point_limit is _UNSET else point_limit
    ds.seed = ds.config.train.seed if seed is None else int(seed)
    ds.min_points = int(min_points)
    ds.skip_bad = bool(skip_bad)


def _load_pickle(path: Path) -> Any:
    if not path.is_file():
        raise FileFormatError(f"{path}: metadata file not found")
    from ..utils.unpickle import load_pickle

    return load_pickle(path, "metadata pickle")  # plain types and NumPy arrays only: a file cannot run code


def _metadata_path(root: Path, metadata_pkl: str | Path | None, split: str) -> Path:
    if metadata_pkl is None:
        return root / "metadata" / f"{split}.pkl"
    path = Path(metadata_pkl)
    if not path.suffix and not path.exists():  # a split name such as "3DLoMatch"
        return root / "metadata" / f"{path}.pkl"
    return path


def _require_keys(path: Path, entries: Any, keys: Sequence[str]) -> list[dict]:
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise FileFormatError(f"{path}: expected a list of dicts (GeoTransformer metadata format)")
    for i, entry in enumerate(entries):
        missing = [k for k in keys if k not in entry]
        if missing:
            raise FileFormatError(f"{path}: entry {i} lacks {', '.join(missing)}")
    return entries


class ThreeDMatchDataset(PairDataset):
    """3DMatch / 3DLoMatch pairs in the GeoTransformer metadata format.

    Args:
        root: dataset root; fragment paths are relative to ``root/data`` (or ``root`` if it has no ``data/``).
        metadata_pkl: the pair pickle, or a split name resolved as ``root/metadata/<name>.pkl``; default
            ``root/metadata/<split>.pkl``.
        split: ``train``, ``val``, ``3DMatch``, ``3DLoMatch`` (recorded in ``meta``).
        config: model config (augmentation and point-limit fields of ``config.train``).
        augment: training augmentation (one-cloud rotation, noise) and random subset of ``point_limit`` points.
        point_limit: override ``config.train.point_limit`` (applied only when ``augment``).
        seed: augmentation seed (default ``config.train.seed``).
        overlap_threshold: keep only pairs with overlap above it (GeoTransformer's option, default off).
    """

    def __init__(self, root: str | Path, metadata_pkl: str | Path | None = None, split: str = "train",
                 config: Config | str | None = None, augment: bool = False, point_limit: Any = _UNSET,
                 seed: int | None = None, overlap_threshold: float | None = None, min_points: int = MIN_POINTS,
                 skip_bad: bool = True):
        _setup(self, config, augment, point_limit, seed, min_points, skip_bad)
        self.root = Path(root)
        self.data_root = self.root / "data" if (self.root / "data").is_dir() else self.root
        self.split = split
        self.metadata_path = _metadata_path(self.root, metadata_pkl, split)
        entries = _require_keys(self.metadata_path, _load_pickle(self.metadata_path),
                                ("pcd0", "pcd1", "rotation", "translation"))
        if overlap_threshold is not None:
            entries = [e for e in entries if float(e.get("overlap", 1.0)) > overlap_threshold]
        self.entries = entries

    def __len__(self) -> int:
        return len(self.entries)

    def load(self, index: int, rng: np.random.Generator) -> dict[str, Any]:
        e = self.entries[index]
        ref_path, src_path = self.data_root / e["pcd0"], self.data_root / e["pcd1"]
        ref, src = self._points(ref_path, rng), self._points(src_path, rng)
        T = _checked_transform(self.metadata_path, index, _rigid(np.asarray(e["rotation"], dtype=np.float64),
                                                                np.asarray(e["translation"], dtype=np.float64)))
        if self.augment:
            ref, src, T = augment_rigid(ref, src, T, rng, self.config.train, self.epoch)
        meta = {"dataset": "3dmatch", "split": self.split, "index": index, "ref_path": str(ref_path),
                "src_path": str(src_path), "scene_name": e.get("scene_name"), "frag_id0": e.get("frag_id0"),
                "frag_id1": e.get("frag_id1"), "overlap": float(e["overlap"]) if "overlap" in e else None}
        return self._sample(ref, src, T, meta)


class SyntheticDataset(PairDataset):
    """Pairs from :class:`hybridpoint.data.synthetic.SyntheticPairDataset` with the training augmentation of
    the matching real dataset (indoor: 3DMatch's, outdoor: KITTI's). Used to train the shipped models.

    Args:
        kind: ``indoor`` or ``outdoor``.
        num_pairs, seed, overlap_range, cache_dir: passed to the generator (cached ``.npz`` pairs are reused).
        config, augment, point_limit: as :class:`ThreeDMatchDataset`.
        generator: an ``IndoorConfig`` / ``OutdoorConfig`` for the scene generator (default: its defaults).
    """

    def __init__(self, kind: str = "indoor", num_pairs: int = 1000, seed: int = 0,
                 overlap_range: tuple[float, float] = (0.3, 1.0), cache_dir: str | Path | None = None,
                 config: Config | str | None = None, augment: bool = False, point_limit: Any = _UNSET,
                 min_points: int = MIN_POINTS, skip_bad: bool = True, generator: Any = None):
        from .synthetic import SyntheticPairDataset

        default = "kitti" if kind == "outdoor" else "3dmatch"
        _setup(self, config if config is not None else default, augment, point_limit, seed, min_points, skip_bad)
        self.kind = kind
        self.source = SyntheticPairDataset(kind, num_pairs, seed, overlap_range, cache_dir, config=generator)

    def __len__(self) -> int:
        return len(self.source)

    def load(self, index: int, rng: np.random.Generator) -> dict[str, Any]:
        pair = self.source[index]
        ref = validate_points(pair["ref_points"], name=f"synthetic ref {index}", min_points=self.min_points)
        src = validate_points(pair["src_points"], name=f"synthetic src {index}", min_points=self.min_points)
        T = np.asarray(pair["transform"], dtype=np.float64)
        if self.augment:
            ref, src = random_subset(ref, self.point_limit, rng), random_subset(src, self.point_limit, rng)
            augment = augment_kitti if self.kind == "outdoor" else augment_rigid
            ref, src, T = augment(ref, src, T, rng, self.config.train, self.epoch)
        meta = {"dataset": f"synthetic-{self.kind}", "index": index, "overlap": float(pair["overlap"])}
        return self._sample(ref, src, T, meta)


class KittiDataset(PairDataset):
    """KITTI odometry pairs in GeoTransformer's format (``pcd0`` = ref, ``pcd1`` = src, paths relative to root).

    Args:
        root: folder holding ``downsampled/<seq>/<frame>.npy``.
        metadata_pkl: the pair pickle, or a split name (``train``/``val``/``test``) → ``root/metadata/<name>.pkl``.
        config: default the ``kitti`` preset; augmentation: noise, scale, shift (and rotation if
            ``augmentation_rotation > 0``), see :func:`augment_kitti`.
    """

    def __init__(self, root: str | Path, metadata_pkl: str | Path = "train", config: Config | str | None = None,
                 augment: bool = False, point_limit: Any = _UNSET, seed: int | None = None,
                 min_points: int = MIN_POINTS, skip_bad: bool = True):
        _setup(self, config if config is not None else "kitti", augment, point_limit, seed, min_points, skip_bad)
        self.root = Path(root)
        self.metadata_path = _metadata_path(self.root, metadata_pkl, "train")
        self.entries = _require_keys(self.metadata_path, _load_pickle(self.metadata_path),
                                     ("pcd0", "pcd1", "transform"))

    def __len__(self) -> int:
        return len(self.entries)

    def load(self, index: int, rng: np.random.Generator) -> dict[str, Any]:
        e = self.entries[index]
        ref_path, src_path = self.root / e["pcd0"], self.root / e["pcd1"]
        ref, src = self._points(ref_path, rng), self._points(src_path, rng)
        T = _checked_transform(self.metadata_path, index, np.asarray(e["transform"], dtype=np.float64))
        if self.augment:
            ref, src, T = augment_kitti(ref, src, T, rng, self.config.train, self.epoch)
        meta = {"dataset": "kitti", "index": index, "ref_path": str(ref_path), "src_path": str(src_path),
                "seq_id": _plain(e.get("seq_id")), "frame0": _plain(e.get("frame0")), "frame1": _plain(e.get("frame1"))}
        return self._sample(ref, src, T, meta)


class PairsCSVDataset(PairDataset):
    """A user's own pairs: CSV rows ``ref,src[,transform]`` (an optional header row names the columns).

    ``transform`` (src → ref) is a path to a ``.txt``/``.npy``/``.json`` 4x4 (read by
    :func:`~hybridpoint.data.io.read_transform`), or 16 row-major numbers — in one cell separated by spaces or
    semicolons, or as 16 further columns. Relative paths are resolved against the CSV's folder. Rows without a
    transform give ``transform=None`` (inference / evaluation only).
    """

    def __init__(self, csv_path: str | Path, config: Config | str | None = None, augment: bool = False,
                 point_limit: Any = _UNSET, seed: int | None = None, min_points: int = MIN_POINTS,
                 skip_bad: bool = True):
        _setup(self, config, augment, point_limit, seed, min_points, skip_bad)
        self.csv_path = Path(csv_path)
        self.rows = _parse_pairs_csv(self.csv_path)

    def __len__(self) -> int:
        return len(self.rows)

    def load(self, index: int, rng: np.random.Generator) -> dict[str, Any]:
        ref_path, src_path, T = self.rows[index]
        ref, src = self._points(ref_path, rng), self._points(src_path, rng)
        if self.augment:
            if T is None:
                raise FileFormatError(f"{self.csv_path}: row {index + 1} has no transform; training needs one")
            ref, src, T = augment_rigid(ref, src, T, rng, self.config.train, self.epoch)
        meta = {"dataset": "csv", "index": index, "ref_path": str(ref_path), "src_path": str(src_path)}
        return self._sample(ref, src, T, meta)


def _plain(value: Any) -> Any:
    return value.item() if isinstance(value, np.generic) else value


def _checked_transform(path: Path, index: int, T: np.ndarray) -> np.ndarray:
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise FileFormatError(f"{path}: entry {index} has a malformed or non-finite transform")
    return T


def _parse_pairs_csv(path: Path) -> list[tuple[Path, Path, np.ndarray | None]]:
    if not path.is_file():
        raise FileFormatError(f"{path}: pairs CSV not found")
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        rows = [(reader.line_num, [c.strip() for c in row]) for row in reader]
    rows = [(n, r) for n, r in rows if any(r) and not r[0].startswith("#")]
    if not rows:
        raise FileFormatError(f"{path}: no pairs")
    columns = {"ref": 0, "src": 1, "transform": 2}
    header = [c.lower() for c in rows[0][1]]
    if "ref" in header and "src" in header:
        columns = {name: header.index(name) for name in ("ref", "src", "transform") if name in header}
        rows = rows[1:]
    out = []
    for number, row in rows:
        where = f"{path}: line {number}"
        if len(row) <= max(columns["ref"], columns["src"]) or not row[columns["ref"]] or not row[columns["src"]]:
            raise FileFormatError(f"{where}: expected at least the columns ref,src")
        ref, src = path.parent / row[columns["ref"]], path.parent / row[columns["src"]]
        out.append((ref, src, _row_transform(row, columns, path.parent, where)))
    return out


def _row_transform(row: list[str], columns: dict[str, int], base: Path, where: str) -> np.ndarray | None:
    col = columns.get("transform")
    if col is None or col >= len(row) or not row[col]:
        return None
    cells = row[col:]
    numbers = [t for c in cells for t in re.split(r"[\s;]+", c) if t]
    if len(numbers) == 16:
        try:
            T = np.array([float(t) for t in numbers]).reshape(4, 4)
        except ValueError:
            raise FileFormatError(f"{where}: transform cells are not 16 numbers") from None
        if not np.isfinite(T).all():
            raise FileFormatError(f"{where}: transform contains NaN/Inf")
        return T
    if len(cells) > 1:
        raise FileFormatError(f"{where}: expected a transform path or 16 numbers, got {len(numbers)} values")
    try:
        return read_transform(base / cells[0])
    except FileFormatError as exc:
        raise FileFormatError(f"{where}: {exc}") from None


# ------------------------------------------------------------------------------------------------- collate


def collate_pairs(samples: Sequence[dict | SkippedSample | None], config: Config,
                  neighbor_limits: Sequence[int] | None = None) -> dict[str, Any]:
    """Stack pairs into one model batch (usable as a DataLoader ``collate_fn`` via ``functools.partial``).

    Bad samples (``SkippedSample`` / ``None``, or a pair whose pyramid cannot be built) are dropped; their
    reasons are returned in ``skipped`` so the trainer can log them in the main process.

    Returns:
        ``{"batch": Pyramid.to_torch() dict or None when nothing is left, "transforms": list of (4, 4) float32
        tensors (None where unknown), "metas": list of dicts, "skipped": list of str}``.
    """
    import torch

    from .pyramid import build_pyramid

    good = [s for s in samples if isinstance(s, dict)]
    skipped = [s.reason for s in samples if isinstance(s, SkippedSample)]
    skipped += ["a sample was None"] * sum(s is None for s in samples)

    def pyramid(pairs: list[dict]):
        return build_pyramid([c for s in pairs for c in (s["ref_points"], s["src_points"])], config,
                             neighbor_limits, workers=1)

    pyr = None
    if good:
        try:
            pyr = pyramid(good)
        except PointCloudError:
            kept = []
            for s in good:  # find the culprit(s); the rest of the batch is still usable
                try:
                    pyramid([s])
                    kept.append(s)
                except PointCloudError as exc:
                    reason = f"pair {s['meta'].get('ref_path')} / {s['meta'].get('src_path')}: {exc}"
                    log.warning("skipping bad sample %s", reason)
                    skipped.append(reason)
            good = kept
            pyr = pyramid(good) if good else None
    transforms = [None if s["transform"] is None else torch.from_numpy(np.asarray(s["transform"], np.float32))
                  for s in good]
    return {"batch": None if pyr is None else pyr.to_torch("cpu"), "transforms": transforms,
            "metas": [s["meta"] for s in good], "skipped": skipped}


# ------------------------------------------------------------------------------------------------- KITTI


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
