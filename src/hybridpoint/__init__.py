"""HybridPoint: point-cloud registration with hybrid point sampling and dual-classes patch matching.

    import hybridpoint
    model = hybridpoint.load_model(weights="hybridpoint_3dmatch.pth.tar")
    result = hybridpoint.register("src.ply", "ref.ply", model)
    result.transform   # (4, 4): maps src into ref
"""

from .api import RegistrationResult, apply_transform, invert_transform, load_model, register
from .config import Config, get_config, preset_names
from .errors import (CheckpointError, ConfigError, FileFormatError, HybridPointError, PointCloudError,
                     RegistrationError)

__version__ = "0.1.0"

__all__ = [
    "CheckpointError", "Config", "ConfigError", "FileFormatError", "HybridPointError", "PointCloudError",
    "RegistrationError", "RegistrationResult", "__version__", "apply_transform", "get_config", "invert_transform",
    "load_model", "preset_names", "register",
]
