"""The training loop (ARCHITECTURE.md §7: GeoTransformer's Adam + StepLR schedule) with exact resume.

Layout of ``out_dir``::

    last/model.safetensors       weights (our format, config + neighbour limits embedded)
    last/trainer_state.pt        optimiser, scheduler, position (epoch, step in epoch, global step), RNG states,
                                 the epoch's data permutation; written with the weights as one directory swap
    epoch-XXX.safetensors        weights after each epoch
    history.jsonl                one JSON record per step ({"type": "train", ...}) and per validation
    tensorboard/                 TensorBoard scalars (when the ``tensorboard`` package is installed)

Exact resume: the data order is the trainer's own permutation per epoch (``default_rng([seed, epoch])``), not
DataLoader shuffling; augmentation is seeded per ``(seed, epoch, index)`` (dataset key ``(index, epoch)``) and
the GT node-pair sampling of ``model.forward`` per ``(seed, epoch, step, rank)``, so nothing depends on worker
scheduling or on what happened before the checkpoint. With ``deterministic=True`` a resumed run reproduces the
uninterrupted run's losses bit for bit (same machine, same thread count).

Gradient accumulation: an optimiser step every ``accumulation_steps`` iterations (and at the end of an
epoch); checkpoints are written only at those boundaries. If the iteration that closes a window is skipped
(bad batch, NaN loss), the window's gradients are discarded on every rank.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import random
import shutil
import sys
import time
import warnings
from functools import partial
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ..config import Config, get_config
from ..data.collate import collate_pairs
from ..data.datasets import PairDataset
from ..utils.distributed import all_reduce_sum, all_true, barrier, dist_info, shard_indices
from ..utils.files import atomic_write
from ..errors import CheckpointError, ConfigError, TrainingError
from ..model.checkpoint import load_state_dict_strict, read_state_dict, save_checkpoint
from .losses import registration_loss

log = logging.getLogger("hybridpoint.training")

STATE_FORMAT = 1
LOSS_KEYS = ("loss", "coarse_loss", "fine_loss")


def epoch_permutation(seed: int, epoch: int, n: int) -> np.ndarray:
    """The data order of one epoch: (n,) int64, a function of ``(seed, epoch)`` only."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(epoch)]).permutation(n).astype(np.int64)


def registration_metrics(est: np.ndarray, gt: np.ndarray, src_points: np.ndarray) -> tuple[float, float, float]:
    """The reference Evaluator's registration error of one pair.

    Args: est, gt (4, 4) src → ref; src_points (N, 3) the source cloud.
    Returns: ``(rmse, rre_deg, rte)`` with rmse the mean distance between ``src`` and ``inv(gt) @ est @ src``
    (the reference calls it RMSE), RRE = arccos((tr(R_est^T R_gt) - 1) / 2) in degrees, RTE = |t_est - t_gt|.
    """
    est, gt = np.asarray(est, np.float64), np.asarray(gt, np.float64)
    realign = np.linalg.inv(gt) @ est
    src = np.asarray(src_points, np.float64)
    rmse = float(np.linalg.norm(src @ realign[:3, :3].T + realign[:3, 3] - src, axis=1).mean())
    cos = np.clip((np.trace(est[:3, :3].T @ gt[:3, :3]) - 1) / 2, -1.0, 1.0)
    return rmse, float(np.degrees(np.arccos(cos))), float(np.linalg.norm(est[:3, 3] - gt[:3, 3]))


