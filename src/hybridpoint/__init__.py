"""HybridPoint: point-cloud registration with hybrid point sampling and dual-classes patch matching.

    import hybridpoint
    result = hybridpoint.register("src.ply", "ref.ply")      # the shipped model that fits the clouds' extent
    result.transform   # (4, 4): maps src into ref
    model = hybridpoint.load_model(weights="hybridpoint_3dmatch.pth.tar")   # an official checkpoint

The torch-backed names (``register``, ``load_model``, ...) are imported on first use, so that
``import hybridpoint`` (and ``hybridpoint --help``) does not pay for importing torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .config import Config, get_config, preset_names
from .errors import (CheckpointError, ConfigError, FileFormatError, HybridPointError, PointCloudError,
                     RegistrationError)
from .runtime import tune_allocator

__version__ = "0.1.0"

_LAZY = {name: ".api" for name in ("RegistrationResult", "apply_transform", "invert_transform", "load_model",
                                   "register")}

if TYPE_CHECKING:
    from .api import RegistrationResult, apply_transform, invert_transform, load_model, register

__all__ = [
    "CheckpointError", "Config", "ConfigError", "FileFormatError", "HybridPointError", "PointCloudError",
    "RegistrationError", "RegistrationResult", "__version__", "apply_transform", "get_config", "invert_transform",
    "load_model", "preset_names", "register", "tune_allocator",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    try:  # ``hybridpoint.api`` etc. without importing them first, as when this file imported them eagerly
        return importlib.import_module(f".{name}", __name__)
    except ModuleNotFoundError as exc:
        if exc.name != f"{__name__}.{name}":
            raise
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
