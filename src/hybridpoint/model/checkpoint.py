"""Checkpoints: the official HybridPoint / GeoTransformer container and our own safetensors files.

Official: ``torch.save({'epoch', 'iteration', 'model': state_dict})`` with the reference's key names.
Ours: a safetensors file whose metadata holds the config JSON (``hybridpoint_config``) and the format version,
so a checkpoint carries its architecture and neighbour limits.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from ..config import Config, get_config
from ..errors import CheckpointError
from .hybridpoint import HybridPoint

FORMAT_VERSION = "1"


def create_model(cfg: Config | str = "3dmatch", seed: int | None = None) -> HybridPoint:
    """A freshly initialised model (random weights, new kernel dispositions)."""
    cfg = get_config(cfg)
    if seed is not None:
        torch.manual_seed(seed)
    model = HybridPoint(cfg)
    model.backbone.reset_kernel_points(seed)
    return model


def read_state_dict(path: str | Path) -> tuple[dict[str, torch.Tensor], Config | None]:
    """Read an official ``.pth``/``.pth.tar`` container or one of our ``.safetensors`` files.

    Returns the state dict and the embedded config (None for official checkpoints).
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: checkpoint not found")
    if path.is_dir():
        raise CheckpointError(f"{path}: is a directory, not a checkpoint file")
    if path.suffix == ".safetensors":
        return _read_safetensors(path)
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise CheckpointError(f"{path}: not a readable PyTorch checkpoint ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else 'corrupt'})") from None
    if isinstance(blob, dict) and "model" in blob and isinstance(blob["model"], dict):
        state = blob["model"]
    elif isinstance(blob, dict) and blob and all(isinstance(v, torch.Tensor) for v in blob.values()):
        state = blob
    else:
        raise CheckpointError(f"{path}: no state dict found (expected {{'model': state_dict, ...}})")
    return state, None


def _read_safetensors(path: Path) -> tuple[dict[str, torch.Tensor], Config | None]:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: corrupt safetensors file ({str(exc).splitlines()[0]})") from None
    cfg = None
    if "hybridpoint_config" in meta:
        try:
            cfg = Config.from_dict(json.loads(meta["hybridpoint_config"]))
        except (ValueError, TypeError) as exc:
            raise CheckpointError(f"{path}: embedded config is invalid ({exc})") from None
    state = {k: v.float() if v.is_floating_point() else v for k, v in state.items()}
    return state, cfg


def load_state_dict_strict(model: HybridPoint, state: dict[str, torch.Tensor], source: str = "checkpoint") -> None:
    """Load strictly, with one line naming missing / unexpected keys and shape mismatches."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} vs model {tuple(v.shape)}" for k, v in own.items()
              if k in state and tuple(state[k].shape) != tuple(v.shape)]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing keys (e.g. {', '.join(missing[:3])})")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys (e.g. {', '.join(unexpected[:3])})")
    if shapes:
        problems.append(f"{len(shapes)} shape mismatches (e.g. {'; '.join(shapes[:2])})")
    if problems:
        hint = ""
        if any(k.startswith("in_project") for k in missing + unexpected):
            hint = " — a HybridPoint checkpoint needs a HybridPoint config and a GeoTransformer one a geotransformer preset"
        raise CheckpointError(f"{source} does not match the model: {'; '.join(problems)}{hint}")
    model.load_state_dict(state, strict=True)


def save_checkpoint(model: HybridPoint, path: str | Path, half: bool = False, extra: dict | None = None) -> Path:
    """Write our safetensors checkpoint (config embedded) atomically. ``half`` stores floats as fp16."""
    from safetensors.torch import save

    from ..utils.files import atomic_write

    path = Path(path)
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().cpu().contiguous()
             for k, v in model.state_dict().items()}
    meta = {"hybridpoint_config": model.cfg.to_json(), "format_version": FORMAT_VERSION}
    if extra:
        meta.update({k: json.dumps(v) for k, v in extra.items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "wb") as f:
        f.write(save(state, metadata=meta))
    return path


def load_checkpoint(path: str | Path, config: Config | str | None = None) -> HybridPoint:
    """A model with the weights of ``path``; the config comes from ``config``, else from the checkpoint."""
    state, embedded = read_state_dict(path)
    if config is not None:
        cfg = get_config(config)
    elif embedded is not None:
        cfg = embedded
    else:
        cfg = _guess_official_config(state)
    model = HybridPoint(cfg)
    load_state_dict_strict(model, state, source=str(path))
    return model


def _guess_official_config(state: dict[str, torch.Tensor]) -> Config:
    """Official checkpoints carry no config: tell 3DMatch / KITTI and HybridPoint / GeoTransformer apart by keys."""
    kitti = any(k.startswith("backbone.encoder5_") for k in state)
    hybrid = "in_project.weight" in state
    name = ("" if hybrid else "geotransformer-") + ("kitti" if kitti else "3dmatch")
    return get_config(name)
