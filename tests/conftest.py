"""Shared fixtures. Real data and reference vectors live in ``../shared`` (never committed); tests that
need them skip with a reason when that folder is absent.

Bitwise parity checks run only on a platform whose fingerprint (torch's CPU kernel capability, numpy's BLAS
core, library versions) is the one the vectors were made on; elsewhere those tests check the tolerances of
``tests/parity_tolerances.py`` instead (never a skip).
"""

from __future__ import annotations

import ctypes
import functools
import json
import os
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

if TYPE_CHECKING:
    import torch

REPO = Path(__file__).resolve().parents[1]
# Random-weight test models are never confident: without this every register call would run the full rotation
# search (28 passes). Tests of the search pass rotation_search explicitly; subprocesses inherit the variable.
os.environ.setdefault("HYBRIDPOINT_ROTATION_SEARCH", "off")
SHARED = Path(os.environ.get("HYBRIDPOINT_SHARED", REPO.parent / "shared"))
PARITY = SHARED / "parity"
DATA = SHARED / "data"
PARITY_CASES = ["hybridpoint_3dmatch", "hybridpoint_kitti_small", "geotransformer_3dmatch_small"]
HYBRIDPOINT_CASES = ["hybridpoint_3dmatch", "hybridpoint_kitti_small"]  # hybrid nodes (the others: superpoints)
UNITS_CASES = HYBRIDPOINT_CASES  # the cases with a units.npz

# The platform the parity vectors were made on. ../shared/parity/README.md gives only the versions (torch
# 2.13.0+cpu, numpy 2.4, a shared 2-core VM); the rest is inferred: the whole suite, bitwise checks included,
# passed on the development VM (Intel Xeon, AVX-512), whose fingerprint this is, and failed bitwise on an AMD
# EPYC (AVX2, OpenBLAS Haswell kernels), issue #11.
VECTORS_PLATFORM = {
    "torch_cpu_capability": "AVX512",
    "numpy_blas_core": "SkylakeX",
    "mkl_enable_instructions": "",
    "torch": "2.13.0",
    "numpy": "2.4",
}


def _numpy_blas_core() -> str:
    """The BLAS kernel set numpy's OpenBLAS chose at run time (``OPENBLAS_CORETYPE`` can force it)."""
    import numpy.linalg  # noqa: F401  (loads the BLAS library)

    try:
        from threadpoolctl import threadpool_info

        for lib in threadpool_info():
            if lib.get("internal_api") == "openblas" and "numpy" in lib.get("filepath", ""):
                return str(lib.get("architecture"))
    except ImportError:
        pass
    try:  # without threadpoolctl: ask the loaded library directly (Linux)
        with open("/proc/self/maps") as maps:
            paths = {line.split()[-1] for line in maps if "openblas" in line and "numpy" in line}
        for path in sorted(paths):
            lib = ctypes.CDLL(path)
            for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename", "openblas_get_corename"):
                fn = getattr(lib, name, None)
                if fn is not None:
                    fn.restype = ctypes.c_char_p
                    return fn().decode()
    except OSError:
        pass
    return "unknown"


@functools.lru_cache(maxsize=1)
def platform_fingerprint() -> dict[str, str]:
    """What decides the float round-off of the parity stages on this machine."""
    import torch

    return {
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "numpy_blas_core": _numpy_blas_core(),
        "mkl_enable_instructions": os.environ.get("MKL_ENABLE_INSTRUCTIONS", ""),
        "torch": torch.__version__.split("+")[0],
        "numpy": ".".join(np.__version__.split(".")[:2]),
    }


def is_vectors_platform() -> bool:
    return platform_fingerprint() == VECTORS_PLATFORM


def pytest_configure(config) -> None:
    config.addinivalue_line("markers", "slow: takes over ~40 s on the 2-core development VM (still in the default run)")


def pytest_report_header(config) -> str:
    mode = "bitwise" if is_vectors_platform() else f"tolerance (vectors made on {VECTORS_PLATFORM})"
    return f"platform fingerprint: {platform_fingerprint()}; parity checks: {mode}"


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


@pytest.fixture(scope="session")
def bitwise() -> bool:
    """True on the platform the vectors were made on: bitwise checks hold there."""
    return is_vectors_platform()


_MODELS: dict[str, "torch.nn.Module"] = {}


def model_for(case: Case):
    """The case's reference model (weights and config of the parity vectors), loaded once per session."""
    from hybridpoint.model.checkpoint import load_checkpoint

    if case.name not in _MODELS:
        model = load_checkpoint(case.root / "weights.pth.tar", config=case.root / "config.json")
        _MODELS[case.name] = model.eval()
    return _MODELS[case.name]


@pytest.fixture
def shared_data() -> Path:
    return require(DATA)
