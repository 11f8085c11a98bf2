"""benchmarks/bench_search_budget.py's replay: the answer and flag a smaller budget would have given."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from bench_search_budget import replay  # noqa: E402


def _pass(degrees: float, confidence: float, raw: float, success: bool) -> dict:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", degrees, degrees=True).as_matrix()
    return {"confidence": confidence, "raw": raw, "success": success, "model_transform": T.tolist(),
            "centroid": [1.0, 0.0, 0.0], "features": {}, "correct": degrees == 90.0, "seconds": 1.0}


def test_replay_keeps_the_most_confident_pass_within_the_budget_and_caps_it_by_its_rivals():
    passes = [_pass(0.0, 0.30, 0.30, False),  # the first pass
              _pass(90.0, 0.70, 0.80, True),  # a search success
              _pass(180.0, 0.55, 0.70, False)]  # a distinct rival within RIVAL_MARGIN of it
    best, verdict = replay(passes, 1, radius=0.1)
    assert best == 0 and not verdict.success
    best, verdict = replay(passes, 2, radius=0.1)  # its only rival is the first pass, far below it
    assert best == 1 and verdict.success and verdict.confidence == 0.70
    best, verdict = replay(passes, 3, radius=0.1)  # the rival within 0.1: capped at 0.5 + 0.1 - 0.15
    assert best == 1 and not verdict.success and abs(verdict.confidence - 0.45) < 1e-9
    assert verdict.failure_reason.startswith("ambiguous")
