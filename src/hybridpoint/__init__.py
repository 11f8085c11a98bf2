"""HybridPoint: point-cloud registration with hybrid point sampling and dual-classes patch matching.

    import hybridpoint
    result = hybridpoint.register("src.ply", "ref.ply")      # the shipped indoor model
    result.transform   # (4, 4): maps src into ref
    model = hybridpoint.load_model(weights="hybridpoint_3dmatch.pth.tar")   # an official checkpoint
"""

from .api import RegistrationResult, apply_transform, invert_transform, load_model, register
from .config import Config, get_config, preset_names
from .errors import (CheckpointError, ConfigError, FileFormatError, HybridPointError, PointCloudError,
                     RegistrationError)
from .runtime import tune_allocator

__version__ = "0.1.0"

__all__ = [
    "CheckpointError", "Config", "ConfigError", "FileFormatError", "HybridPointError", "PointCloudError",
    "RegistrationError", "RegistrationResult", "__version__", "apply_transform", "get_config", "invert_transform",
    "load_model", "preset_names", "register", "tune_allocator",
]
