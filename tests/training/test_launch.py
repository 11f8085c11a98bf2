"""The training entry point (``python -m hybridpoint.training.launch``) run in-process, single process."""

from __future__ import annotations

import torch

from hybridpoint.config import get_config
from hybridpoint.model.checkpoint import create_model, read_state_dict, save_checkpoint
from hybridpoint.training import launch


def test_init_warm_starts_from_given_weights(tmp_path):
    cfg = get_config("indoor-small")
    init = save_checkpoint(create_model(cfg, seed=5), tmp_path / "init.safetensors")
    launch.main(["--dataset", "synthetic-indoor", "--root", str(tmp_path / "cache"), "--num-pairs", "2",
                 "--config", "indoor-small", "--out", str(tmp_path / "run"), "--workers", "0",
                 "--max-steps", "1", "--init", str(init)])
    trained, _ = read_state_dict(tmp_path / "run" / "last" / "model.safetensors")
    start, _ = read_state_dict(init)
    fresh = create_model(cfg, cfg.train.seed).state_dict()
    key = "backbone.encoder1_1.KPConv.kernel_points"  # a buffer: training never changes it
    assert torch.equal(trained[key], start[key]) and not torch.equal(trained[key], fresh[key])
    weight = "backbone.encoder2_2.KPConv.weights"  # one optimiser step away from the start
    assert (trained[weight] - start[weight]).abs().max() < 1e-3 < (fresh[weight] - start[weight]).abs().max()
