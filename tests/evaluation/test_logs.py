"""Official benchmark files: exact layout, parsing errors, and registration recall on the real ground truth."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from hybridpoint.errors import FileFormatError
from hybridpoint.evaluation.logs import (LogEntry, evaluate_logs, evaluate_poses, format_logs_summary, missing_warning,
                                        read_info, read_log, write_log)
from tests.conftest import DATA, require

BENCHMARKS = DATA / "3dmatch_mini" / "metadata" / "benchmarks"
# (benchmark, pairs in gt.log, pairs with j > i + 1, gt.log layout)
TOTALS = [("3DMatch", 1623, 1279, "matlab"), ("3DLoMatch", 1781, 1726, "predator")]


def _scenes(benchmark: str) -> list[Path]:
    return sorted(p for p in require(BENCHMARKS / benchmark).iterdir() if (p / "gt.log").is_file())


def _copy_gt_as_est(benchmark: str, est_dir: Path) -> dict[str, list[LogEntry]]:
    logs = {scene.name: read_log(scene / "gt.log") for scene in _scenes(benchmark)}
    for name, entries in logs.items():
        write_log(est_dir / name / "est.log", entries)
    return logs


@pytest.mark.parametrize("benchmark, total, counted, style", TOTALS)
def test_gt_files_round_trip_byte_for_byte(benchmark, total, counted, style, tmp_path):
    entries = 0
    for scene in _scenes(benchmark):
        log = read_log(scene / "gt.log")
        infos = read_info(scene / "gt.info")
        assert [(e.i, e.j) for e in log] == list(infos)  # gt.info has the same pairs, in the same order
        assert all(info.shape == (6, 6) and np.allclose(info, info.T) for info in infos.values())
        write_log(tmp_path / "x.log", log, style=style)
        assert (tmp_path / "x.log").read_bytes() == (scene / "gt.log").read_bytes()
        entries += len(log)
    assert entries == total
    assert [p.name for p in tmp_path.iterdir()] == ["x.log"]  # no temp file left behind


@pytest.mark.parametrize("benchmark, total, counted, style", TOTALS)
def test_gt_scored_against_itself(benchmark, total, counted, style, tmp_path):
    _copy_gt_as_est(benchmark, tmp_path)
    result = evaluate_logs(BENCHMARKS / benchmark, tmp_path)
    assert result["registration_recall"] == 1.0 and result["pair_recall"] == 1.0
    assert result["pairs"] == result["successes"] == counted and result["missing"] == 0
    assert len(result["per_scene"]) == 8
    assert result["rte"] == 0.0
    # RRE of a gt rotation against itself is not 0: the gt.log rotations are non-orthonormal by up to 5e-4,
    # so tr(R^T R) != 3 and arccos returns up to ~2 degrees (the reference formula, kept as is).
    assert 0.0 < result["rre"] < 0.5


@pytest.mark.parametrize("benchmark", ["3DMatch", "3DLoMatch"])
def test_log_indices_match_the_metadata(benchmark):
    """gt.log 'i j' is (frag_id0 = ref, frag_id1 = src) and its pose maps src into ref, like the pkl."""
    pairs = pickle.loads(require(DATA / "3dmatch_metadata" / f"{benchmark}.pkl").read_bytes())
    logs = {s.name: {(e.i, e.j): e.transform for e in read_log(s / "gt.log")} for s in _scenes(benchmark)}
    pose = np.stack([logs[p["scene_name"]][(p["frag_id0"], p["frag_id1"])] for p in pairs])
    # the pkl poses differ from gt.log by up to 1.2e-3 (they are not exactly orthonormal either)
    np.testing.assert_allclose(pose[:, :3, :3], np.stack([p["rotation"] for p in pairs]), atol=2e-3)
    np.testing.assert_allclose(pose[:, :3, 3], np.stack([p["translation"] for p in pairs]), atol=2e-3)
    counted = {b: c for b, _, c, _ in TOTALS}[benchmark]
    assert sum(p["frag_id1"] > p["frag_id0"] + 1 for p in pairs) == counted


def _shift(transform: np.ndarray, distance: float) -> np.ndarray:
    """T_gt @ translation: the benchmark error is then exactly distance² (info t-block = N * I)."""
    delta = np.eye(4)
    delta[:3, 3] = np.array([0.6, 0.0, 0.8]) * distance
    return transform @ delta


def test_perturbed_pairs_hand_expected_recall(tmp_path):
    logs = _copy_gt_as_est("3DMatch", tmp_path)
    scene = "sun3d-hotel_umd-maryland_hotel3"
    entries = logs[scene]
    counted = [k for k, e in enumerate(entries) if e.j > e.i + 1]
    assert len(counted) == 26
    edited = list(entries)
    for rank, k in enumerate(counted):
        if rank % 2 == 0:  # half the counted pairs: 0.21 m -> error 0.0441 > 0.04: fail
            edited[k] = edited[k]._replace(transform=_shift(edited[k].transform, 0.21))
        elif rank % 4 == 1:  # 0.19 m -> 0.0361 < 0.04: still a success
            edited[k] = edited[k]._replace(transform=_shift(edited[k].transform, 0.19))
    for k, e in enumerate(edited):  # consecutive pairs are not counted: breaking them changes nothing
        if e.j == e.i + 1:
            edited[k] = e._replace(transform=np.eye(4) * 3)
    write_log(tmp_path / scene / "est.log", edited)
    result = evaluate_logs(BENCHMARKS / "3DMatch", tmp_path)
    assert result["per_scene"][scene]["registration_recall"] == pytest.approx(13 / 26)
    assert result["per_scene"][scene]["successes"] == 13
    assert result["registration_recall"] == pytest.approx((7 + 0.5) / 8)  # scene-averaged
    assert result["pair_recall"] == pytest.approx((1279 - 13) / 1279)
    # RTE over successful pairs only: 7 pairs moved by 0.19 m (ranks 1, 5, ..., 25), 6 untouched
    # rel 1e-4: the gt rotations are slightly non-orthonormal, so |R d| != |d| at the 1e-5 level
    assert result["per_scene"][scene]["rte"] == pytest.approx(7 * 0.19 / 13, rel=1e-4)


def test_missing_pairs_and_files(tmp_path):
    logs = _copy_gt_as_est("3DMatch", tmp_path)
    scene = "sun3d-hotel_umd-maryland_hotel3"
    dropped = next(e for e in logs[scene] if e.j > e.i + 1)
    write_log(tmp_path / scene / "est.log", [e for e in logs[scene] if e is not dropped])
    other = "sun3d-hotel_umd-maryland_hotel1"
    (tmp_path / other / "est.log").unlink()
    result = evaluate_logs(BENCHMARKS / "3DMatch", tmp_path)
    assert result["per_scene"][scene]["missing_pairs"] == [[dropped.i, dropped.j]]
    assert result["per_scene"][scene]["registration_recall"] == pytest.approx(25 / 26)
    assert result["per_scene"][other]["est_log"] is None
    assert result["per_scene"][other]["registration_recall"] == 0.0
    assert result["per_scene"][other]["rre"] is None
    assert result["missing"] == 1 + result["per_scene"][other]["pairs"]
    # the <scene>.log layout is accepted as well
    write_log(tmp_path / f"{other}.log", logs[other])
    assert evaluate_logs(BENCHMARKS / "3DMatch", tmp_path)["per_scene"][other]["registration_recall"] == 1.0


def test_no_results_at_all(tmp_path):
    with pytest.raises(FileFormatError, match="no result log"):
        evaluate_logs(require(BENCHMARKS / "3DMatch"), tmp_path)
    with pytest.raises(FileFormatError, match="does not exist"):
        evaluate_logs(BENCHMARKS / "3DMatch", tmp_path / "nope")
    with pytest.raises(FileFormatError, match="no <scene>/gt.log"):
        evaluate_logs(tmp_path, tmp_path)


def test_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    entries = [(0, 2, 5, np.eye(4)), LogEntry(3, 4, 5, np.vstack([rng.normal(size=(3, 4)), [0, 0, 0, 1]]))]
    for style, atol in [("matlab", 5e-9 * 4), ("predator", 5e-13 * 4)]:  # 8 significant digits / 12 decimals
        write_log(tmp_path / "sub" / "a.log", entries, style=style)
        back = read_log(tmp_path / "sub" / "a.log")
        assert [(e.i, e.j, e.n) for e in back] == [(0, 2, 5), (3, 4, 5)]
        np.testing.assert_allclose(back[1].transform, entries[1].transform, rtol=0, atol=atol)
    with pytest.raises(ValueError, match="style"):
        write_log(tmp_path / "b.log", entries, style="csv")


@pytest.mark.parametrize(
    "text, line, message",
    [
        ("0 1 60\n1 0 0 0\n0 1 0 0\n0 0 1 0\n", 4, "truncated"),
        ("0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", 1, "header"),
        ("0 1 60\n1 0 0 0\n0 1 x 0\n0 0 1 0\n0 0 0 1\n", 3, "expected 4 numbers"),
        ("0 1 60\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n0 2 60\n1 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", 7, "4 numbers"),
        # a row missing mid-file: the next header is reported where it is read as a row
        ("0 1 60\n1 0 0 0\n0 1 0 0\n0 0 1 0\n\n0 2 60\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", 6, "4 numbers"),
    ],
)
def test_malformed_log_names_file_and_line(tmp_path, text, line, message):
    path = tmp_path / "bad.log"
    path.write_text(text)
    with pytest.raises(FileFormatError, match=message) as error:
        read_log(path)
    assert f"bad.log:{line}:" in str(error.value) and "\n" not in str(error.value)


def test_unreadable_files(tmp_path):
    with pytest.raises(FileFormatError, match="not a file"):
        read_log(tmp_path)
    (tmp_path / "bin.log").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(FileFormatError, match="cannot be read"):
        read_info(tmp_path / "bin.log")


def test_duplicate_pair_in_results(tmp_path):
    logs = _copy_gt_as_est("3DMatch", tmp_path)
    scene = "sun3d-hotel_umd-maryland_hotel3"
    write_log(tmp_path / scene / "est.log", logs[scene] + logs[scene][:1])
    with pytest.raises(FileFormatError, match="appears twice"):
        evaluate_logs(BENCHMARKS / "3DMatch", tmp_path)


def test_present_only_scores_the_pairs_present(tmp_path):
    """13 counted pairs of one scene present: the benchmark RR counts the other 1,266 as failures, present_only
    scores the 13 alone (and the scenes without any estimate are left out)."""
    logs = _copy_gt_as_est("3DMatch", tmp_path)
    scene = "sun3d-hotel_umd-maryland_hotel3"
    kept = [e for e in logs[scene] if e.j > e.i + 1][:13]
    kept[0] = kept[0]._replace(transform=_shift(kept[0].transform, 0.3))  # one failure among the 13
    for name in logs:
        (tmp_path / name / "est.log").unlink()
    write_log(tmp_path / scene / "est.log", kept)
    full = evaluate_logs(BENCHMARKS / "3DMatch", tmp_path)
    assert full["pairs"] == full["counted_pairs"] == 1279 and full["missing"] == 1266 and not full["present_only"]
    assert full["registration_recall"] == pytest.approx(12 / 26 / 8)
    subset = evaluate_logs(BENCHMARKS / "3DMatch", tmp_path, present_only=True)
    assert subset["pairs"] == 13 and subset["counted_pairs"] == 1279 and subset["missing"] == 1266
    assert subset["registration_recall"] == pytest.approx(12 / 13) and subset["present_only"]
    assert [s for s, r in subset["per_scene"].items() if r["pairs"]] == [scene]

    text = format_logs_summary(full)
    assert "RR over 1279 counted pairs" in text and "13 estimated, 1266 missing (counted as failures)" in text
    assert f"{scene:45s} RR  46.15 %  (26 pairs, 13 missing)" in text
    assert "1266 of 1279 counted pairs have no estimate" in missing_warning(full)
    text = format_logs_summary(subset)
    assert "RR(present)  92.31 %" in text and "present pairs only: 13 of 1279" in text
    assert "not the benchmark's RR" in text and missing_warning(subset) is None
    assert "\nRR " not in text and " RR " not in text  # never labelled as the benchmark's RR


def test_evaluate_poses_equals_evaluate_logs(tmp_path):
    logs = _copy_gt_as_est("3DLoMatch", tmp_path)
    poses = {scene: {(e.i, e.j): _shift(e.transform, 0.25 * (k % 2)) for k, e in enumerate(entries)}
             for scene, entries in list(logs.items())[:3]}
    for name in logs:
        (tmp_path / name / "est.log").unlink()
    for scene, pose in poses.items():
        write_log(tmp_path / scene / "est.log", [LogEntry(i, j, 0, T) for (i, j), T in pose.items()])
    for present_only in (False, True):
        from_files = evaluate_logs(BENCHMARKS / "3DLoMatch", tmp_path, present_only=present_only)
        in_memory = evaluate_poses(BENCHMARKS / "3DLoMatch", poses, present_only=present_only)
        for key in ("registration_recall", "pairs", "successes", "missing", "rre", "rte"):
            assert in_memory[key] == pytest.approx(from_files[key], rel=1e-6), key
    with pytest.raises(FileFormatError, match="no ground truth for scene 'nowhere'"):
        evaluate_poses(BENCHMARKS / "3DLoMatch", {"nowhere": {}})


def test_evaluate_logs_cli_warns_and_labels(tmp_path):
    import subprocess
    import sys

    logs = _copy_gt_as_est("3DMatch", tmp_path)
    for name in list(logs)[1:]:
        (tmp_path / name / "est.log").unlink()
    cmd = [sys.executable, "-m", "hybridpoint.cli", "evaluate-logs", str(BENCHMARKS / "3DMatch"), str(tmp_path)]
    full = subprocess.run(cmd, capture_output=True, text=True)
    assert full.returncode == 0, full.stderr
    assert "hybridpoint: warning:" in full.stderr and "have no estimate and count as failed" in full.stderr
    assert "missing (counted as failures)" in full.stdout
    subset = subprocess.run(cmd + ["--present-only", "--json"], capture_output=True, text=True)
    assert subset.returncode == 0 and "warning" not in subset.stderr
    data = json.loads(subset.stdout)
    assert data["present_only"] and data["registration_recall"] == 1.0 and data["missing"] > 0
