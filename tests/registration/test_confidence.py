"""The success criterion: geometric features on shapes whose answer is known, and the gates."""

from __future__ import annotations

import numpy as np
import pytest

from hybridpoint.registration.confidence import (
    DEGENERATE_CLOUD,
    GATES,
    RIVAL_MARGIN,
    SEARCH_BAR,
    Assessment,
    Assessor,
    confidence_from_features,
    failure_reason,
    found_by_search,
    with_rivals,
)
from tests.helpers import random_transform, room_cloud


def _plane(n: int = 6000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(0, 3, (n, 2)), rng.normal(scale=0.002, size=n)]


def _sphere(n: int = 6000, seed: int = 0) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _line(n: int = 3000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(0, 5, n), rng.normal(scale=0.003, size=(n, 2))]


def _self_correspondences(points: np.ndarray, T: np.ndarray, k: int = 500):
    """k exact correspondences of ``points`` (src) with their images under T (ref)."""
    src = points[:k]
    return src @ T[:3, :3].T + T[:3, 3], src


@pytest.mark.parametrize("shape", [_plane, _sphere, _line])
def test_degenerate_shapes_are_never_a_success(shape):
    pts = shape()
    T = np.eye(4)
    assessor = Assessor(pts, pts, distance=0.05, acceptance_radius=0.1, cell=0.2)
    ref_corr, src_corr = _self_correspondences(pts, T)
    verdict = assessor.assess(T, ref_corr, src_corr)
    assert verdict.features["overlap"] > 0.95 and verdict.features["inlier_ratio"] == 1.0
    assert verdict.features["constraint"] < GATES["constraint"] / 4
    assert not verdict.success and verdict.failure_reason


@pytest.mark.parametrize("shape", [_plane, _sphere, _line])
@pytest.mark.parametrize("which", ["reference", "source"])
def test_a_degenerate_cloud_fails_whatever_the_estimate(shape, which):
    room = room_cloud(0)
    ref, src = (shape(), room) if which == "reference" else (room, shape())
    assessor = Assessor(ref, src, distance=0.05, acceptance_radius=0.1, cell=0.2)
    ref_c, src_c = assessor.cloud_constraints()
    assert (ref_c if which == "reference" else src_c) < DEGENERATE_CLOUD / 2
    assert (src_c if which == "reference" else ref_c) > 4 * DEGENERATE_CLOUD  # the room
    weak = Assessment(0.3, False, "weak", {"overlap": 0.1})
    verdict = assessor.degenerate(weak)
    assert verdict is not None and not verdict.success and verdict.confidence == 0.3
    assert verdict.failure_reason.startswith(f"the {which} cloud on its own") and verdict.features["overlap"] == 0.1


def test_rooms_are_not_degenerate_clouds():
    room = room_cloud(0)
    assessor = Assessor(room, room_cloud(1), distance=0.05, acceptance_radius=0.1, cell=0.2)
    assert min(assessor.cloud_constraints()) > 4 * DEGENERATE_CLOUD
    assert assessor.degenerate(Assessment(0.3, False, "weak", {})) is None


def test_a_room_aligned_with_itself_is_constrained():
    room = room_cloud(0)
    T = random_transform(3, 40.0)
    ref = room @ T[:3, :3].T + T[:3, 3]
    assessor = Assessor(ref, room, distance=0.05, acceptance_radius=0.1, cell=0.2)
    ref_corr, src_corr = _self_correspondences(room[::7], T)
    right = assessor.assess(T, ref_corr, src_corr)
    assert right.features["constraint"] > 2 * GATES["constraint"] and right.features["overlap"] > 0.95
    assert right.success and right.confidence > 0.9, right
    wrong = assessor.assess(random_transform(4, 90.0) @ T, ref_corr, src_corr)
    assert wrong.features["inlier_ratio"] < 0.2 and not wrong.success and wrong.confidence < right.confidence


def test_failed_or_non_finite_estimates():
    pts = room_cloud(0)[::5]
    assessor = Assessor(pts, pts, 0.05, 0.1, 0.2)
    assert assessor.assess(np.eye(4), pts[:0], pts[:0], failed="no node correspondence").failure_reason == \
        "no node correspondence"
    bad = np.full((4, 4), np.nan)
    assert not assessor.assess(bad, pts[:10], pts[:10]).success


def test_confidence_is_monotone_in_each_feature():
    base = {"inlier_ratio": 0.1, "num_inliers": 500.0, "inlier_cells": 50.0, "overlap": 0.3, "constraint": 0.05}
    c0 = confidence_from_features(base)
    for key, bump in (("inlier_ratio", 0.2), ("inlier_cells", 50.0), ("overlap", 0.3), ("constraint", 0.1)):
        assert confidence_from_features({**base, key: base[key] + bump}) >= c0
    weak = {**base, "overlap": 0.1}
    assert confidence_from_features(weak) < 0.5 and "overlap" in failure_reason(weak, 0.0)
    assert failure_reason({**base, "num_inliers": 3.0}, 0.99).startswith("only 3")


def test_a_distant_rival_leaves_the_verdict():
    v = Assessment(0.95, True, "", {"overlap": 0.6})
    assert with_rivals(v, 0.95 - 0.2, 180.0) is v


def test_a_close_rival_makes_a_success_ambiguous():
    v = Assessment(0.7, True, "", {"overlap": 0.6})
    out = with_rivals(v, 0.05, 180.0)  # the rival: 0.65
    assert not out.success and out.confidence < 0.5
    assert out.failure_reason.startswith("ambiguous") and "180°" in out.failure_reason
    assert out.features["rival_margin"] == 0.05 and out.features["overlap"] == 0.6


def test_a_rival_caps_the_confidence_by_the_margin():
    v = Assessment(0.9, True, "", {})
    out = with_rivals(v, 0.3, 90.0)  # the rival: 0.6
    assert out.success and np.isclose(out.confidence, 0.5 + 0.3 - RIVAL_MARGIN)


def test_a_failure_keeps_its_reason():
    v = Assessment(0.45, False, "the aligned clouds barely overlap", {})
    out = with_rivals(v, 0.0, 170.0)
    assert not out.success and out.failure_reason == v.failure_reason and out.confidence <= 0.45


@pytest.mark.parametrize("raw, expected", [(0.0, 0.0), (SEARCH_BAR, 0.5), (1.0, 1.0), (SEARCH_BAR / 2, 0.25)])
def test_a_search_pass_is_put_on_the_single_pass_scale(raw, expected):
    out = found_by_search(Assessment(raw, raw >= 0.5, "" if raw >= 0.5 else "weak", {"overlap": 0.5}))
    assert np.isclose(out.confidence, expected) and out.features == {"overlap": 0.5}


def test_a_search_pass_below_the_bar_is_not_a_success():
    out = found_by_search(Assessment(0.58, True, "", {}))  # a single pass would pass at 0.58
    assert not out.success and out.confidence < 0.5
    assert "rotated hypotheses" in out.failure_reason and f"{SEARCH_BAR}" in out.failure_reason
    strong = found_by_search(Assessment(0.95, True, "", {}))
    assert strong.success and 0.9 < strong.confidence < 0.95
    failed = found_by_search(Assessment(0.2, False, "the aligned clouds barely overlap", {}))
    assert not failed.success and failed.failure_reason == "the aligned clouds barely overlap"
