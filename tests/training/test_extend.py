"""training/extend.py: a run continued with shape features starts exactly where the old run stopped."""

from __future__ import annotations

import shutil

import pytest
import torch

from hybridpoint.config import load_config_file
from hybridpoint.errors import CheckpointError
from hybridpoint.model.checkpoint import read_state_dict
from hybridpoint.training.extend import FIRST_KPCONV, add_shape_features
from hybridpoint.training.trainer import read_history
from tests.training.test_trainer import data_root, make_trainer, one_thread, tiny_cfg  # noqa: F401


def test_the_extended_run_resumes_where_the_old_one_stopped(data_root, tmp_path):  # noqa: F811
    cfg = tiny_cfg(learning_rate=1e-3).replace(backbone={"local_frames": True})
    common = dict(checkpoint_every_steps=2, deterministic=True, augment=True, max_epochs=2)
    make_trainer(cfg, data_root, tmp_path / "old", max_steps=2, **common).fit()
    shutil.copytree(tmp_path / "old", tmp_path / "same")

    new_cfg = add_shape_features(tmp_path / "old", tmp_path / "new")
    assert new_cfg.backbone.shape_features and new_cfg.name.endswith("-shape")
    assert load_config_file(tmp_path / "new" / "config.json") == new_cfg
    weights, _ = read_state_dict(tmp_path / "new" / "last" / "model.safetensors")
    assert weights[FIRST_KPCONV].shape[1] == 4 and not weights[FIRST_KPCONV][:, 1:].any()

    make_trainer(cfg, data_root, tmp_path / "same", max_steps=3, **common).fit(resume=True)
    make_trainer(new_cfg, data_root, tmp_path / "new", max_steps=3, **common).fit(resume=True)
    same, new = read_history(tmp_path / "same"), read_history(tmp_path / "new")
    assert [r["step"] for r in new] == [1, 2, 3]
    # step 3: the same pair, augmentation and weights (the new channels weigh zero) -> the same loss
    assert new[2]["loss"] == pytest.approx(same[2]["loss"], rel=1e-4)
    moved, _ = read_state_dict(tmp_path / "new" / "last" / "model.safetensors")
    assert moved[FIRST_KPCONV][:, 1:].abs().sum() > 0  # and then it learns to use them


def test_extending_refuses_to_overwrite_or_to_extend_twice(data_root, tmp_path):  # noqa: F811
    cfg = tiny_cfg(learning_rate=1e-3).replace(backbone={"local_frames": True})
    make_trainer(cfg, data_root, tmp_path / "old", max_steps=1, checkpoint_every_steps=1).fit()
    add_shape_features(tmp_path / "old", tmp_path / "new")
    with pytest.raises(CheckpointError, match="exists"):
        add_shape_features(tmp_path / "old", tmp_path / "new")
    with pytest.raises(CheckpointError, match="without shape features"):
        add_shape_features(tmp_path / "new", tmp_path / "newer")
    with pytest.raises(CheckpointError, match="not found"):
        add_shape_features(tmp_path / "missing", tmp_path / "other")
