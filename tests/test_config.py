"""Config: the official presets, reference configs and shipped models' embedded configs load to exactly the
values they had before lengths became multiples of the voxel size (``config_fixture.json``, written by the code
before that change); overriding the voxel size alone rescales every length."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import hybridpoint
from hybridpoint.config import PRESETS, Config, get_config, load_config_file
from hybridpoint.model.checkpoint import read_state_dict
from tests.conftest import PARITY

FIXTURE = json.loads((Path(__file__).parent / "config_fixture.json").read_text())
WEIGHTS = Path(hybridpoint.__file__).parent / "weights"


def _plain(cfg: Config) -> dict:
    return json.loads(json.dumps(cfg.to_dict()))


def test_every_preset_is_unchanged():
    assert sorted(PRESETS) == sorted(FIXTURE["presets"])
    for name, want in FIXTURE["presets"].items():
        assert _plain(get_config(name)) == want, name


@pytest.mark.parametrize("case", sorted(FIXTURE["parity"]))
def test_reference_config_json_loads_unchanged(case):
    path = Path(PARITY) / case / "config.json"
    if not path.is_file():
        pytest.skip(f"{path} not available")
    assert _plain(load_config_file(path)) == FIXTURE["parity"][case]


@pytest.mark.parametrize("name", sorted(FIXTURE["shipped"]))
def test_shipped_embedded_config_loads_unchanged(name):
    path = WEIGHTS / f"{name}.safetensors"
    if not path.is_file():
        pytest.skip(f"{path} not available")
    assert _plain(read_state_dict(path)[1]) == FIXTURE["shipped"][name]


def test_round_trip_through_dict():
    for name in ("3dmatch", "kitti", "outdoor-small"):
        cfg = get_config(name)
        assert Config.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("name", ["3dmatch", "kitti"])
def test_voxel_override_alone_rescales_every_length(name):
    base = get_config(name)
    voxel = 2.0 * base.pyramid.init_voxel_size
    moved = get_config(name, pyramid={"init_voxel_size": voxel})
    lengths = base.length_fields()
    assert len(lengths) >= 10
    for key, value in moved.length_fields().items():
        assert value == pytest.approx(2.0 * lengths[key], rel=1e-12), key
    # what is not a length of the model stays as it was
    assert moved.eval == base.eval and moved.train == base.train
    assert moved.sampler.max_num == base.sampler.max_num and moved.fine.topk == base.fine.topk


def test_explicit_lengths_win_over_rescaling():
    cfg = get_config("3dmatch", pyramid={"init_voxel_size": 0.05}, sampler={"iss_radius": 0.2})
    assert cfg.sampler.iss_radius == 0.2 and cfg.sampler.nms_radius == pytest.approx(0.3)
    again = cfg.replace(coarse={"spectral": "none"})  # no voxel change: nothing moves
    assert again.length_fields() == cfg.length_fields()


def test_partial_dict_with_a_voxel_size_gets_coherent_lengths():
    cfg = Config.from_dict({"pyramid": {"init_voxel_size": 0.05}})
    assert cfg.pyramid.init_radius == pytest.approx(0.125) and cfg.backbone.init_sigma == pytest.approx(0.1)
