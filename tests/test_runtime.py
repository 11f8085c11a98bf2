import ctypes
import sys

import numpy as np
import pytest

import hybridpoint
from hybridpoint import runtime
from tests.helpers import room_pair, tiny_checkpoint


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    return hybridpoint.load_model(weights=tiny_checkpoint(tmp_path_factory.mktemp("w") / "t.safetensors"),
                                  device="cpu")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt only")
def test_tune_allocator_is_idempotent_and_keeps_results(tiny_model):
    src, ref, _ = room_pair(0)
    before = hybridpoint.register(src, ref, tiny_model).transform
    assert hybridpoint.tune_allocator() is True
    assert hybridpoint.tune_allocator() is True  # second call: cached, no second mallopt
    buf = np.ones(50_000_000 // 8)  # a large allocation still works (served from the heap now)
    assert buf.sum() == len(buf)
    np.testing.assert_array_equal(hybridpoint.register(src, ref, tiny_model).transform, before)


def test_tune_allocator_without_mallopt(monkeypatch):
    monkeypatch.setattr(runtime, "_tuned", None)
    monkeypatch.setattr(ctypes, "CDLL", lambda *a, **k: (_ for _ in ()).throw(OSError("no libc")))
    assert runtime.tune_allocator() is False


def _spy_on_tuning(monkeypatch, setting: str | None) -> list:
    """``$HYBRIDPOINT_TUNE_ALLOCATOR`` set to ``setting`` (None: unset); the list records each tune_allocator call."""
    calls: list = []
    monkeypatch.setattr(runtime, "tune_allocator", lambda: calls.append(1) or True)
    if setting is None:
        monkeypatch.delenv(runtime.OPT_OUT, raising=False)
    else:
        monkeypatch.setenv(runtime.OPT_OUT, setting)
    return calls


@pytest.mark.parametrize("setting, tuned", [(None, True), ("1", True), ("0", False), ("off", False)])
def test_register_tunes_the_allocator_unless_opted_out(monkeypatch, tiny_model, setting, tuned):
    calls = _spy_on_tuning(monkeypatch, setting)
    src, ref, _ = room_pair(0)
    hybridpoint.register(src, ref, tiny_model, rotation_search=False)
    assert bool(calls) is tuned


@pytest.mark.parametrize("setting, tuned", [(None, True), ("0", False)])
def test_the_cli_tunes_the_allocator_unless_opted_out(monkeypatch, setting, tuned):
    from hybridpoint import cli

    calls = _spy_on_tuning(monkeypatch, setting)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--help"])
    assert exit_info.value.code == 0
    assert bool(calls) is tuned
