"""The paper's evaluation protocol end to end on the real 3DMatch / 3DLoMatch mini set and a KITTI-format set.

The parity models have random weights, so the metric values are meaningless; what is checked is the
arithmetic: every per-pair number is recomputed here independently from the written est.log + ground truth,
the scene/benchmark averaging by hand, and the inline official recall against ``evaluate_logs``.
"""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hybridpoint.api import RegistrationResult
from hybridpoint.config import get_config
from hybridpoint.data.grid import grid_subsample
from hybridpoint.data.io import read_points
from hybridpoint.errors import ConfigError, FileFormatError
from hybridpoint.evaluation import benchmark as bm
from hybridpoint.evaluation.logs import evaluate_logs, read_info, read_log, write_log
from hybridpoint.model.checkpoint import load_checkpoint
from tests.conftest import DATA, PARITY, REPO, require

MINI = DATA / "3dmatch_mini"
SMALL = PARITY / "geotransformer_3dmatch_small"
KITTI_SMALL = PARITY / "hybridpoint_kitti_small"
# est.log stores 8 significant digits (%15.8e): transforms read back differ by <= 5e-9 relative, which moves
# RRE by < 1e-5 degrees even near 0 (arccos amplifies to ~sqrt(1e-8)), RTE by < 1e-7 m.
RRE_TOL, RTE_TOL, REL_TOL = 1e-4, 1e-6, 1e-5


def _small_model(root: Path, **overrides) -> torch.nn.Module:
    config = get_config(require(root / "config.json"), **overrides)
    return load_checkpoint(require(root / "weights.pth.tar"), config=config).eval()


def _paths(benchmark: str) -> tuple[Path, Path, Path]:
    require(MINI)
    return MINI / "data", MINI / "metadata" / f"{benchmark}.pkl", MINI / "metadata" / "benchmarks" / benchmark


@pytest.fixture(scope="module")
def model_3dmatch():
    return _small_model(SMALL)


@pytest.fixture(scope="module")
def run_3dmatch(model_3dmatch, tmp_path_factory):
    """3 pairs: redkitchen 0-1 (consecutive: not counted by the official recall), 0-4, 0-5."""
    data, meta, gt = _paths("3DMatch")
    out = tmp_path_factory.mktemp("eval3dmatch")
    summary = bm.evaluate_benchmark(model_3dmatch, "3DMatch", data, meta, out, gt_dir=gt, max_pairs=3,
                                    progress=False)
    return summary, out


@pytest.fixture(scope="module")
def run_3dlomatch(model_3dmatch, tmp_path_factory):
    data, meta, gt = _paths("3DLoMatch")
    out = tmp_path_factory.mktemp("eval3dlomatch")
    summary = bm.evaluate_benchmark(model_3dmatch, "3dlomatch", data, meta, out, gt_dir=gt,
                                    num_correspondences=200, ransac=True, max_pairs=1, progress=False)
    return summary, out


# ------------------------------------------------------------------------------------- independent maths


