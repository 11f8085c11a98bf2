"""One vocabulary for metrics in the benchmark scripts and the shipped learning curves: "RR" is only the official
criterion, the per-pair RMSE < 0.2 m share is "RMSE recall" (``rmse_recall``)."""

from __future__ import annotations

import csv
import sys

import numpy as np
import pytest

from tests.conftest import DATA, REPO, require

sys.path.insert(0, str(REPO / "benchmarks"))
import compare_baselines as cb  # noqa: E402
import learning_curves as lc  # noqa: E402


@pytest.mark.parametrize("kind", ["indoor", "outdoor"])
def test_shipped_curves_use_the_current_names(kind):
    with open(REPO / "docs" / "curves" / kind / "curves.csv") as f:
        header = next(csv.reader(f))
    assert header == lc.columns(kind)
    if kind == "indoor":  # the 3DMatch-type lists: RR (gt.info) and RMSE recall are separate columns
        assert {"3DMatch_RR", "3DMatch_rmse_recall", "synthetic_val_rmse_recall"} <= set(header)
        assert "synthetic_val_RR" not in header  # synthetic pairs have no gt.info: no RR for them


def test_old_curves_csv_renamed_on_reading(tmp_path):
    """Files written before the rename held the RMSE recall under "*_RR": it moves to "*_rmse_recall"."""
    old = tmp_path / "curves.csv"
    old.write_text("step,train_loss,coarse_loss,fine_loss,synthetic_val_RR,3DMatch_RR,3DLoMatch_RR,KITTI_RR,seconds\n"
                   "100,3.0,1.0,2.0,0.25,0.5,0.125,,35.0\n")
    row = lc.read_table(old, "indoor")[100]
    assert row["3DMatch_rmse_recall"] == "0.5" and row["3DLoMatch_rmse_recall"] == "0.125"
    assert row["synthetic_val_rmse_recall"] == "0.25" and "3DMatch_RR" not in row and "KITTI_RR" not in row
    lc.write_table(old, [row], "indoor")
    again = lc.read_table(old, "indoor")[100]  # a current file is read as is, the RR columns stay empty
    assert again["3DMatch_rmse_recall"] == "0.5" and again["3DMatch_RR"] == ""
    kitti = tmp_path / "k.csv"
    kitti.write_text("step,synthetic_val_RR,KITTI_RR\n150,1.0,0.75\n")
    assert lc.read_table(kitti, "outdoor")[150] == {"step": "150", "synthetic_val_RR": "1.0", "KITTI_RR": "0.75"}
    assert lc.label("3DMatch_RR", "indoor") == "3DMatch: RR (gt.info)"
    assert lc.label("3DLoMatch_rmse_recall", "indoor") == "3DLoMatch: RMSE recall (RMSE < 0.2 m)"


def test_compare_baselines_reports_rr_and_rmse_recall_apart():
    """On the 3DMatch mini list: ground truth scores 100 % on both; a pose 0.33 m off on the only counted pair of
    a scene costs RR (per scene) a whole scene but RMSE recall (per pair) one pair of 17; RR counts the 13
    non-consecutive pairs, RMSE recall all 17."""
    require(DATA / "3dmatch_mini")
    pairs = cb.load_pairs("3DMatch", None)
    assert len(pairs) == 17 and sum(p.key[2] > p.key[1] + 1 for p in pairs) == 13
    truth = {id(p.src): p.T_gt for p in pairs}
    exact = cb.evaluate(lambda s, r: (truth[id(s)], None, None), pairs, 0.1, cb.SETTINGS["3DMatch"][2], "3DMatch")
    assert exact["RR"] == exact["rmse_recall"] == 1.0 and exact["RR_pairs"] == 13 and exact["n"] == 17
    scenes = {}
    for p in pairs:
        if p.key[2] > p.key[1] + 1:
            scenes.setdefault(p.key[0], []).append(p)
    lone = next(ps[0] for ps in scenes.values() if len(ps) == 1)  # a scene with one counted pair

    def shifted(src, ref):
        T = truth[id(src)].copy()
        if src is lone.src:
            T[:3, 3] += 0.19  # 0.33 m off: fails both criteria
        return T, None, None

    scores = cb.evaluate(shifted, pairs, 0.1, cb.SETTINGS["3DMatch"][2], "3DMatch")
    n_scenes = len(scenes)
    assert scores["RR"] == pytest.approx((n_scenes - 1) / n_scenes)  # per scene: that scene scores 0
    assert scores["rmse_recall"] == pytest.approx(16 / 17)
    text = cb.format_rows([("3DMatch", "ours", scores)])
    header = text.splitlines()[0].split()
    assert header[:4] == ["list", "method", "n", "RR"] and "RMSE" in header and "recall" in header
    assert "RR: official criterion" in text and "RMSE recall: share of all pairs" in text
    cells = text.splitlines()[1].split()
    assert cells[3] == f"{100 * scores['RR']:.1f}%" and cells[4] == "13" and cells[5] == "94.1%"
    assert not np.isnan(scores["RRE"])
