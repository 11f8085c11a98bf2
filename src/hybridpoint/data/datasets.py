"""Training / evaluation pair datasets (ARCHITECTURE.md §7); their augmentation is :mod:`.augmentation`, their
collate function :mod:`.collate`, KITTI pair preparation :mod:`.kitti`.

Every dataset returns ``{"ref_points": (N, 3) float32, "src_points": (M, 3) float32, "transform": (4, 4) float32
src → ref (``None`` when unknown), "meta": {...}}``. Formats:

- :class:`ThreeDMatchDataset`: GeoTransformer/HybridPoint metadata (list of dicts ``scene_name, frag_id0,
  frag_id1, overlap, pcd0, pcd1, rotation, translation``; ``pcd0`` is ref, ``pcd1`` src, ``ref = R @ src + t``),
  fragments are ``torch.save``'d NumPy arrays.
- :class:`KittiDataset`: GeoTransformer's KITTI pair pickle (``seq_id, frame0, frame1, transform, pcd0, pcd1``,
  ``transform`` maps pcd1 into pcd0) with ``downsampled/<seq>/<frame>.npy`` scans;
  :func:`~hybridpoint.data.kitti.build_kitti_pairs` makes both from velodyne scans and a KITTI ``poses.txt``.
- :class:`PairsCSVDataset`: a user's own pairs, CSV columns ``ref,src[,transform]``.

Augmentation follows GeoTransformer's datasets but draws from a generator seeded per ``(seed, epoch, index)``
(index a dataset key ``(index, epoch)``), so a sample never depends on DataLoader worker scheduling and an
interrupted run can be resumed exactly. A bad sample (unreadable file, NaN, too few points) is logged and
returned as a :class:`SkippedSample`, which :func:`~hybridpoint.data.collate.collate_pairs` drops;
``skip_bad=False`` raises instead.
"""

from __future__ import annotations

import csv
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
from torch.utils.data import Dataset

from ..config import Config, get_config
from ..errors import FileFormatError, HybridPointError
from ..geometry import make_pose
from .augmentation import augment_kitti, augment_rigid, random_subset, sample_rng
from .io import read_points, read_transform, validate_points

log = logging.getLogger("hybridpoint.data")

__all__ = ["SkippedSample", "PairDataset", "ThreeDMatchDataset", "KittiDataset", "PairsCSVDataset", "SyntheticDataset"]

MIN_POINTS = 100  # a fragment with fewer points gives a degenerate pyramid (a handful of 0.2 m nodes)
_UNSET: Any = object()

@dataclass(frozen=True)
class SkippedSample:
    """Stand-in for a sample that could not be loaded; ``reason`` names the file and the problem."""

    index: int
    reason: str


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
        T = _checked_transform(self.metadata_path, index, make_pose(np.asarray(e["rotation"], dtype=np.float64),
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