def _rre(T_gt: np.ndarray, T_est: np.ndarray) -> float:
    cos = (np.trace(T_est[:3, :3].T @ T_gt[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def _official_error(T_gt: np.ndarray, T_est: np.ndarray, info: np.ndarray) -> float:
    """ξ = (t, q_xyz) of inv(T_gt) T_est, q_xyz = sin(θ/2) * axis (built from the rotation vector here)."""
    rel = np.linalg.inv(T_gt) @ T_est
    rotvec = Rotation.from_matrix(rel[:3, :3]).as_rotvec()
    angle = np.linalg.norm(rotvec)
    q = np.sin(angle / 2) * rotvec / angle if angle > 0 else np.zeros(3)
    xi = np.concatenate([rel[:3, 3], q])
    return float(xi @ info @ xi / info[0, 0])


def _metadata(benchmark: str) -> list[dict]:
    return pickle.loads(_paths(benchmark)[1].read_bytes())


def _gt_T(entry: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = entry["rotation"], entry["translation"]
    return T


# ------------------------------------------------------------------------------------------- 3DMatch run


def test_est_logs_layout_and_pair_set(run_3dmatch):
    summary, out = run_3dmatch
    meta = _metadata("3DMatch")[:3]
    log_path = out / "3DMatch" / "7-scenes-redkitchen" / "est.log"
    entries = read_log(log_path)
    assert [(e.i, e.j) for e in entries] == [(m["frag_id0"], m["frag_id1"]) for m in meta]
    assert {e.n for e in entries} == {60}  # the scene's fragment count from gt.log, not the 8 files here
    assert log_path.read_text().splitlines()[0] == "0\t 1\t 60\t"  # the official Matlab layout
    assert sorted(p.name for p in (out / "3DMatch").iterdir()) == ["7-scenes-redkitchen", "summary.json", "table.md"]
    for e, rec in zip(entries, summary["pairs"]):
        np.testing.assert_allclose(e.transform, rec["estimators"]["LGR"]["transform"], rtol=REL_TOL, atol=1e-7)
    assert summary["estimators"] == ["LGR"] and summary["num_pairs"] == 3 and summary["world_size"] == 1


def test_per_pair_numbers_recomputed_from_est_log(run_3dmatch):
    summary, out = run_3dmatch
    _, _, gt_dir = _paths("3DMatch")
    meta = _metadata("3DMatch")[:3]
    est = read_log(out / "3DMatch" / "7-scenes-redkitchen" / "est.log")
    gt_log = {(e.i, e.j): e.transform for e in read_log(gt_dir / "7-scenes-redkitchen" / "gt.log")}
    infos = read_info(gt_dir / "7-scenes-redkitchen" / "gt.info")
    for m, e, rec in zip(meta, est, summary["pairs"]):
        pose = rec["estimators"]["LGR"]
        T_gt = _gt_T(m)
        assert pose["rre"] == pytest.approx(_rre(T_gt, e.transform), abs=RRE_TOL)
        assert pose["rte"] == pytest.approx(np.linalg.norm(T_gt[:3, 3] - e.transform[:3, 3]), abs=RTE_TOL)
        src = read_points(MINI / "data" / m["pcd1"])
        moved = src @ (np.linalg.inv(T_gt) @ e.transform)[:3, :3].T + (np.linalg.inv(T_gt) @ e.transform)[:3, 3]
        assert pose["rmse"] == pytest.approx(np.linalg.norm(moved - src, axis=1).mean(), rel=REL_TOL)
        assert pose["rmse_success"] == (pose["rmse"] < 0.2)
        assert rec["fmr_success"] == (rec["inlier_ratio"] >= 0.05)
        key = (m["frag_id0"], m["frag_id1"])
        if key[1] > key[0] + 1:
            expected = _official_error(gt_log[key], e.transform, infos[key])
            assert pose["official_error"] == pytest.approx(expected, rel=REL_TOL, abs=1e-9)
            assert pose["success"] == (expected < 0.2**2)
        else:  # consecutive fragments are outside the official recall
            assert pose["success"] is None and "official_error" not in pose


def test_scene_and_benchmark_averaging(run_3dmatch):
    summary, _ = run_3dmatch
    recs = summary["pairs"]
    counted = [r["estimators"]["LGR"] for r in recs if r["frag_id1"] > r["frag_id0"] + 1]
    lgr = summary["metrics"]["LGR"]
    assert lgr["counted_pairs"] == len(counted) == 2
    assert lgr["successes"] == sum(p["success"] for p in counted)
    assert lgr["registration_recall"] == pytest.approx(lgr["successes"] / 2)  # one scene: scene mean = mean
    assert summary["metrics"]["inlier_ratio"] == pytest.approx(np.mean([r["inlier_ratio"] for r in recs]))
    assert summary["metrics"]["feature_matching_recall"] == pytest.approx(np.mean([r["fmr_success"] for r in recs]))
    assert lgr["rmse_recall"] == pytest.approx(np.mean([r["estimators"]["LGR"]["rmse_success"] for r in recs]))
    ok = [p for p in counted if p["success"]]
    assert (lgr["rre"] is None) == (not ok)
    runtime = summary["runtime"]
    model_s = np.mean([sum(r["timings"][k] for k in bm.MODEL_STAGES) for r in recs])
    assert runtime["model"] == pytest.approx(model_s)
    assert runtime["data"] == pytest.approx(np.mean([r["timings"]["read"] + r["timings"]["preprocess"] for r in recs]))
    assert runtime["lgr"] > 0 and runtime["ransac"] is None
    assert summary["num_correspondences"] is None  # config default: every correspondence


def test_inline_official_recall_equals_evaluate_logs(run_3dmatch, tmp_path):
    summary, out = run_3dmatch
    _, _, gt_dir = _paths("3DMatch")
    # our own gt subset of the 3 evaluated pairs, scored by evaluate_logs from the written est.log
    scene = "7-scenes-redkitchen"
    keys = [(r["frag_id0"], r["frag_id1"]) for r in summary["pairs"]]
    log = [e for e in read_log(gt_dir / scene / "gt.log") if (e.i, e.j) in keys]
    info = read_info(gt_dir / scene / "gt.info")
    write_log(tmp_path / scene / "gt.log", log)
    rows = lambda e: "".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in info[(e.i, e.j)])  # noqa: E731
    (tmp_path / scene / "gt.info").write_text("".join(f"{e.i} {e.j} {e.n}\n" + rows(e) for e in log))
    scored = evaluate_logs(tmp_path, out / "3DMatch")
    lgr = summary["metrics"]["LGR"]
    assert scored["registration_recall"] == lgr["registration_recall"]
    assert scored["successes"] == lgr["successes"] and scored["pairs"] == 2 and scored["missing"] == 0
    logs = summary["logs"]["LGR"]
    assert logs["agrees_with_inline"] and logs["evaluated_pairs"]["registration_recall"] == lgr["registration_recall"]
    # over the whole official benchmark the 1,277 pairs not evaluated count as failures
    assert logs["benchmark"]["pairs"] == 1279 and logs["benchmark"]["missing"] == 1277


def test_table_md_shows_the_summary(run_3dmatch):
    summary, out = run_3dmatch
    table = (out / "3DMatch" / "table.md").read_text()
    assert (out / "table.md").read_text() == table  # the combined table of the one benchmark run there
    rows = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in table.splitlines()
            if line.startswith("| ") and "---" not in line}
    m = summary["metrics"]
    assert rows["IR (%)"] == f"{100 * m['inlier_ratio']:.1f}"
    assert rows["FMR (%)"] == f"{100 * m['feature_matching_recall']:.1f}"
    assert rows["RR (%)"] == f"{100 * m['LGR']['registration_recall']:.1f}"
    assert {"RRE (°)", "RTE (m)", "3DMatch"} <= set(rows)  # Table 1 rows and the Table 5 row
    assert rows["RMSE recall (%)"] == f"{100 * m['LGR']['rmse_recall']:.1f}"
    assert not any("RMSE-RR" in label or label == "RR" for label in rows)  # "RR" is the official one only
    # how many pairs entered each metric: 3 evaluated, 2 of them non-consecutive (the official RR's)
    assert rows["pairs (IR, FMR, RMSE recall)"] == "3" and rows["RR pairs (j > i + 1)"] == "2"
    assert "3DMatch: RR over 2 of 3 pairs (non-consecutive, gt.info); IR, FMR and RMSE recall over all 3 pairs" in table


# ------------------------------------------------------------------------- 3DLoMatch: top-N and RANSAC


def test_top_n_correspondences_and_ransac(run_3dlomatch, model_3dmatch):
    summary, out = run_3dlomatch
    assert summary["estimators"] == ["LGR", "RANSAC"] and summary["num_correspondences"] == 200
    for scene in {r["scene"] for r in summary["pairs"]}:
        lgr = read_log(out / "3DLoMatch" / scene / "est.log")
        ran = read_log(out / "3DLoMatch" / "RANSAC" / scene / "est.log")
        assert [(e.i, e.j) for e in lgr] == [(e.i, e.j) for e in ran]
    assert summary["runtime"]["ransac"] > 0
    assert summary["logs"]["RANSAC"]["agrees_with_inline"] and summary["logs"]["LGR"]["agrees_with_inline"]
    table = (out / "3DLoMatch" / "table.md").read_text()
    assert "3DLoMatch LGR (200 corr.)" in table and "3DLoMatch RANSAC (200 corr.)" in table
    # the kept correspondences are exactly the top-200 by score of the full set
    m = _metadata("3DLoMatch")[0]
    from hybridpoint.api import register

    full = register(read_points(MINI / "data" / m["pcd1"]), read_points(MINI / "data" / m["pcd0"]), model_3dmatch,
                    voxelize=False, refine=None)
    rec = summary["pairs"][0]
    assert rec["num_correspondences"] == min(200, len(full.corr_scores)) == 200
    top = np.argsort(-full.corr_scores, kind="stable")[:200]
    residual = np.linalg.norm(full.ref_corr_points[top] - full.src_corr_points[top] @ _gt_T(m)[:3, :3].T
                              - _gt_T(m)[:3, 3], axis=1)
    assert rec["inlier_ratio"] == pytest.approx(np.mean(residual < 0.1))
    # LGR itself uses every correspondence: N changes the evaluated set, not pose1
    np.testing.assert_allclose(rec["estimators"]["LGR"]["transform"], full.transform, atol=1e-6)


# --------------------------------------------------------------------------- oracle: GT in, recall 1 out


def test_ground_truth_as_estimate_scores_perfectly(tmp_path, monkeypatch):
    """An oracle ``register`` (exact correspondences, pose = gt.log) on all 17 pairs: every recall is 1, the
    written est.log blocks are the gt.log blocks, and evaluate_logs agrees (the full-benchmark pipeline with
    no model)."""
    data, meta, gt_dir = _paths("3DMatch")
    pairs = bm.load_pairs("3DMatch", data, meta)
    gt = bm.load_gt(gt_dir, sorted({p.scene for p in pairs}))
    lookup = {}
    for p in pairs:
        ref, src = read_points(p.ref_path), read_points(p.src_path)
        key = (len(ref), ref[0].tobytes(), len(src), src[0].tobytes())
        lookup[key] = gt[p.scene].transforms[(p.frag_id0, p.frag_id1)]

    def oracle(src, ref, model, **kwargs):
        T = lookup[(len(ref), ref[0].tobytes(), len(src), src[0].tobytes())]
        corr = src[:500]
        return RegistrationResult(transform=T, ref_corr_points=corr @ T[:3, :3].T + T[:3, 3], src_corr_points=corr,
                                  corr_scores=np.linspace(1, 0, 500), ref_nodes=np.zeros((0, 3)),
                                  src_nodes=np.zeros((0, 3)), node_corr=np.zeros((0, 2), np.int64),
                                  num_salient=(0, 0), timings={"preprocess": 0.0, "total": 0.0})

    monkeypatch.setattr(bm, "register", oracle)
    fake = SimpleNamespace(cfg=get_config("3dmatch"))
    summary = bm.evaluate_benchmark(fake, "3DMatch", data, meta, tmp_path, ransac=True, progress=False)
    assert summary["gt_dir"] == str(gt_dir)  # found next to the metadata
    for name in ("LGR", "RANSAC"):
        m = summary["metrics"][name]
        assert m["registration_recall"] == 1.0 and m["rmse_recall"] == 1.0
        assert m["counted_pairs"] == m["successes"] == sum(p.frag_id1 > p.frag_id0 + 1 for p in pairs) == 13
        assert summary["logs"][name]["evaluated_pairs"]["registration_recall"] == 1.0
        assert summary["logs"][name]["benchmark"]["successes"] == 13
    assert summary["metrics"]["inlier_ratio"] == 1.0 and summary["metrics"]["feature_matching_recall"] == 1.0
    assert summary["metrics"]["LGR"]["rte"] == 0.0
    assert len(summary["per_scene"]) == 3
    for scene in summary["per_scene"]:
        written = (tmp_path / "3DMatch" / scene / "est.log").read_text()
        official = (gt_dir / scene / "gt.log").read_text()
        blocks = written.splitlines(keepends=True)
        for k in range(0, len(blocks), 5):  # every written block is byte for byte a gt.log block
            assert "".join(blocks[k:k + 5]) in official


# ------------------------------------------------------------------------------------------------ KITTI


def _kitti_set(root: Path) -> tuple[Path, Path]:
    """KITTI layout in tmp: velodyne .bin -> 0.3 m voxels -> .npy; pairs (0, 2), (0, 3) with the pseudo GT."""
    scans = require(DATA / "kitti_scans")
    gt = {}
    for line in (scans / "pseudo_gt_icp_to_frame0.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            values = line.split()
            gt[int(values[1])] = np.array(values[2:], dtype=np.float64).reshape(4, 4)
    (root / "data" / "00").mkdir(parents=True)
    for frame in (0, 2, 3):
        pts = read_points(scans / f"{frame:06d}.bin").astype(np.float32)
        down, _ = grid_subsample(pts, np.array([len(pts)]), 0.3)
        np.save(root / "data" / "00" / f"{frame:06d}.npy", down)
    meta = [{"seq_id": 0, "frame0": 0, "frame1": j, "transform": gt[j], "pcd0": "00/000000.npy",
             "pcd1": f"00/{j:06d}.npy"} for j in (2, 3)]
    (root / "test.pkl").write_bytes(pickle.dumps(meta))
    return root / "data", root / "test.pkl"


def test_kitti_protocol(tmp_path):
    # 128 node correspondences instead of 512 (not a weight): point matching over 128-point patches is most of
    # the cost of a KITTI pair on 2 cores, and the protocol under test does not depend on it.
    model = _small_model(KITTI_SMALL, coarse={"num_correspondences": 128})
    data, meta = _kitti_set(tmp_path)
    summary = bm.evaluate_benchmark(model, "kitti", data, meta, tmp_path / "out", ransac=True, progress=False)
    assert summary["benchmark"] == "KITTI" and summary["thresholds"]["acceptance_radius"] == 1.0
    entries = pickle.loads(meta.read_bytes())
    for name in ("LGR", "RANSAC"):
        poses = [r["estimators"][name] for r in summary["pairs"]]
        for entry, pose in zip(entries, poses):
            T_est = np.asarray(pose["transform"])
            rre, rte = _rre(entry["transform"], T_est), np.linalg.norm(entry["transform"][:3, 3] - T_est[:3, 3])
            assert pose["rre"] == pytest.approx(rre, abs=1e-9) and pose["rte"] == pytest.approx(rte, abs=1e-12)
            assert pose["success"] == (rre < 5.0 and rte < 2.0)
        m = summary["metrics"][name]
        assert m["registration_recall"] == pytest.approx(np.mean([p["success"] for p in poses]))
        ok = [p for p in poses if p["success"]]
        assert m["rte"] == (pytest.approx(np.mean([p["rte"] for p in ok])) if ok else None)
        assert m["rte_all"] == pytest.approx(np.mean([p["rte"] for p in poses]))
        assert m["rte_cm"] == (None if m["rte"] is None else pytest.approx(100 * m["rte"]))
    assert summary["metrics"]["inlier_ratio"] == pytest.approx(np.mean([r["inlier_ratio"] for r in summary["pairs"]]))
    table = (tmp_path / "out" / "KITTI" / "table.md").read_text()
    assert "Table 4" in table and "RTE (cm)" in table and "KITTI RANSAC" in table and "Table 1" not in table
    assert sorted(p.name for p in (tmp_path / "out" / "KITTI").iterdir()) == ["summary.json", "table.md"]


# ----------------------------------------------------------------------------------------------- errors


def test_input_errors(tmp_path):
    data, meta, _ = _paths("3DMatch")
    fake = SimpleNamespace(cfg=get_config("3dmatch"))
    with pytest.raises(ConfigError, match="unknown benchmark 'ETH'"):
        bm.evaluate_benchmark(fake, "ETH", data, meta, tmp_path)
    with pytest.raises(FileFormatError, match="metadata file does not exist"):
        bm.load_pairs("3DMatch", data, tmp_path / "none.pkl")
    with pytest.raises(FileFormatError, match="lacks seq_id"):
        bm.load_pairs("KITTI", data, meta)
    (tmp_path / "bad.pkl").write_bytes(b"not a pickle")
    with pytest.raises(FileFormatError, match="not a readable metadata pickle"):
        bm.load_pairs("3DMatch", data, tmp_path / "bad.pkl")
    with pytest.raises(FileFormatError, match="point cloud of the metadata not found"):
        bm.evaluate_benchmark(fake, "3DMatch", tmp_path, meta, tmp_path)
    with pytest.raises(ConfigError, match="max_pairs must be a positive"):
        bm.evaluate_benchmark(fake, "3DMatch", data, meta, tmp_path, max_pairs=0)
    with pytest.raises(FileFormatError, match="gt.log"):
        bm.evaluate_benchmark(fake, "3DMatch", data, meta, tmp_path, gt_dir=tmp_path)


# ---------------------------------------------------------------------------------------- two processes


def test_torchrun_two_ranks_match_one_process(run_3dmatch, tmp_path):
    """torchrun with 2 gloo workers (--standalone: torchrun picks a free port): rank r takes pairs[r::2], rank 0
    gathers and writes the same poses."""
    single, _ = run_3dmatch
    data, meta, gt = _paths("3DMatch")
    script = tmp_path / "run.py"
    script.write_text(
        "from hybridpoint.evaluation.benchmark import evaluate_command\n"
        f"evaluate_command('3DMatch', {str(data)!r}, {str(meta)!r}, {str(tmp_path / 'out')!r}, "
        f"weights={str(SMALL / 'weights.pth.tar')!r}, config={str(SMALL / 'config.json')!r}, device='cpu', "
        f"gt_dir={str(gt)!r}, max_pairs=2, json_out=True)\n")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                           str(script)],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, "\n".join(l for l in proc.stderr.splitlines() if "pair/s" not in l)[-6000:]
    printed = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(printed) == 1  # only rank 0 prints
    summary = json.loads((tmp_path / "out" / "3DMatch" / "summary.json").read_text())
    assert summary["world_size"] == 2 and [r["index"] for r in summary["pairs"]] == [0, 1]
    written = read_log(tmp_path / "out" / "3DMatch" / "7-scenes-redkitchen" / "est.log")
    assert [(e.i, e.j) for e in written] == [(0, 1), (0, 4)]
    for rec, ref in zip(summary["pairs"], single["pairs"][:2]):
        # one thread per worker vs the test process's threads: float32 reduction order may differ slightly
        np.testing.assert_allclose(rec["estimators"]["LGR"]["transform"], ref["estimators"]["LGR"]["transform"],
                                   atol=1e-4)
        assert rec["num_correspondences"] == ref["num_correspondences"]
