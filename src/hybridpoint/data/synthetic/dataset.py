"""Synthetic pairs as a torch ``Dataset`` and exporters to the public 3DMatch / KITTI on-disk layouts.

Pair ``i`` of a dataset with seed ``s`` is generated from the seed sequence ``(s, i)``, so any index can be
produced on its own (and in any worker) and always gives bitwise the same pair.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pickle
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch.utils.data import Dataset

from ...errors import ConfigError, FileFormatError
from .indoor import IndoorConfig, make_indoor_pair
from .outdoor import OutdoorConfig, make_outdoor_pair
from .scenes import SyntheticPair

Kind = Literal["indoor", "outdoor"]


class SyntheticPairDataset(Dataset):
    """``num_pairs`` synthetic registration pairs generated on the fly (optionally cached as ``.npz``).

    Items are dicts: ``ref_points`` (N, 3) float32, ``src_points`` (M, 3) float32, ``transform`` (4, 4)
    float64 with ``ref = R @ src + t``, ``overlap`` float, ``index`` int. ``overlap_range`` applies to
    indoor pairs only (outdoor pairs are defined by their distance, like KITTI's)."""

    def __init__(
        self,
        kind: Kind = "indoor",
        num_pairs: int = 1000,
        seed: int = 0,
        overlap_range: tuple[float, float] = (0.3, 1.0),
        cache_dir: str | Path | None = None,
        config: IndoorConfig | OutdoorConfig | None = None,
    ) -> None:
        if kind not in ("indoor", "outdoor"):
            raise ConfigError(f"unknown synthetic dataset kind '{kind}' (expected 'indoor' or 'outdoor')")
        if int(num_pairs) < 0:
            raise ConfigError(f"num_pairs must be >= 0, got {num_pairs}")
        expected = IndoorConfig if kind == "indoor" else OutdoorConfig
        if config is not None and not isinstance(config, expected):
            raise ConfigError(f"a {kind} synthetic dataset needs a {expected.__name__}, got {type(config).__name__}")
        self.kind, self.num_pairs, self.seed = kind, int(num_pairs), int(seed)
        self.overlap_range = (float(overlap_range[0]), float(overlap_range[1]))
        self.config = config or expected()
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        if self.cache_dir is not None and self.cache_dir.exists() and not self.cache_dir.is_dir():
            raise FileFormatError(f"synthetic cache_dir {self.cache_dir} is not a directory")

    def __len__(self) -> int:
        return self.num_pairs

    def pair(self, index: int) -> SyntheticPair:
        """The pair at ``index`` (meta holds poses and the scene unless it came from the cache)."""
        index = self._check_index(index)
        path = self._cache_path(index)
        if path is not None and path.exists():
            with np.load(path) as data:
                return SyntheticPair(data["ref_points"], data["src_points"], data["transform"], float(data["overlap"]),
                                     {"kind": self.kind, "cached": True})
        key = (self.seed, index)
        if self.kind == "indoor":
            pair = make_indoor_pair(key, self.overlap_range, self.config)
        else:
            pair = make_outdoor_pair(key, self.config)
        if path is not None:
            _atomic_savez(path, ref_points=pair.ref_points, src_points=pair.src_points, transform=pair.transform,
                          overlap=np.float64(pair.overlap))
        return pair

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = self._check_index(index)
        p = self.pair(index)
        return {"ref_points": p.ref_points, "src_points": p.src_points, "transform": p.transform,
                "overlap": float(p.overlap), "index": index}

    def _check_index(self, index: int) -> int:
        i = int(index)
        if i < 0:
            i += self.num_pairs
        if not 0 <= i < self.num_pairs:
            raise IndexError(f"pair index {index} out of range for {self.num_pairs} pairs")
        return i

    def _cache_path(self, index: int) -> Path | None:
        if self.cache_dir is None:
            return None
        spec = {"kind": self.kind, "seed": self.seed, "config": dataclasses.asdict(self.config)}
        if self.kind == "indoor":
            spec["overlap_range"] = self.overlap_range
        digest = hashlib.sha1(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:12]
        return self.cache_dir / f"{self.kind}-{self.seed}-{digest}-{index:06d}.npz"


def _atomic_savez(path: Path, **arrays: np.ndarray) -> None:
    """Write an ``.npz`` via a temporary file and rename, so concurrent workers never read partial files."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def export_3dmatch(
    out_dir: str | Path,
    num_pairs: int,
    seed: int = 0,
    split: str = "train",
    overlap_range: tuple[float, float] = (0.3, 1.0),
    config: IndoorConfig | None = None,
    scene_prefix: str = "synthetic",
) -> Path:
    """Write indoor pairs in the 3DMatch layout GeoTransformer/HybridPoint read; returns the metadata path.

    Files: ``data/<split>/<scene>/cloud_bin_{0,1}.pth`` (``torch.save`` of a float64 (N, 3) NumPy array;
    one scene per pair, fragment 0 = ref, 1 = src) and ``metadata/<split>.pkl``, a list of dicts
    ``scene_name, frag_id0, frag_id1, overlap, pcd0, pcd1, rotation (3, 3), translation (3,)`` with paths
    relative to ``data/`` and ``pcd0 = rotation @ pcd1 + translation``."""
    root = Path(out_dir)
    ds = SyntheticPairDataset("indoor", num_pairs, seed, overlap_range, config=config)
    entries = []
    for i in range(len(ds)):
        p = ds.pair(i)
        scene = f"{scene_prefix}-{seed}-{i:05d}"
        rel = []
        for frag, pts in ((0, p.ref_points), (1, p.src_points)):
            rel_path = f"{split}/{scene}/cloud_bin_{frag}.pth"
            (root / "data" / rel_path).parent.mkdir(parents=True, exist_ok=True)
            torch.save(pts.astype(np.float64), root / "data" / rel_path)
            rel.append(rel_path)
        entries.append({"scene_name": scene, "frag_id0": 0, "frag_id1": 1, "overlap": np.float64(p.overlap),
                        "pcd0": rel[0], "pcd1": rel[1], "rotation": p.transform[:3, :3].copy(),
                        "translation": p.transform[:3, 3].copy()})
    return _write_pickle(root / "metadata" / f"{split}.pkl", entries)


def export_kitti(
    out_dir: str | Path,
    num_pairs: int,
    seed: int = 0,
    split: str = "train",
    seq_id: int = 100,
    config: OutdoorConfig | None = None,
) -> Path:
    """Write outdoor pairs in GeoTransformer's KITTI layout; returns the metadata path.

    Files: ``downsampled/<seq>/<frame>.npy`` (float32 (N, 3), 0.3 m voxels; pair ``i`` is src frame ``2i``
    and ref frame ``2i + 1``) and ``metadata/<split>.pkl``, a list of dicts ``seq_id, frame0, frame1,
    transform (4, 4), pcd0, pcd1`` with ``pcd0`` the ref (later) scan and ``transform`` mapping pcd1 into
    pcd0. ``seq_id`` defaults to 100 so synthetic sequences never collide with KITTI's 00-21."""
    root = Path(out_dir)
    ds = SyntheticPairDataset("outdoor", num_pairs, seed, config=config)
    entries = []
    for i in range(len(ds)):
        p = ds.pair(i)
        frame_ref, frame_src = 2 * i + 1, 2 * i
        paths = []
        for frame, pts in ((frame_ref, p.ref_points), (frame_src, p.src_points)):
            rel_path = f"downsampled/{seq_id:02d}/{frame:06d}.npy"
            (root / rel_path).parent.mkdir(parents=True, exist_ok=True)
            np.save(root / rel_path, pts.astype(np.float32))
            paths.append(rel_path)
        entries.append({"seq_id": int(seq_id), "frame0": frame_ref, "frame1": frame_src,
                        "transform": p.transform.copy(), "pcd0": paths[0], "pcd1": paths[1]})
    return _write_pickle(root / "metadata" / f"{split}.pkl", entries)


def _write_pickle(path: Path, entries: list[dict[str, Any]]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump(entries, f)
    return path
