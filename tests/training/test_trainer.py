"""The trainer on a tiny model and synthetic 3DMatch-format pairs (written to tmp_path).

The tiny config (8-channel backbone, 32-d transformer, 32 sampled patches of 32 points, 10 Sinkhorn
iterations) keeps a step at ~0.3 s on 2 cores; nothing here depends on the model size. Resume is compared
bit for bit: deterministic mode, same process, same thread count.
"""

from __future__ import annotations

import errno
import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import hybridpoint.training.trainer as trainer_mod
from hybridpoint.config import get_config
from hybridpoint.data.datasets import ThreeDMatchDataset
from hybridpoint.errors import CheckpointError
from hybridpoint.model.checkpoint import create_model, read_state_dict
from hybridpoint.training.trainer import Trainer, TrainingError, read_history, registration_metrics
from tests.data.test_datasets import synthetic_pair, write_3dmatch



@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One intra-op thread: ~2.5x faster than two on the shared, oversubscribed test machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny_cfg(**train):
    return get_config(
        "3dmatch",
        backbone={"init_dim": 8, "output_dim": 32, "group_norm": 4},
        transformer={"input_dim": 128, "hidden_dim": 32, "output_dim": 32},
        pyramid={"neighbor_limits": [20, 20, 20, 20]},
        coarse={"num_targets": 32},
        fine={"num_points_in_patch": 32, "num_sinkhorn_iterations": 10},
        train=train,
    )


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("pairs")
    return write_3dmatch(root, [synthetic_pair(seed, 1500) for seed in range(3)])


def make_trainer(cfg, root, out, augment=False, **kwargs) -> Trainer:
    ds = ThreeDMatchDataset(root, split="train", config=cfg, augment=augment)
    kwargs.setdefault("progress", False)
    kwargs.setdefault("tensorboard", False)
    return Trainer(cfg, create_model(cfg, seed=0), ds, out_dir=out, **kwargs)


def losses(out) -> list:
    return [r["loss"] for r in read_history(out)]


