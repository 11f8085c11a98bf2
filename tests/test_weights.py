"""The shipped models: present in the package, loadable offline with their embedded config, the default of
``load_model`` / ``register`` / the CLI, and registering the bundled sample pair."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import hybridpoint
import hybridpoint.weights as w
from hybridpoint.errors import CheckpointError, PointCloudError
from hybridpoint.registration import metrics as M

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "samples"


@pytest.fixture(scope="module")
def indoor():
    return hybridpoint.load_model(device="cpu")


def sample_pair(name: str = "room"):
    from hybridpoint.data.io import read_points

    return (read_points(SAMPLES / f"{name}_src.ply"), read_points(SAMPLES / f"{name}_ref.ply"),
            np.loadtxt(SAMPLES / f"{name}_gt.txt"))


def test_both_models_ship_as_small_files():
    assert w.available_models() == {"indoor": True, "outdoor": True}
    from safetensors import safe_open

    for name, file in w.MODELS.items():
        path = w.WEIGHTS_DIR / file
        assert path.stat().st_size <= 25 * 2**20
        assert path.stat().st_mode & 0o044 == 0o044  # readable by everyone who can import the package
        with safe_open(str(path), framework="pt") as f:
            dtypes = {str(f.get_slice(k).get_dtype()) for k in f.keys()}
            assert "hybridpoint_config" in (f.metadata() or {})
        assert dtypes <= {"F32", "I64"}


@pytest.mark.parametrize("name, preset", [("indoor", "indoor-small"), ("outdoor", "outdoor-small")])
def test_model_names_and_presets_pick_the_shipped_model(name, preset):
    model = hybridpoint.load_model(config=name, device="cpu")
    assert model.cfg.name == preset and not model.training
    assert model.cfg.pyramid.neighbor_limits is not None  # calibrated at training, shipped with the weights
    full = "3dmatch" if name == "indoor" else "kitti"
    assert hybridpoint.load_model(config=full, device="cpu").cfg.name == preset


def test_the_shipped_model_is_chosen_from_the_data():
    room, street = sample_pair("room"), sample_pair("street")
    assert hybridpoint.api.choose_model(room[0], room[1]) == "indoor"
    assert hybridpoint.api.choose_model(street[0], street[1]) == "outdoor"
    assert hybridpoint.api.choose_model(street[0] * 1000, street[1] * 1000) == "indoor"  # mm: explained below
    assert hybridpoint.api.choose_model(street[0] * 1000, street[1] * 1000, scale=0.001) == "outdoor"


def test_default_model_registers_the_bundled_street_pair():
    src, ref, T_gt = sample_pair("street")
    result = hybridpoint.register(src, ref)  # no model: the shipped outdoor one, chosen from the extent
    assert result.success
    assert M.kitti_success(T_gt, result.transform, 5.0, 2.0)  # the KITTI criterion: RRE < 5°, RTE < 2 m
    assert M.relative_translation_error(T_gt, result.transform) < 0.2  # and well inside it
    outdoor = hybridpoint.load_model(config="outdoor", device="cpu")
    np.testing.assert_array_equal(hybridpoint.register(src, ref, outdoor).transform, result.transform)


def test_indoor_model_registers_the_room_pair(indoor):
    src, ref, T_gt = sample_pair("room")
    result = hybridpoint.register(src, ref, indoor)
    assert result.success and len(result.corr_scores) > 0
    assert M.rmse_src(src, T_gt, result.transform) < 0.2  # the 3DMatch criterion
    assert M.relative_rotation_error(T_gt, result.transform) < 5.0


def test_cli_registers_the_bundled_pair_with_no_flags(tmp_path):
    out, picture = tmp_path / "T.txt", tmp_path / "aligned.png"
    proc = subprocess.run([sys.executable, "-m", "hybridpoint.cli", "register", SAMPLES / "street_src.ply",
                           SAMPLES / "street_ref.ply", "-o", out, "--picture", picture],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert M.kitti_success(np.loadtxt(SAMPLES / "street_gt.txt"), np.loadtxt(out), 5.0, 2.0)
    assert picture.stat().st_size > 10_000


def test_millimetres_into_the_default_model_suggest_the_fix(indoor):
    src, ref, _ = sample_pair()
    with pytest.raises(PointCloudError, match=r"millimetres.*--scale 0\.001.*outdoor"):
        hybridpoint.register(src * 1000, ref * 1000, indoor)


def test_corrupt_default_weights_are_explained(monkeypatch, tmp_path):
    (tmp_path / "indoor.safetensors").write_bytes(b"not a safetensors file")
    monkeypatch.setattr(w, "WEIGHTS_DIR", tmp_path)
    monkeypatch.setattr(hybridpoint.api, "_shipped", {})
    with pytest.raises(CheckpointError, match="indoor.safetensors: corrupt"):
        hybridpoint.load_model()
    src, ref, _ = sample_pair("room")
    with pytest.raises(CheckpointError, match="indoor.safetensors: corrupt"):
        hybridpoint.register(src, ref)


def test_cli_missing_default_weights_is_one_line(tmp_path):
    code = ("import hybridpoint.weights as w, pathlib, sys; w.WEIGHTS_DIR = pathlib.Path(sys.argv[1]); "
            "from hybridpoint.cli import main; main(sys.argv[2:])")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path), "register", str(SAMPLES / "street_src.ply"),
                           str(SAMPLES / "street_ref.ply")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "'outdoor' weights are missing" in lines[0] and "--weights" in lines[0]


def test_a_street_into_the_indoor_model_is_refused_before_running_out_of_memory(indoor):
    src, ref, _ = sample_pair("street")
    big = np.concatenate([ref + [dx, 0, 0] for dx in (0, 150, 300)])  # ~450 m of street
    with pytest.raises(PointCloudError, match=r"apart, 10× the model's 0.025 m input grid.*outdoor model"):
        hybridpoint.register(src, big, indoor)  # the density check refuses it first, before the memory guard


@pytest.mark.parametrize("from_path", [False, True])
def test_install_weights_round_trip(indoor, monkeypatch, tmp_path, from_path):
    import torch

    from hybridpoint.model.checkpoint import save_checkpoint

    source = save_checkpoint(indoor, tmp_path / "trained.safetensors") if from_path else indoor
    monkeypatch.setattr(w, "WEIGHTS_DIR", tmp_path / "weights")
    monkeypatch.setattr(hybridpoint.api, "_shipped", {})
    (tmp_path / "weights").mkdir()
    path = w.install_weights(source, "indoor", extra={"global_step": 7})
    assert path == tmp_path / "weights" / "indoor.safetensors" and path.stat().st_mode & 0o044 == 0o044
    installed = hybridpoint.load_model(config="indoor", device="cpu")
    for (key, a), b in zip(indoor.state_dict().items(), installed.state_dict().values()):
        assert torch.equal(a, b), key
    with pytest.raises(CheckpointError, match="unknown shipped model"):
        w.install_weights(source, "attic")


@pytest.mark.slow
def test_a_street_turned_around_is_registered_and_flagged():
    """A source turned 180° about the vertical: a single pass (``rotation_search=False``) that reports success
    must be right; the default call is right and says so; a search that always runs (``"on"``) tries the other
    yaw seeds and still ends right."""
    src, ref, T_gt = sample_pair("street")
    c = src.mean(axis=0)
    turn = np.eye(4)
    turn[:3, :3] = np.diag([-1.0, -1.0, 1.0])
    turn[:3, 3] = c - turn[:3, :3] @ c
    turned = src @ turn[:3, :3].T + turn[:3, 3]
    T_gt_turned = T_gt @ np.linalg.inv(turn)
    single = hybridpoint.register(turned, ref, rotation_search=False)
    assert single.num_hypotheses == 1
    if single.success:
        assert M.kitti_success(T_gt_turned, single.transform, 5.0, 2.0)
    default = hybridpoint.register(turned, ref)
    assert default.success, default.failure_reason
    assert M.kitti_success(T_gt_turned, default.transform, 5.0, 2.0)
    searched = hybridpoint.register(turned, ref, rotation_search="on")
    assert searched.success and searched.num_hypotheses > 1, searched.failure_reason
    assert M.kitti_success(T_gt_turned, searched.transform, 5.0, 2.0)
