"""benchmarks/select_checkpoint.py: its pairs are apart from the training and held-out sets; its table counts."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import select_checkpoint as S  # noqa: E402


def test_selection_seeds_are_neither_training_nor_held_out_seeds():
    from hybridpoint.training.shipped import HELD_OUT_SEED, TRAIN_SEED

    for seed in S.SELECTION_SEED.values():
        assert seed not in (TRAIN_SEED, HELD_OUT_SEED)


def test_axes_are_seeded_unit_vectors_vertical_outdoors():
    indoor, outdoor = S.axes("indoor", 5), S.axes("outdoor", 5)
    assert np.allclose(np.linalg.norm(indoor, axis=1), 1.0) and not np.allclose(np.abs(np.array(indoor)[:, 2]), 1.0)
    assert all(abs(a[2]) == 1.0 and a[0] == a[1] == 0.0 for a in outdoor)
    assert np.array_equal(np.array(S.axes("indoor", 5)), np.array(indoor))


def test_table_counts_right_flagged_and_wrongly_flagged(capsys):
    rows = [{"checkpoint": "a", "mode": "off", "index": i, "angle": 90.0, "right": right, "flag": flag,
             "confidence": 0.5, "passes": 1, "seconds": 1.0}
            for i, (right, flag) in enumerate([(True, True), (True, False), (False, True), (False, False)])]
    S.table(rows, ["a"], "off", [90.0])
    line = next(x for x in capsys.readouterr().out.splitlines() if "90°" in x).split()
    assert line[3:6] == ["2/4", "1", "1"]
