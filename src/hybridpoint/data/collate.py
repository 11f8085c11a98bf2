"""Collate: stack sampled pairs into one model batch, building their pyramids (ARCHITECTURE.md §1)."""

from __future__ import annotations

import logging
from typing import Any, Sequence

import numpy as np

from ..config import Config
from ..errors import PointCloudError
from .datasets import SkippedSample

log = logging.getLogger("hybridpoint.data")

__all__ = ["collate_pairs"]


def collate_pairs(samples: Sequence[dict | SkippedSample | None], config: Config,
                  neighbor_limits: Sequence[int] | None = None) -> dict[str, Any]:
    """Stack pairs into one model batch (usable as a DataLoader ``collate_fn`` via ``functools.partial``).

    Bad samples (``SkippedSample`` / ``None``, or a pair whose pyramid cannot be built) are dropped; their
    reasons are returned in ``skipped`` so the trainer can log them in the main process.

    Returns:
        ``{"batch": Pyramid.to_torch() dict or None when nothing is left, "transforms": list of (4, 4) float32
        tensors (None where unknown), "metas": list of dicts, "skipped": list of str}``.
    """
    import torch

    from .pyramid import build_pyramid

    good = [s for s in samples if isinstance(s, dict)]
    skipped = [s.reason for s in samples if isinstance(s, SkippedSample)]
    skipped += ["a sample was None"] * sum(s is None for s in samples)

    def pyramid(pairs: list[dict]):
        return build_pyramid([c for s in pairs for c in (s["ref_points"], s["src_points"])], config,
                             neighbor_limits, workers=1)

    pyr = None
    if good:
        try:
            pyr = pyramid(good)
        except PointCloudError:
            kept = []
            for s in good:  # find the culprit(s); the rest of the batch is still usable
                try:
                    pyramid([s])
                    kept.append(s)
                except PointCloudError as exc:
                    reason = f"pair {s['meta'].get('ref_path')} / {s['meta'].get('src_path')}: {exc}"
                    log.warning("skipping bad sample %s", reason)
                    skipped.append(reason)
            good = kept
            pyr = pyramid(good) if good else None
    transforms = [None if s["transform"] is None else torch.from_numpy(np.asarray(s["transform"], np.float32))
                  for s in good]
    return {"batch": None if pyr is None else pyr.to_torch("cpu"), "transforms": transforms,
            "metas": [s["meta"] for s in good], "skipped": skipped}
