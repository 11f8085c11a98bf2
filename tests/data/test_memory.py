"""The memory guard: size parsing, the limit's sources, the estimates against measured counts, the refusals."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hybridpoint.config import get_config
from hybridpoint.data import memory as M
from hybridpoint.data.pyramid import build_pyramid
from hybridpoint.errors import ConfigError, PointCloudError
from tests.helpers import room_cloud


@pytest.mark.parametrize("text,expected", [
    ("8G", 8 * 2**30), ("8GB", 8 * 2**30), ("8GiB", 8 * 2**30), ("512m", 512 * 2**20), ("1.5g", int(1.5 * 2**30)),
    ("1000", 1000), (4096, 4096), (2.5e9, int(2.5e9)), ("off", None), ("none", None)])
def test_parse_memory(text, expected):
    assert M.parse_memory(text) == expected


@pytest.mark.parametrize("bad", ["lots", "-1G", "8 X", float("nan"), -5, True, [8]])
def test_parse_memory_refuses_non_sizes(bad):
    with pytest.raises(ConfigError) as err:
        M.parse_memory(bad)
    assert "\n" not in str(err.value)


def test_limit_sources(monkeypatch):
    monkeypatch.setattr(M, "available_memory", lambda: 8 * 2**30)
    monkeypatch.delenv(M.MEMORY_ENV, raising=False)
    assert M.memory_limit() == int(M.DEFAULT_SHARE * 8 * 2**30)
    monkeypatch.setenv(M.MEMORY_ENV, "2G")
    assert M.memory_limit() == 2 * 2**30
    assert M.memory_limit("1G") == 2**30  # the argument wins over the environment
    monkeypatch.setenv(M.MEMORY_ENV, "off")
    assert M.memory_limit() is None
    monkeypatch.setenv(M.MEMORY_ENV, "plenty")
    with pytest.raises(ConfigError, match=M.MEMORY_ENV):
        M.memory_limit()


def test_available_memory_is_read():
    assert M.available_memory() > 0


@pytest.fixture(scope="module")
def room():
    return room_cloud(0).astype(np.float32)


def _ordered_pairs(points, radius):
    return 2 * len(cKDTree(points).query_pairs(radius, output_type="ndarray")) + len(points)


@pytest.mark.parametrize("radius", [0.0625, 0.125])
def test_pair_estimate_is_close(room, radius):
    assert 0.75 < M.estimate_pairs(room, radius) / _ordered_pairs(room, radius) < 1.33


def test_sampled_pair_estimate_matches_the_full_count(room, monkeypatch):
    rng = np.random.default_rng(0)
    dense = np.concatenate([room + rng.normal(0, 0.005, room.shape).astype(np.float32) for _ in range(3)])
    full = M.estimate_pairs(dense, 0.0625)
    monkeypatch.setattr(M, "_SAMPLE", len(dense) // 4)
    assert 0.9 < M.estimate_pairs(dense, 0.0625) / full < 1.1


def test_node_estimate_is_low(room):
    """Refusals before the pyramid are made on a LOW node estimate, so they are never wrong."""
    cfg = get_config("3dmatch")
    nodes = int(build_pyramid([room, room], cfg).lengths[-1][0])
    assert 0.5 * nodes < M.estimate_nodes(room, cfg) <= nodes


def test_dense_cloud_refused_with_the_fix(room):
    rng = np.random.default_rng(0)
    dense = np.concatenate([room + rng.normal(0, 0.003, room.shape).astype(np.float32) for _ in range(20)])
    cfg = get_config("3dmatch")
    est = M.estimate_memory([dense, dense], cfg)
    assert est.neighbor_search > est.transformer
    with pytest.raises(PointCloudError) as err:
        M.check_memory([dense, dense], cfg, limit=est.total / 2)
    message = str(err.value)
    assert "\n" not in message and "neighbour search" in message and "voxelize" in message and "outdoor" in message
    M.check_memory([dense, dense], cfg, limit=2 * (est.linear + est.neighbor_search))  # within the limit: passes
    M.check_memory([dense, dense], cfg, limit="off")


def test_too_many_nodes_refused_with_the_fix(room):
    cfg = get_config("3dmatch")
    with pytest.raises(PointCloudError) as err:
        M.check_nodes([5000, 5000], [10**5, 10**5], cfg, limit="4G")
    message = str(err.value)
    assert "\n" not in message and "transformer" in message and "outdoor model" in message
    M.check_nodes([300, 300], [10**5, 10**5], cfg, limit="4G")
    assert M.transformer_bytes([1000], cfg) > 4 * 1000**2 * cfg.transformer.hidden_dim
