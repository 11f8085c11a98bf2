"""Shared fixtures. Real data and reference vectors live in ``../shared`` (never committed); tests that
need them skip with a reason when that folder is absent."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HYBRIDPOINT_SHARED", REPO.parent / "shared"))
PARITY = SHARED / "parity"
DATA = SHARED / "data"
PARITY_CASES = ["hybridpoint_3dmatch", "hybridpoint_kitti_small", "geotransformer_3dmatch_small"]


def require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} is absent (reference vectors / real data are not part of the repo)")
    return path


class Case:
    """One parity case: lazily loaded npz files with ``__aliases__`` resolved."""

    def __init__(self, name: str):
        self.name = name
        self.root = require(PARITY / name)
        self._cache: dict[str, dict] = {}

    @property
    def config(self) -> dict:
        return json.loads((self.root / "config.json").read_text())

    def npz(self, stem: str) -> "np.lib.npyio.NpzFile":
        if stem not in self._cache:
            self._cache[stem] = np.load(self.root / f"{stem}.npz", allow_pickle=False)
        return self._cache[stem]

    def has(self, stem: str) -> bool:
        return (self.root / f"{stem}.npz").exists()

    def aliases(self, stem: str) -> dict:
        z = self.npz(stem)
        return json.loads(str(z["__aliases__"])) if "__aliases__" in z.files else {}

    def get(self, stem: str, key: str) -> np.ndarray:
        """``stem.npz[key]``, following ``__aliases__`` to other files of this or a sibling case."""
        z = self.npz(stem)
        if key in z.files:
            return z[key]
        target = self.aliases(stem).get(key, "")
        m = re.match(r"^([\w./]+)\.npz:(\w+)", target)
        if m:
            path = (self.root / m.group(1)).resolve()
            if path.parent != self.root:
                return Case(path.parent.name).get(path.stem, m.group(2))
            return self.get(path.stem, m.group(2))
        m = re.search(r"see (\w+)\.npz __aliases__", target)
        if m:
            return self.get(m.group(1), key)
        raise KeyError(f"{self.name}/{stem}.npz has no '{key}' ({target or 'no alias'})")

    def split(self, stem: str, key: str, level: int | str) -> tuple[np.ndarray, np.ndarray]:
        """Split a stacked array by ``lengths_<level>`` of preprocess.npz into (ref, src)."""
        n_ref = int(self.get("preprocess", f"lengths_{level}")[0])
        arr = self.get(stem, key)
        return arr[:n_ref], arr[n_ref:]


@pytest.fixture(params=PARITY_CASES)
def case(request) -> Case:
    return Case(request.param)


@pytest.fixture
def shared_data() -> Path:
    return require(DATA)
