"""Continue a training run with a backbone that sees more input channels (``backbone.shape_features``).

The first KPConv gains zero weights for the new channels, and Adam's moments for those weights start at zero, so
the extended run begins exactly where the old one stopped (same outputs, schedule, position and RNG) and only
learns to use the new inputs from there: an A/B against the old run continued as it is."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch

from ..config import Config
from ..errors import CheckpointError
from ..model.checkpoint import create_model, load_state_dict_strict, read_state_dict, save_checkpoint
from ..utils.files import atomic_write

FIRST_KPCONV = "backbone.encoder1_1.KPConv.weights"


def add_shape_features(run: str | Path, out: str | Path) -> Config:
    """Write ``out`` (config.json, history.jsonl, last/) from the run folder ``run``: its last checkpoint with
    ``backbone.shape_features`` on. Returns the new config; ``out`` must not hold a checkpoint yet."""
    run, out = Path(run), Path(out)
    if (out / "last").exists():
        raise CheckpointError(f"{out}/last exists: not overwriting a run")
    try:
        state, cfg = read_state_dict(run / "last" / "model.safetensors")
        trainer_state = torch.load(run / "last" / "trainer_state.pt", map_location="cpu", weights_only=True)
    except FileNotFoundError as exc:
        raise CheckpointError(f"{run}: no checkpoint to extend ({exc.filename} missing)") from None
    if cfg is None or cfg.backbone.shape_features:
        raise CheckpointError(f"{run}: not a checkpoint of ours without shape features")
    cfg = Config.from_dict({**cfg.to_dict(), "name": f"{cfg.name}-shape"}).replace(backbone={"shape_features": True})
    model = create_model(cfg, seed=0)
    old = state[FIRST_KPCONV]  # (K, C_in, C_out)
    state[FIRST_KPCONV] = _widen(old, model.state_dict()[FIRST_KPCONV].shape)
    load_state_dict_strict(model, state, source=str(run))
    moments = [s for s in trainer_state["optimizer"]["state"].values() if s["exp_avg"].shape == old.shape]
    if len(moments) != 1:  # the first KPConv's (K, 1, C) shape is its alone in our architectures
        raise CheckpointError(f"{run}: cannot tell the first KPConv's optimiser state ({len(moments)} candidates)")
    for key in ("exp_avg", "exp_avg_sq"):
        moments[0][key] = _widen(moments[0][key], state[FIRST_KPCONV].shape)
    trainer_state["config"] = cfg.to_json()

    (out / "last").mkdir(parents=True, exist_ok=True)
    save_checkpoint(model, out / "last" / "model.safetensors",
                    extra={"global_step": trainer_state["global_step"], "epoch": trainer_state["epoch"]})
    with atomic_write(out / "last" / "trainer_state.pt") as f:
        torch.save(trainer_state, f)
    with atomic_write(out / "config.json", "w") as f:
        f.write(json.dumps(cfg.to_dict(), indent=2) + "\n")
    if (run / "history.jsonl").is_file():
        shutil.copyfile(run / "history.jsonl", out / "history.jsonl")
    return cfg


def _widen(weights: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """(K, C, D) -> ``shape`` (K, C', D), C' >= C: the old input channels first, zeros after."""
    wide = weights.new_zeros(shape)
    wide[:, :weights.shape[1]] = weights
    return wide