def test_short_run_overfits_two_pairs(data_root, tmp_path):
    cfg = tiny_cfg(learning_rate=1e-3, lr_decay=0.5, lr_decay_steps=3)
    ds = ThreeDMatchDataset(data_root, split="train", config=cfg)
    ds.entries = ds.entries[:2]
    trainer = Trainer(cfg, create_model(cfg, seed=0), ds, out_dir=tmp_path, max_epochs=8, progress=True,
                      tensorboard=True)
    result = trainer.fit()
    hist = read_history(tmp_path)
    assert len(hist) == 16 and result["global_step"] == 16
    assert all(math.isfinite(r["loss"]) for r in hist)
    # The first step's loss again, same pair and same GT-patch sampling (rng of epoch 0, step 0), with the
    # trained weights: sampling noise cancels, so the drop is the training's (measured: ~3.8 -> ~2.7).
    first = next(iter(trainer._loader(trainer._epoch_batches(0)[:1], ds)))
    with torch.no_grad():
        _, after, _ = trainer._forward_losses(first, 0, 0)
    assert float(after["loss"]) < 0.85 * hist[0]["loss"]
    assert float(after["coarse_loss"]) < 0.75 * hist[0]["coarse_loss"]
    # StepLR: lr * 0.5 ** (epoch // 3)
    assert [r["lr"] for r in hist[::2]] == pytest.approx([1e-3 * 0.5 ** (e // 3) for e in range(8)])
    assert (tmp_path / "last" / "model.safetensors").is_file() and (tmp_path / "epoch-007.safetensors").is_file()
    assert any((tmp_path / "tensorboard").iterdir())
    state, embedded = read_state_dict(tmp_path / "last" / "model.safetensors")
    assert embedded.pyramid.neighbor_limits == [20, 20, 20, 20]  # limits ship with the checkpoint
    # the unused in_project layer is frozen, as in the reference (it never gets a gradient there)
    assert torch.equal(state["in_project.weight"], create_model(cfg, seed=0).state_dict()["in_project.weight"])


class Crash(Exception):
    pass


def test_kill_and_resume_reproduces_the_uninterrupted_run(data_root, tmp_path):
    cfg = tiny_cfg(learning_rate=1e-3)
    common = dict(max_epochs=2, checkpoint_every_steps=2, accumulation_steps=2, deterministic=True, augment=True)
    full = make_trainer(cfg, data_root, tmp_path / "full", **common)
    full.fit()

    def crash(record):
        if record["step"] == 5:  # after the step-4 checkpoint, before the next one
            raise Crash()

    with pytest.raises(Crash):
        make_trainer(cfg, data_root, tmp_path / "split", step_callback=crash, **common).fit()
    assert len(losses(tmp_path / "split")) == 5
    resumed = make_trainer(cfg, data_root, tmp_path / "split", **common)
    resumed.fit(resume=True)
    a, b = read_history(tmp_path / "full"), read_history(tmp_path / "split")
    assert [r["step"] for r in b] == list(range(1, 7))  # the crashed run's step 5 was replaced, not duplicated
    assert [r["loss"] for r in a] == [r["loss"] for r in b]  # bitwise
    assert [r["fine_loss"] for r in a] == [r["fine_loss"] for r in b]
    wa, _ = read_state_dict(tmp_path / "full" / "last" / "model.safetensors")
    wb, _ = read_state_dict(tmp_path / "split" / "last" / "model.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    sa = torch.load(tmp_path / "full" / "last" / "trainer_state.pt", weights_only=True)
    sb = torch.load(tmp_path / "split" / "last" / "trainer_state.pt", weights_only=True)
    assert sa["global_step"] == sb["global_step"] == 6 and sa["epoch"] == sb["epoch"] == 2
    assert sa["scheduler"] == sb["scheduler"]


def _ddp_worker(rank: int, world_size: int, root: str, out: str) -> None:
    cfg = tiny_cfg(learning_rate=1e-3)
    trainer = make_trainer(cfg, Path(root), Path(out) / "run", max_steps=1, max_epochs=1)
    trainer.fit()
    torch.save(trainer.module.state_dict(), Path(out) / f"rank{rank}.pt")
    if rank == 1:
        torch.save(trainer.permutation, Path(out) / "perm.pt")


def test_two_process_ddp_step_keeps_ranks_identical(data_root, tmp_path):
    from hybridpoint.utils.distributed import shard_indices, spawn

    spawn(_ddp_worker, 2, str(data_root), str(tmp_path))
    w0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    w1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    init = create_model(tiny_cfg(), seed=0).state_dict()
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    assert sum(not torch.equal(w0[k], init[k]) for k in w0) > 10  # the step did update the weights
    assert len(read_history(tmp_path / "run")) == 1  # only rank 0 logs
    # the ranks saw different pairs: DistributedSampler-style sharding of one permutation (3 pairs -> 2 + 2)
    perm = np.asarray(torch.load(tmp_path / "perm.pt", weights_only=False))
    assert sorted(set(shard_indices(perm, 0, 2)) | set(shard_indices(perm, 1, 2))) == [0, 1, 2]
    assert shard_indices(perm, 0, 2)[0] != shard_indices(perm, 1, 2)[0]


def test_corrupt_sample_is_skipped_with_a_warning(data_root, tmp_path, caplog):
    root = write_3dmatch(tmp_path / "data", [synthetic_pair(s, 1200) for s in range(2)])
    bad = root / "data" / "train" / "synthetic-scene" / "cloud_bin_3.pth"
    bad.write_bytes(b"truncated")
    with caplog.at_level(logging.WARNING):
        # one DataLoader worker process: the sample is read (and found bad) there, the trainer logs it here
        make_trainer(tiny_cfg(), root, tmp_path / "run", max_epochs=1, num_workers=1).fit()
    assert "skipping bad sample" in caplog.text and "cloud_bin_3.pth" in caplog.text
    hist = read_history(tmp_path / "run")
    assert len(hist) == 2 and sum(r.get("skipped") is not None for r in hist) == 1
    assert [r["loss"] is not None for r in hist].count(True) == 1


def test_nan_loss_is_skipped_then_stops_after_ten(data_root, tmp_path, monkeypatch, caplog):
    trainer = make_trainer(tiny_cfg(), data_root, tmp_path / "run", max_epochs=5, tensorboard=True)
    before = {k: v.clone() for k, v in trainer.module.state_dict().items()}
    calls = []

    def nan_losses(self, item, epoch, it):
        calls.append(it)
        nan = torch.tensor(float("nan"), requires_grad=True)
        return nan, {k: nan for k in trainer_mod.LOSS_KEYS}, None

    monkeypatch.setattr(Trainer, "_forward_losses", nan_losses)
    monkeypatch.setitem(__import__("sys").modules, "torch.utils.tensorboard", None)  # not installed
    with caplog.at_level(logging.WARNING, logger="hybridpoint.training"), \
            pytest.raises(TrainingError, match="10 consecutive steps with a non-finite loss"):
        trainer.fit()
    assert len(calls) == 10
    assert "non-finite loss; step skipped (1 in a row)" in caplog.text
    assert "TensorBoard logging disabled" in caplog.text
    assert all(torch.equal(before[k], v) for k, v in trainer.module.state_dict().items())  # no update
    assert all(r["skipped"] == "non-finite loss" for r in read_history(tmp_path / "run"))


def test_checkpoint_never_half_written(data_root, tmp_path, monkeypatch):
    trainer = make_trainer(tiny_cfg(), data_root, tmp_path, max_steps=1)
    trainer.fit()
    last = tmp_path / "last"
    before = {p.name: p.read_bytes() for p in last.iterdir()}

    def full_disk(obj, f, *args, **kwargs):
        f.write(b"partial bytes")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(trainer_mod.torch, "save", full_disk)
    trainer.global_step += 1
    with pytest.raises(CheckpointError, match="No space left on device.*intact"):
        trainer.save_state()
    assert {p.name: p.read_bytes() for p in last.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no temp leftovers
    monkeypatch.undo()
    # a crash between the two renames leaves last.old, which resume falls back to
    last.rename(tmp_path / "last.old")
    resumed = make_trainer(tiny_cfg(), data_root, tmp_path, max_steps=1)
    resumed.load_state(resumed._last_dir())
    assert resumed.global_step == 1


def test_validation_reports_losses_and_recall(data_root, tmp_path):
    cfg = tiny_cfg()
    trainer = make_trainer(cfg, data_root, tmp_path, max_epochs=1)
    trainer.val_dataset = ThreeDMatchDataset(data_root, split="train", config=cfg)
    result = trainer.fit()
    val = result["val"]
    assert val["num_pairs"] == 3 and 0.0 <= val["registration_recall"] <= 1.0
    assert math.isfinite(val["loss"]) and math.isfinite(val["coarse_loss"])
    records = [json.loads(l) for l in (tmp_path / "history.jsonl").read_text().splitlines()]
    assert records[-1]["type"] == "val" and records[-1]["epoch"] == 0


def test_neighbor_limits_are_calibrated_when_unset(data_root, tmp_path):
    from hybridpoint.data.pyramid import calibrate_neighbor_limits

    cfg = tiny_cfg().replace(pyramid={"neighbor_limits": None})
    trainer = make_trainer(cfg, data_root, tmp_path)
    expected = calibrate_neighbor_limits(ThreeDMatchDataset(data_root, config=cfg).pairs(), cfg)
    assert trainer.neighbor_limits == expected and len(expected) == 4
    assert trainer.module.cfg.pyramid.neighbor_limits == expected  # saved into every checkpoint


def test_registration_metrics_by_hand():
    src = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0]])
    gt = np.eye(4)
    est = np.eye(4)
    est[:3, 3] = [0.1, 0, 0]
    assert registration_metrics(est, gt, src) == pytest.approx((0.1, 0.0, 0.1))
    c, s = np.cos(np.radians(10)), np.sin(np.radians(10))
    est = np.eye(4)
    est[:2, :2] = [[c, -s], [s, c]]
    rmse, rre, rte = registration_metrics(est, gt, src)
    # |R p - p| = 2 sin(5°) |p| for p in the rotation plane: mean over |p| = 0, 1, 2
    assert rre == pytest.approx(10.0) and rte == 0.0
    assert rmse == pytest.approx(2 * np.sin(np.radians(5)) * (0 + 1 + 2) / 3)
