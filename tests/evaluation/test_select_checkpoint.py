"""benchmarks/select_checkpoint.py: its pairs are apart from the training and held-out sets; its table counts."""

from __future__ import annotations

import argparse
import json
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


def test_ranking_counts_right_answers_above_every_wrong_one_over_all_sets(capsys):
    cases = [("9600", True, 0.9, True), ("9600", True, 0.4, False), ("9900", True, 0.2, False),
             ("9900", False, 0.3, False), ("negatives_1", False, 0.1, False)]
    rows = [{"checkpoint": "a", "mode": "auto", "pairs": p, "right": right, "confidence": c, "flag": flag}
            for p, right, c, flag in cases]
    S.ranking_table(rows, ["a"], "auto")
    out = capsys.readouterr().out
    assert "5 cases (3 sets)" in out and "2 of 3 right answers above every wrong one" in out
    assert "highest wrong 0.30" in out and "1 flagged" in out


def test_pair_sets_are_named_apart_and_the_default_keeps_its_name():
    from hybridpoint.training.shipped import HELD_OUT_OVERLAP

    assert S.pair_set("indoor") == (9600, HELD_OUT_OVERLAP, "9600")
    assert S.pair_set("indoor", HELD_OUT_OVERLAP) == S.pair_set("indoor")
    assert S.pair_set("indoor", (0.1, 0.3), 9900) == (9900, (0.1, 0.3), "9900_0.1_0.3")
    assert S.pair_set("outdoor") == (9500, None, "9500")


def test_log_lines_of_another_pair_set_are_not_taken_as_done(tmp_path, monkeypatch):
    log = tmp_path / "select.jsonl"
    line = {"checkpoint": "shipped", "mode": "off", "index": 0, "angle": 0.0, "right": True, "flag": True,
            "confidence": 0.9, "passes": 1, "seconds": 1.0}
    log.write_text(json.dumps(line) + "\n" + json.dumps({**line, "pairs": "9900_0.1_0.3", "right": False}) + "\n")
    monkeypatch.setattr(S, "selection_pairs", lambda *a, **k: [])
    args = argparse.Namespace(kind="indoor", pairs=0, cache=str(tmp_path), overlap=None, pair_seed=None,
                              log=str(log), checkpoints=[], mode="off", angles=[0.0])
    assert [r["right"] for r in S.run(args)] == [True]
    args.overlap, args.pair_seed = (0.1, 0.3), 9900
    assert [r["right"] for r in S.run(args)] == [False]


def test_overlap_is_refused_outdoors_and_out_of_range(monkeypatch, capsys):
    for argv in (["shipped", "--kind", "outdoor", "--overlap", "0.1", "0.3"],
                 ["shipped", "--kind", "indoor", "--overlap", "0.5", "0.3"]):
        monkeypatch.setattr(sys, "argv", ["select_checkpoint.py", *argv])
        try:
            S.main()
        except SystemExit as exc:
            assert exc.code == 2
        else:
            raise AssertionError("accepted " + " ".join(argv))
        assert "--overlap" in capsys.readouterr().err


def test_negatives_are_counted_flagged_and_logged_apart(tmp_path, monkeypatch, capsys):
    import types

    import hybridpoint
    import hybridpoint.data.synthetic.negatives as N

    fake_pairs = [{"name": f"case-{i}", "src_points": np.zeros((3, 3)), "ref_points": np.zeros((3, 3))}
                  for i in range(len(N.INDOOR_CASES))]
    seen = []
    monkeypatch.setattr(N, "negative_pairs", lambda kind, n, seed: (seen.append((kind, n, seed)), fake_pairs[:n])[1])
    confidences = iter([0.2, 0.7, 0.1] + [0.0] * 20)

    def fake_register(src, ref, model, rotation_search):
        c = next(confidences)
        return types.SimpleNamespace(success=c >= 0.5, confidence=c, search_log=None)

    monkeypatch.setattr(hybridpoint, "register", fake_register)
    monkeypatch.setattr(S, "load", lambda kind, spec: None)
    log = tmp_path / "select.jsonl"
    args = argparse.Namespace(kind="indoor", log=str(log), checkpoints=["a"], mode="auto", negatives=1,
                              negative_seed=3)
    records = S.run_negatives(args)
    assert seen == [("indoor", len(N.INDOOR_CASES), 3)] and len(records) == len(fake_pairs)
    assert [r["flag"] for r in records[:3]] == [False, True, False] and not any(r["right"] for r in records)
    assert {r["pairs"] for r in records} == {"negatives_3"}
    assert S.run_negatives(args) == records  # all logged: nothing is registered again
    S.negatives_table(records, ["a"], "auto")
    out = capsys.readouterr().out
    assert f"1 of {len(fake_pairs)} flagged" in out and "highest confidence 0.70 (case-1)" in out
    args.negatives = 0
    assert S.run_negatives(args) == []


def test_a_checkpoint_is_loaded_with_its_own_embedded_config(tmp_path):
    """A stage whose config differs from the kind's preset (here local frames) must not be run as the preset."""
    from hybridpoint.model.checkpoint import create_model, save_checkpoint
    from tests.helpers import tiny_config

    path = tmp_path / "model.safetensors"
    save_checkpoint(create_model(tiny_config().replace(backbone={"local_frames": True}), seed=0), path)
    model = S.load("indoor", str(path))
    assert model.cfg.backbone.local_frames and model.cfg.backbone.init_dim == tiny_config().backbone.init_dim
