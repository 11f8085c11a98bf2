"""benchmarks/bench_rotation.py: a checkpoint given with --weights is the model every case runs, and bad
arguments are one-line errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_rotation  # noqa: E402

from tests.helpers import room_pair, tiny_checkpoint  # noqa: E402


def test_weights_run_every_case_and_are_recorded(tmp_path, monkeypatch, capsys):
    weights = tiny_checkpoint(tmp_path / "tiny.safetensors")
    src, ref, T = room_pair(0)
    case = bench_rotation.Case("synthetic-indoor", 0, 0.0, np.array([0.0, 0.0, 1.0]), src, ref, T)
    monkeypatch.setattr(bench_rotation, "cases", lambda *a, **k: iter([case]))
    seen = []

    def run_ours(src, ref, kwargs):
        seen.append(kwargs)
        return None, "stand-in", 0.0

    monkeypatch.setattr(bench_rotation, "run_ours", run_ours)
    out = tmp_path / "runs.jsonl"
    bench_rotation.main(["--lists", "synthetic-indoor", "--no-baseline", "--weights", str(weights),
                         "--register-kwargs", '{"rotation_search": false}', "--out", str(out)])
    assert len(seen) == 1 and seen[0]["rotation_search"] is False
    assert seen[0]["model"].cfg.backbone.init_dim == 8  # the tiny checkpoint's config, not a shipped model's
    record = json.loads(out.read_text().splitlines()[0])
    assert record["weights"] == str(weights) and record["register_kwargs"] == {"rotation_search": False}
    assert f"weights {weights}" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--weights", "missing.safetensors"], "--weights missing.safetensors: "),
    (["--config", "indoor-small"], "--config needs --weights"),
])
def test_bad_weights_arguments_are_one_line_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        bench_rotation.main(["--lists", "synthetic-indoor", "--no-baseline", *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def _record(weights, correct, flag, section="rotation"):
    base = {"section": section, "method": "ours", "correct": correct, "flag": flag, "seconds": 1.0,
            "confidence": 0.9 if flag else 0.1, "passes": 1, "rre": 1.0, "rte": 0.01, "register_kwargs": {}}
    if weights:
        base["weights"] = weights
    if section == "rotation":
        return {**base, "list": "3DMatch", "index": 0, "angle": 90.0}
    return {**base, "kind": "indoor", "case": "planes"}


def test_summarize_keeps_runs_of_different_weights_apart(tmp_path, capsys):
    runs = tmp_path / "runs.jsonl"
    records = [_record(None, True, True), _record(None, True, True), _record("lrf.safetensors", False, False),
               _record(None, False, False, "negatives"), _record("lrf.safetensors", False, True, "negatives")]
    runs.write_text("".join(json.dumps(r) + "\n" for r in records))
    bench_rotation.main(["--summarize", str(runs)])
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.startswith("3DMatch")]
    assert [(r[2], r[3], r[4]) for r in rows] == [("ours#1", "2", "100.0%"), ("ours#2", "1", "0.0%")]
    assert "ours#1: shipped models" in out and "ours#2: weights lrf.safetensors" in out
    totals = [line.split()[1:3] for line in out.splitlines() if line.startswith("all")]
    assert totals == [["1", "0"], ["1", "1"]]  # each variant's negatives counted on their own


def test_summarize_of_one_run_has_no_legend(tmp_path, capsys):
    runs = tmp_path / "runs.jsonl"
    runs.write_text(json.dumps(_record(None, True, True)) + "\n")
    bench_rotation.main(["--summarize", str(runs)])
    out = capsys.readouterr().out
    assert "3DMatch" in out and " ours " in out and "ours#" not in out


def test_ranking_counts_right_answers_above_every_wrong_one(tmp_path, capsys):
    def rec(correct, confidence, section="rotation"):
        r = _record(None, correct, confidence >= 0.5, section)
        return {**r, "confidence": confidence}

    runs = tmp_path / "runs.jsonl"
    records = [rec(True, 0.9), rec(True, 0.3), rec(True, 0.1), rec(False, 0.2), rec(False, 0.4, "negatives")]
    runs.write_text("".join(json.dumps(r) + "\n" for r in records))
    bench_rotation.main(["--summarize", str(runs)])
    out = capsys.readouterr().out
    ranking = out[out.index("confidence ranking"):].splitlines()
    rows = {line[:36].strip(): line[36:].split() for line in ranking[1:4]}
    # right / flagged / above every wrong / highest wrong: 0.9 and 0.3 beat the wrong answer's 0.2; only 0.9 also
    # beats the negative's 0.4
    assert rows["3DMatch"][:4] == ["3", "1", "2", "0.200"]
    assert rows["all"][:4] == ["3", "1", "2", "0.200"]
    assert rows["all + negatives"][:4] == ["3", "1", "1", "0.400"] and "indoor planes" in ranking[3]
