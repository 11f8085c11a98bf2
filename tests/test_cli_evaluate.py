"""``hybridpoint evaluate``: the command function directly, then the wired CLI as a subprocess."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from hybridpoint.errors import ConfigError, FileFormatError
from hybridpoint.evaluation.benchmark import evaluate_command
from tests.conftest import DATA, PARITY, REPO, require

MINI = DATA / "3dmatch_mini"
SMALL = PARITY / "geotransformer_3dmatch_small"


def _args(out) -> list[str]:
    return ["--data", str(MINI / "data"), "--metadata", str(MINI / "metadata" / "3DMatch.pkl"), "-o", str(out),
            "-w", str(SMALL / "weights.pth.tar"), "-c", str(SMALL / "config.json"), "--device", "cpu",
            "--max-pairs", "1"]


def _app() -> typer.Typer:
    """evaluate_command registered the way cli.py does, so Typer parses its options (independent of cli.py)."""
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command("evaluate")(evaluate_command)
    app.command("noop")(lambda: None)  # two commands: "evaluate" must be named, as in the real CLI
    return app


@pytest.fixture(scope="module")
def direct(tmp_path_factory):
    """evaluate_command through Typer's parser on the first 3DMatch pair (gt found next to the metadata)."""
    require(MINI), require(SMALL)
    out = tmp_path_factory.mktemp("cli_direct")
    result = CliRunner().invoke(_app(), ["evaluate", "--benchmark", "3dmatch", *_args(out), "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout), out


def test_direct_call_prints_the_summary_json(direct):
    printed, out = direct
    saved = json.loads((out / "3DMatch" / "summary.json").read_text())
    assert "pairs" not in printed and len(saved["pairs"]) == 1  # per-pair records only in the file
    assert printed["metrics"] == saved["metrics"] and printed["benchmark"] == "3DMatch"
    assert printed["gt_dir"] == str(MINI / "metadata" / "benchmarks" / "3DMatch")
    assert printed["model"] == "public/geotransformer_3dmatch_small"
    assert (out / "3DMatch" / "7-scenes-redkitchen" / "est.log").is_file()


def test_typer_options_and_errors(tmp_path):
    help_text = CliRunner().invoke(_app(), ["evaluate", "--help"]).output
    for option in ("--data", "--metadata", "--output", "--weights", "--config", "--device", "--gt-dir",
                   "--num-correspondences", "--ransac", "--max-pairs", "--json"):
        assert option in help_text
    result = CliRunner().invoke(_app(), ["evaluate", "--benchmark", "3DMatch", "--data", str(tmp_path), "--metadata",
                                         str(tmp_path / "x.pkl"), "-o", str(tmp_path)])
    assert isinstance(result.exception, FileFormatError)  # cli.main turns it into one line and exit code 2


def test_direct_call_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown benchmark"):
        evaluate_command("ModelNet", tmp_path, tmp_path, tmp_path)
    with pytest.raises(FileFormatError, match="metadata file does not exist"):
        evaluate_command("3DMatch", tmp_path, tmp_path / "nope.pkl", tmp_path)
    with pytest.raises(FileFormatError, match="weights file does not exist"):
        evaluate_command("3DMatch", tmp_path, tmp_path, tmp_path, weights=tmp_path / "w.pth.tar")


def _cli(*args: str):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "hybridpoint.cli", "evaluate", *args], capture_output=True,
                          text=True, env=env, timeout=300)


def test_cli_subprocess_table_and_top_n(direct, tmp_path):
    """Needs the lead's wiring of evaluate_command as ``hybridpoint evaluate``."""
    proc = _cli("--benchmark", "3DMatch", *_args(tmp_path), "-n", "300")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Table 1" in proc.stdout and "3DMatch LGR (300 corr.)" in proc.stdout and "Table 5" in proc.stdout
    saved = json.loads((tmp_path / "3DMatch" / "summary.json").read_text())
    rec = saved["pairs"][0]
    full_rec = json.loads((direct[1] / "3DMatch" / "summary.json").read_text())["pairs"][0]
    assert rec["num_correspondences"] == min(300, full_rec["num_correspondences"]) == 300
    # same model, same pair: pose1 does not depend on N
    np.testing.assert_allclose(rec["estimators"]["LGR"]["transform"], full_rec["estimators"]["LGR"]["transform"],
                               atol=1e-6)


def test_cli_subprocess_user_errors(tmp_path):
    proc = _cli("--benchmark", "ModelNet", *_args(tmp_path))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert lines == ["hybridpoint: error: unknown benchmark 'ModelNet' (choose from: 3DMatch, 3DLoMatch, KITTI)"]
    proc = _cli("--benchmark", "3DMatch", "--data", str(tmp_path / "missing"), "--metadata", str(tmp_path), "-o", str(tmp_path))
    assert proc.returncode == 2 and "data folder does not exist" in proc.stderr


@pytest.mark.parametrize("benchmark, expected", [("KITTI", "outdoor"), ("3DLoMatch", "indoor")])
def test_default_model_fits_the_benchmark(monkeypatch, tmp_path, benchmark, expected):
    """Without --weights / --config the shipped model made for the benchmark's scans runs (the indoor model on
    0.3 m LiDAR input would be silently wrong); a given config is left alone."""
    import hybridpoint.api

    seen = []

    def fake_load_model(weights, config, device):
        seen.append((weights, config))
        raise ConfigError("stop here")

    monkeypatch.setattr(hybridpoint.api, "load_model", fake_load_model)
    for config in (None, "3dmatch"):
        with pytest.raises(ConfigError, match="stop here"):
            evaluate_command(benchmark, tmp_path, tmp_path, tmp_path, config=config)
    assert seen == [(None, expected), (None, "3dmatch")]


def test_cli_subprocess_usage_error_is_one_line(tmp_path):
    proc = _cli("--benchmark", "3DMatch")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hybridpoint: error: Missing option '--data'.")
    assert lines[0].endswith("evaluate --help)")
