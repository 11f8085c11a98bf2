"""Shared fixtures. Real data and reference vectors live in ``../shared`` (never committed); tests that
need them skip with a reason when that folder is absent."""

from __future__ import annotations

import json
import os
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


@pytest.fixture(params=PARITY_CASES)
def case(request) -> Case:
    return Case(request.param)


@pytest.fixture
def shared_data() -> Path:
    return require(DATA)
