"""The registry of shipped models (timm-style): name → safetensors file inside the package."""

from __future__ import annotations

from pathlib import Path

from .config import Config, get_config
from .errors import CheckpointError

WEIGHTS_DIR = Path(__file__).parent / "weights"
MODELS = {
    "indoor": "indoor.safetensors",  # 3dmatch-like presets
    "outdoor": "outdoor.safetensors",  # kitti-like presets
}


def model_name_for(config: str | Path | Config | None) -> str:
    """'indoor' or 'outdoor' for a model name, preset or config."""
    if config is None:
        return "indoor"
    if isinstance(config, str) and config in MODELS:
        return config
    cfg = get_config(config)
    return "outdoor" if cfg.pyramid.init_voxel_size >= 0.1 else "indoor"


def default_weights_path(config: str | Path | Config | None = None) -> Path:
    """Path of the shipped weights for ``config``; a clear error when they are not installed."""
    name = model_name_for(config)
    path = WEIGHTS_DIR / MODELS[name]
    if not path.is_file():
        raise CheckpointError(
            f"the default '{name}' weights are not installed ({path} is missing): no default weights ship in this "
            "version yet — pass --weights with an official HybridPoint/GeoTransformer checkpoint or one you trained")
    return path


def available_models() -> dict[str, bool]:
    """Shipped model names and whether their weights are present."""
    return {name: (WEIGHTS_DIR / file).is_file() for name, file in MODELS.items()}
