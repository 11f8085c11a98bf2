"""The registry of shipped models (timm-style): name → safetensors file inside the package.

``indoor`` (3DMatch-like scans, 2.5 cm voxels) and ``outdoor`` (KITTI-like LiDAR, 0.3 m voxels) are the
``indoor-small`` / ``outdoor-small`` presets trained on the project's synthetic data (see the README's
"Shipped models"); they are stored as float32 safetensors with their config embedded.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from .config import Config, get_config
from .errors import CheckpointError

if TYPE_CHECKING:
    from .model.hybridpoint import HybridPoint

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
    """Path of the shipped weights for ``config`` (a model name, preset or config); a clear error when the
    file is missing."""
    name = model_name_for(config)
    path = WEIGHTS_DIR / MODELS[name]
    if not path.is_file():
        raise CheckpointError(
            f"the default '{name}' weights are missing ({path}): reinstall hybridpoint (pip install --force-reinstall "
            "hybridpoint) or pass --weights with an official HybridPoint/GeoTransformer checkpoint or one you trained")
    return path


def available_models() -> dict[str, bool]:
    """Shipped model names and whether their weights are present."""
    return {name: (WEIGHTS_DIR / file).is_file() for name, file in MODELS.items()}


def install_weights(checkpoint: "str | Path | HybridPoint", name: str, half: bool = False,
                    extra: dict | None = None) -> Path:
    """Copy a trained checkpoint (ours or official; a path or a loaded model) into the package as the shipped
    model ``name``.

    ``half`` stores fp16 (loaded back as float32); the embedded config travels along. Returns the written path.
    """
    from .model.checkpoint import load_checkpoint, save_checkpoint
    from .model.hybridpoint import HybridPoint

    if name not in MODELS:
        raise CheckpointError(f"unknown shipped model '{name}' (use {' or '.join(MODELS)})")
    model = checkpoint if isinstance(checkpoint, HybridPoint) else load_checkpoint(checkpoint)
    return save_checkpoint(model, WEIGHTS_DIR / MODELS[name], half=half, extra=extra)