def to_device(obj: Any, device: torch.device) -> Any:
    """Move every tensor of a nested dict / list to ``device``."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, dict):
        return {k: to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_device(v, device) for v in obj)
    return obj


class Trainer:
    """Train a HybridPoint model on a pair dataset.

    Args:
        config: model/training config (``train``: lr, weight decay, StepLR γ every ``lr_decay_steps`` epochs,
            ``max_epoch``, ``batch_size``, ``accumulation_steps``, ``seed``).
        model: the model to train (e.g. ``create_model(cfg, seed)``); moved to ``device``.
        train_dataset, val_dataset: :class:`~hybridpoint.data.datasets.PairDataset`s (keys ``(index, epoch)``).
            The trainer sets ``train_dataset.seed = seed``.
        out_dir: checkpoints, ``history.jsonl``, TensorBoard logs.
        batch_size, accumulation_steps, seed: default the config's.
        deterministic: ``torch.use_deterministic_algorithms`` (and cuDNN/cuBLAS settings) for bitwise resume.
        checkpoint_every_steps: also checkpoint every N iterations (besides every epoch).
        num_workers: DataLoader worker processes (the pyramid and the hybrid sampler run there).
        neighbor_limits: pyramid limits; default the config's, else calibrated on the training set.
        max_epochs: default ``config.train.max_epoch``; max_steps: stop (with a checkpoint) after N iterations.
        tensorboard, progress: TensorBoard logging and a tqdm bar (stderr) on rank 0.
        step_callback: called with every step record (a dict) after it is logged.
        max_bad_steps: stop with :class:`TrainingError` after this many consecutive non-finite steps.
    """

    def __init__(self, config: Config | str, model: torch.nn.Module, train_dataset: PairDataset,
                 val_dataset: PairDataset | None = None, out_dir: str | Path = "runs/hybridpoint",
                 device: str | torch.device = "cpu", batch_size: int | None = None,
                 accumulation_steps: int | None = None, seed: int | None = None, deterministic: bool = False,
                 checkpoint_every_steps: int | None = None, num_workers: int = 0,
                 neighbor_limits: list[int] | None = None, max_epochs: int | None = None,
                 max_steps: int | None = None, tensorboard: bool = True, progress: bool = True,
                 step_callback: Callable[[dict], None] | None = None, max_bad_steps: int = 10,
                 keep_epoch_checkpoints: bool = True):
        self.cfg = get_config(config)
        tc = self.cfg.train
        self.batch_size = int(batch_size or tc.batch_size)
        self.accumulation_steps = int(accumulation_steps or tc.accumulation_steps)
        self.seed = int(tc.seed if seed is None else seed)
        self.max_epochs = int(tc.max_epoch if max_epochs is None else max_epochs)
        self.max_steps = max_steps
        self.checkpoint_every = checkpoint_every_steps
        self.num_workers = int(num_workers)
        self.deterministic = deterministic
        self.out_dir = Path(out_dir)
        self.device = torch.device(device)
        self.step_callback = step_callback
        self.max_bad_steps = max_bad_steps
        self.keep_epoch_checkpoints = keep_epoch_checkpoints
        self.use_tensorboard, self.show_progress = tensorboard, progress
        if self.batch_size < 1 or self.accumulation_steps < 1:
            raise ConfigError(f"batch_size and accumulation_steps must be >= 1, got {self.batch_size}, "
                                   f"{self.accumulation_steps}")
        if len(train_dataset) == 0:
            raise ConfigError("the training dataset is empty: nothing to train on")
        self.rank, self.world_size = dist_info()
        self.is_main = self.rank == 0
        if deterministic:
            _set_deterministic()

        self.train_dataset, self.val_dataset = train_dataset, val_dataset
        train_dataset.seed = self.seed
        self.module = model.to(self.device)
        self.neighbor_limits = self._resolve_limits(neighbor_limits)
        self.module.cfg.pyramid.neighbor_limits = list(self.neighbor_limits)  # shipped with every checkpoint
        self.cfg.pyramid.neighbor_limits = list(self.neighbor_limits)
        if hasattr(self.module, "in_project"):  # never used by the reference: keep it out of the optimiser/DDP
            self.module.in_project.requires_grad_(False)
        params = [p for p in self.module.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(params, lr=tc.learning_rate, weight_decay=tc.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=tc.lr_decay_steps,
                                                         gamma=tc.lr_decay)
        self.model: torch.nn.Module = self.module
        if self.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            # in_project is frozen and a backward only happens when every rank has a fine-matching loss, which
            # reaches every other parameter: no unused parameters, so no extra autograd-graph traversal.
            self.model = DDP(self.module, device_ids=ids, find_unused_parameters=False)

        self.epoch = 0
        self.step_in_epoch = 0
        self.global_step = 0
        self.bad_streak = 0
        self.permutation: np.ndarray | None = None
        self._perm_epoch = -1
        self._micro = 0  # iterations accumulated in the current optimiser window
        self._checkpoint_due = False
        self._writer = None

    # ------------------------------------------------------------------------------------------ setup

    def _resolve_limits(self, limits: list[int] | None) -> list[int]:
        limits = limits if limits is not None else self.cfg.pyramid.neighbor_limits
        if limits is None:
            from ..data.pyramid import calibrate_neighbor_limits

            limits = calibrate_neighbor_limits(self.train_dataset.pairs(), self.cfg)
            log.info("calibrated neighbour limits on the training set: %s", limits)
        return [int(x) for x in limits]

    def _collate(self) -> Callable:
        return partial(collate_pairs, config=self.cfg, neighbor_limits=self.neighbor_limits)

    def _loader(self, batches: list[list[tuple[int, int]]], dataset: PairDataset):
        from torch.utils.data import DataLoader

        return DataLoader(dataset, batch_sampler=batches, collate_fn=self._collate(), num_workers=self.num_workers,
                          pin_memory=self.device.type == "cuda")

    def _epoch_batches(self, epoch: int) -> list[list[tuple[int, int]]]:
        if self.permutation is None or self._perm_epoch != epoch:
            self.permutation = epoch_permutation(self.seed, epoch, len(self.train_dataset))
            self._perm_epoch = epoch
        shard = shard_indices(self.permutation, self.rank, self.world_size)
        bs = self.batch_size
        return [[(int(i), epoch) for i in shard[k:k + bs]] for k in range(0, len(shard), bs)]

    # ------------------------------------------------------------------------------------------- loop

    def fit(self, resume: bool = False) -> dict[str, Any]:
        """Train until ``max_epochs`` (or ``max_steps``). ``resume`` continues from ``out_dir/last``.

        Returns ``{"epoch", "global_step", "checkpoint", "history", "val"}`` (the last validation metrics).
        """
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if resume:
            self.load_state(self._last_dir())
        else:
            random.seed(self.seed)
            np.random.seed(self.seed & 0xFFFFFFFF)
            torch.manual_seed(self.seed)
            if self.is_main:
                (self.out_dir / "history.jsonl").unlink(missing_ok=True)
        self._open_logs()
        val: dict[str, float] = {}
        try:
            while self.epoch < self.max_epochs and not self._reached_max_steps():
                stopped = self._train_epoch()
                if stopped:
                    break
                val = self._end_epoch()
        finally:
            self._close_logs()
        return {"epoch": self.epoch, "global_step": self.global_step, "checkpoint": str(self.out_dir / "last"),
                "history": str(self.out_dir / "history.jsonl"), "val": val}

    def _train_epoch(self) -> bool:
        """Run the rest of the current epoch; True when ``max_steps`` stopped it."""
        epoch = self.epoch
        batches = self._epoch_batches(epoch)
        self.module.train()
        bar = self._progress(len(batches), f"epoch {epoch}")
        loader = self._loader(batches[self.step_in_epoch:], self.train_dataset)
        try:
            for item in loader:
                last_of_epoch = self.step_in_epoch == len(batches) - 1
                record = self._train_step(item, epoch, self.step_in_epoch, last_of_epoch)
                self.step_in_epoch += 1
                self.global_step += 1
                record.update(step=self.global_step, iter=self.step_in_epoch)
                self._log_step(record)
                if bar is not None:
                    bar.update(1)
                    if record.get("loss") is not None:
                        bar.set_postfix(loss=f"{record['loss']:.4f}", lr=f"{record['lr']:.2e}")
                if self.checkpoint_every and self.global_step % self.checkpoint_every == 0:
                    self._checkpoint_due = True  # written once the accumulation window is closed
                limit = self._reached_max_steps()
                if self._micro == 0 and (self._checkpoint_due or limit):
                    self.save_state()
                if self.step_callback is not None:
                    self.step_callback(record)
                if limit and self._micro == 0:
                    return True
        finally:
            if bar is not None:
                bar.close()
        return False

    def _reached_max_steps(self) -> bool:
        return self.max_steps is not None and self.global_step >= self.max_steps

    def _end_epoch(self) -> dict[str, float]:
        with warnings.catch_warnings():  # an epoch whose steps were all skipped made no optimiser step
            warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler.step\(\)` before")
            self.scheduler.step()
        val = self.validate() if self.val_dataset is not None and len(self.val_dataset) else {}
        if val:
            self._log({"type": "val", "epoch": self.epoch, "step": self.global_step, **val})
            log.info("epoch %d validation: %s", self.epoch,
                     ", ".join(f"{k} {v:.4f}" for k, v in val.items() if isinstance(v, float)))
        if self.is_main and self.keep_epoch_checkpoints:
            self._guard(lambda: save_checkpoint(self.module, self.out_dir / f"epoch-{self.epoch:03d}.safetensors"),
                        self.out_dir / f"epoch-{self.epoch:03d}.safetensors")
        self.epoch += 1
        self.step_in_epoch = 0
        self.save_state()
        return val

    def _forward_losses(self, item: dict, epoch: int, it: int) -> tuple[torch.Tensor | None, dict, str | None]:
        """Mean losses over the batch's pairs; ``(None, {}, reason)`` when no pair gives a loss."""
        batch, transforms = to_device(item["batch"], self.device), to_device(item["transforms"], self.device)
        rng = np.random.default_rng([self.seed & 0xFFFFFFFF, epoch, it, self.rank, 7])
        outputs = self.model(batch, transforms=transforms, rng=rng)
        parts = []
        for out, T, meta in zip(outputs, transforms, item["metas"]):
            if out.point_matches is None or out.node_corr.gt_indices.shape[0] == 0:
                log.warning("pair %s / %s: no ground-truth node correspondence (overlap too small?); left out",
                            meta.get("ref_path"), meta.get("src_path"))
                continue
            parts.append(registration_loss(out, T, self.cfg.loss))
        if not parts:
            return None, {}, "no pair with a ground-truth node correspondence"
        losses = {k: torch.stack([p[k] for p in parts]).mean() for k in LOSS_KEYS}
        return losses["loss"], losses, None

    def _train_step(self, item: dict, epoch: int, it: int, last_of_epoch: bool) -> dict[str, Any]:
        record: dict[str, Any] = {"type": "train", "epoch": epoch, "lr": self.optimizer.param_groups[0]["lr"]}
        start = time.perf_counter()
        if self.num_workers > 0:  # in-process datasets already logged their bad samples
            for reason in item["skipped"]:
                log.warning("skipping bad sample %s", reason)
        closes_window = self._micro + 1 == self.accumulation_steps or last_of_epoch
        self._micro += 1
        usable = item["batch"] is not None and all(T is not None for T in item["transforms"])
        if item["batch"] is not None and not usable:
            log.warning("batch at epoch %d step %d lacks a ground-truth transform; skipped", epoch, it)
        reason = None
        if all_true(usable):
            defer_sync = self.world_size > 1 and not closes_window  # DDP: all-reduce only when the window closes
            with self.model.no_sync() if defer_sync else contextlib.nullcontext():
                loss, losses, reason = self._forward_losses(item, epoch, it)
                finite = loss is not None and bool(torch.isfinite(loss))
                if all_true(finite):
                    (loss / self.accumulation_steps).backward()
                    values = all_reduce_sum([float(losses[k].detach()) for k in LOSS_KEYS] + [1.0])
                    record.update({k: float(v / values[-1]) for k, v in zip(LOSS_KEYS, values[:-1])})
                else:
                    reason = reason or "non-finite loss"
        else:
            reason = "no usable sample in the batch"
        if reason is not None:
            self._bad_step(record, reason, epoch, it)
        if closes_window:
            if reason is not None:  # under DDP the window's gradients were never all-reduced: discard them
                self.optimizer.zero_grad(set_to_none=True)
            elif not self._optimizer_step():
                self._bad_step(record, "non-finite gradient", epoch, it)
            self._micro = 0
        if record.get("skipped") is None:
            self.bad_streak = 0
        record["seconds"] = time.perf_counter() - start
        return record

    def _bad_step(self, record: dict, reason: str, epoch: int, it: int) -> None:
        record["skipped"] = reason
        record.update({k: None for k in LOSS_KEYS})
        if reason.startswith("non-finite"):
            self.bad_streak += 1
            log.warning("epoch %d step %d: %s; step skipped (%d in a row)", epoch, it, reason, self.bad_streak)
            if self.bad_streak >= self.max_bad_steps:
                raise TrainingError(f"training diverged: {self.bad_streak} consecutive steps with a non-finite "
                                    f"loss or gradient (last at epoch {epoch}, step {it}); lower the learning rate "
                                    f"or check the data")
        else:
            log.warning("epoch %d step %d: %s; step skipped", epoch, it, reason)

    def _optimizer_step(self) -> bool:
        """Apply the accumulated gradients; False (and no update) when any of them is NaN/Inf."""
        grads = [p.grad for p in self.module.parameters() if p.grad is not None]
        finite = not grads or bool(torch.stack([torch.isfinite(g).all() for g in grads]).all())
        if finite:
            self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        return finite

    # ------------------------------------------------------------------------------------- validation

    @torch.no_grad()
    def validate(self, dataset: PairDataset | None = None) -> dict[str, float]:
        """Mean losses and registration recall (reference Evaluator: RMSE < ``eval.rmse_threshold``) on the
        validation set (sharded over ranks). RRE / RTE are averaged over the successful pairs."""
        dataset = dataset if dataset is not None else self.val_dataset
        was_training = self.module.training
        self.module.eval()
        order = shard_indices(np.arange(len(dataset)), self.rank, self.world_size, pad=False)
        batches = [[(int(i), 0) for i in order[k:k + self.batch_size]] for k in range(0, len(order), self.batch_size)]
        sums = np.zeros(8)  # pairs, pairs with loss, loss, coarse, fine, recalled, rre, rte
        try:
            for item in self._loader(batches, dataset):
                if item["batch"] is None:
                    continue
                batch, transforms = to_device(item["batch"], self.device), to_device(item["transforms"], self.device)
                outputs = self.module(batch, transforms=transforms)
                for out, T in zip(outputs, transforms):
                    if T is None:
                        continue
                    sums[0] += 1
                    if out.point_matches is not None and out.node_corr.gt_indices.shape[0]:
                        losses = registration_loss(out, T, self.cfg.loss)
                        if all(torch.isfinite(losses[k]) for k in LOSS_KEYS):
                            sums[1] += 1
                            sums[2:5] += [float(losses[k]) for k in LOSS_KEYS]
                    rmse, rre, rte = registration_metrics(out.registration.transform.cpu().numpy(),
                                                          T.cpu().numpy(), out.nodes.src_points.cpu().numpy())
                    if rmse < self.cfg.eval.rmse_threshold:
                        sums[5:8] += [1, rre, rte]
        finally:
            self.module.train(was_training)
        sums = all_reduce_sum(sums)
        n, n_loss, recalled = sums[0], max(sums[1], 1), max(sums[5], 1)
        return {"num_pairs": int(n), **{k: float(sums[2 + i] / n_loss) if sums[1] else math.nan
                                        for i, k in enumerate(LOSS_KEYS)},
                "registration_recall": float(sums[5] / n) if n else math.nan,
                "rre": float(sums[6] / recalled) if sums[5] else math.nan,
                "rte": float(sums[7] / recalled) if sums[5] else math.nan}

    # -------------------------------------------------------------------------------------- checkpoints

    def _last_dir(self) -> Path:
        for name in ("last", "last.old"):  # last.old survives a crash between the two renames of save_state
            if (self.out_dir / name / "trainer_state.pt").is_file():
                return self.out_dir / name
        raise CheckpointError(f"{self.out_dir}: no checkpoint to resume from (expected last/trainer_state.pt)")

    def state_dict(self) -> dict[str, Any]:
        np_state = np.random.get_state()
        rng = {"python": random.getstate(), "torch": torch.get_rng_state(),
               "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), *np_state[2:]]}
        if torch.cuda.is_available() and self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        return {
            "format": STATE_FORMAT, "epoch": self.epoch, "step_in_epoch": self.step_in_epoch,
            "global_step": self.global_step, "bad_streak": self.bad_streak,
            "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(), "rng": rng,
            "permutation": torch.from_numpy(epoch_permutation(self.seed, self.epoch, len(self.train_dataset))
                                            if self.permutation is None or self._perm_epoch != self.epoch
                                            else self.permutation),
            "seed": self.seed, "batch_size": self.batch_size, "accumulation_steps": self.accumulation_steps,
            "world_size": self.world_size, "dataset_len": len(self.train_dataset),
            "neighbor_limits": list(self.neighbor_limits), "config": self.cfg.to_json(),
        }

    def save_state(self) -> Path:
        """Write ``out_dir/last`` (weights + trainer state) atomically: a complete new directory replaces the
        old one, so a crash or a full disk leaves the previous checkpoint intact. Rank 0 only."""
        final = self.out_dir / "last"
        self._checkpoint_due = False
        if self.is_main:
            state = self.state_dict()
            tmp, old = self.out_dir / ".last.tmp", self.out_dir / "last.old"

            def write() -> None:
                shutil.rmtree(tmp, ignore_errors=True)
                tmp.mkdir(parents=True)
                save_checkpoint(self.module, tmp / "model.safetensors",
                                extra={"global_step": self.global_step, "epoch": self.epoch})
                with atomic_write(tmp / "trainer_state.pt") as f:
                    torch.save(state, f)
                if final.exists():
                    shutil.rmtree(old, ignore_errors=True)
                    os.replace(final, old)
                os.replace(tmp, final)
                shutil.rmtree(old, ignore_errors=True)

            try:
                self._guard(write, final)
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
        barrier()
        return final

    def _guard(self, fn: Callable[[], Any], target: Path) -> Any:
        try:
            return fn()
        except Exception as exc:
            kept = next((p for p in (self.out_dir / "last", self.out_dir / "last.old") if p.exists()), None)
            detail = " ".join(str(exc).split())[:200] or type(exc).__name__
            raise CheckpointError(f"{target}: cannot write checkpoint at step {self.global_step} ({detail}); "
                                  f"previous checkpoint {'intact in ' + str(kept) if kept else 'none'}") from exc

    def load_state(self, folder: Path) -> None:
        """Restore weights, optimiser, scheduler, position and RNG states from a ``save_state`` folder."""
        path = folder / "trainer_state.pt"
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise CheckpointError(f"{path}: not a readable trainer state ({type(exc).__name__})") from None
        if state.get("format") != STATE_FORMAT:
            raise CheckpointError(f"{path}: unknown trainer state format {state.get('format')}")
        for key, own in (("seed", self.seed), ("batch_size", self.batch_size),
                         ("accumulation_steps", self.accumulation_steps), ("world_size", self.world_size),
                         ("dataset_len", len(self.train_dataset))):
            if state[key] != own:
                raise CheckpointError(f"{path}: cannot resume exactly: {key} was {state[key]}, now {own}")
        weights, _ = read_state_dict(folder / "model.safetensors")
        load_state_dict_strict(self.module, {k: v.to(self.device) for k, v in weights.items()}, source=str(folder))
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.epoch, self.step_in_epoch = int(state["epoch"]), int(state["step_in_epoch"])
        self.global_step, self.bad_streak = int(state["global_step"]), int(state["bad_streak"])
        self.permutation, self._perm_epoch = state["permutation"].numpy().astype(np.int64), self.epoch
        if list(state["neighbor_limits"]) != list(self.neighbor_limits):
            log.warning("resuming with the checkpoint's neighbour limits %s (not %s)", state["neighbor_limits"],
                        self.neighbor_limits)
            self.neighbor_limits = [int(x) for x in state["neighbor_limits"]]
            self.module.cfg.pyramid.neighbor_limits = list(self.neighbor_limits)
            self.cfg.pyramid.neighbor_limits = list(self.neighbor_limits)
        rng = state["rng"]
        random.setstate(rng["python"])
        np_state = rng["numpy"]
        np.random.set_state((np_state[0], np_state[1].numpy().astype(np.uint32), *np_state[2:]))
        torch.set_rng_state(rng["torch"])
        if "cuda" in rng and self.device.type == "cuda":
            torch.cuda.set_rng_state(rng["cuda"], self.device)
        self._micro = 0
        if self.is_main:
            self._truncate_history()
        log.info("resumed from %s at epoch %d, step %d (global step %d)", folder, self.epoch, self.step_in_epoch,
                 self.global_step)

    # ------------------------------------------------------------------------------------------ logging

    def _truncate_history(self) -> None:
        """Drop history records written after the checkpoint (the crashed run went on past it)."""
        truncate_history(self.out_dir, self.global_step, self.epoch)

    def _open_logs(self) -> None:
        if not self.is_main:
            return
        self._history = open(self.out_dir / "history.jsonl", "a", encoding="utf-8")
        if self.use_tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                log.warning("TensorBoard logging disabled: the 'tensorboard' package is not installed "
                            "(pip install tensorboard); history.jsonl is still written")
            else:
                self._writer = SummaryWriter(str(self.out_dir / "tensorboard"), purge_step=self.global_step + 1)

    def _close_logs(self) -> None:
        if not self.is_main:
            return
        self._history.close()
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def _log(self, record: dict) -> None:
        if not self.is_main:
            return
        self._history.write(json.dumps(record, allow_nan=True) + "\n")
        self._history.flush()
        if self._writer is not None:
            prefix = record["type"]
            for key, value in record.items():
                if key not in ("type", "epoch", "step", "iter", "seconds") and isinstance(value, (int, float)):
                    self._writer.add_scalar(f"{prefix}/{key}", value, record["step"])

    def _log_step(self, record: dict) -> None:
        self._log(record)

    def _progress(self, total: int, desc: str):
        if not (self.is_main and self.show_progress):
            return None
        from tqdm import tqdm

        return tqdm(total=total, initial=self.step_in_epoch, desc=desc, file=sys.stderr, dynamic_ncols=True,
                    unit="it", disable=None)  # None: only on a terminal


def _set_deterministic() -> None:
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.backends.cudnn.benchmark = False
    torch.backends.cudnn.deterministic = True


def truncate_history(out_dir: str | Path, global_step: int, epoch: int) -> None:
    """Keep only the records of ``out_dir/history.jsonl`` that a checkpoint at ``global_step`` (in ``epoch``) has
    seen: train records up to that step, validations of earlier epochs; lines cut by a crash are dropped."""
    path = Path(out_dir) / "history.jsonl"
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:  # a line cut by the crash
            continue
        if (rec.get("type") == "val" and rec.get("epoch", 0) < epoch) or \
                (rec.get("type") == "train" and rec.get("step", 0) <= global_step):
            kept.append(line)
    with atomic_write(path, "w") as f:
        f.write("".join(k + "\n" for k in kept))


def read_history(out_dir: str | Path, kind: str = "train") -> list[dict]:
    """The records of ``out_dir/history.jsonl`` of one type (``train`` or ``val``)."""
    path = Path(out_dir) / "history.jsonl"
    records = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if rec.get("type") == kind:
            records.append(rec)
    return records
