"""The passes of one register call (hybridpoint.search): rivals, the search clock. The search as ``register`` runs
it, with scripted passes, is in tests/test_api.py."""

from __future__ import annotations

import numpy as np
import pytest

from hybridpoint.registration.confidence import Assessment, found_by_search
from hybridpoint.search import SearchClock, against_rivals
from tests.helpers import estimate_at


@pytest.mark.parametrize("rival_confidence, success", [(0.66, False), (0.2, True)])
def test_a_search_answer_is_judged_against_its_distinct_rivals(rival_confidence, success):
    """Two passes 180° apart that fit about as well (a symmetric room): the answer is ambiguous, not a success;
    a same-place pass (3° away) is no rival."""

    pts = np.random.default_rng(0).uniform(-2, 2, (200, 3))
    best, same, flipped = estimate_at(10.0, pts), estimate_at(13.0, pts), estimate_at(190.0, pts)
    verdict = Assessment(0.72, True, "", {})
    candidates = [(best, verdict, 0.72), (same, Assessment(0.71, True, "", {}), 0.71),
                  (flipped, Assessment(rival_confidence, rival_confidence >= 0.5, "", {}), rival_confidence)]
    out = against_rivals(best, verdict, 0.72, candidates, acceptance_radius=0.1)
    assert out.success is success and (out.confidence >= 0.5) is success
    if not success:
        assert out.failure_reason.startswith("ambiguous") and "180°" in out.failure_reason
    else:
        assert out is verdict


def test_a_first_pass_and_a_search_rival_are_compared_before_the_search_bar():
    """A first pass at 0.64 and a half-turned search pass at 0.60 fit about as well: a tie, though the search
    bar puts the rival at 0.46 on the single-pass scale (synthetic unrelated rooms did exactly this)."""

    pts = np.random.default_rng(0).uniform(-2, 2, (200, 3))
    first, flipped = estimate_at(0.0, pts), estimate_at(178.0, pts)
    verdict = Assessment(0.64, True, "", {})
    rival = Assessment(0.60, True, "", {})
    assert found_by_search(rival).confidence < 0.64 - 0.15  # on the mapped scale it would not be a rival
    out = against_rivals(first, verdict, 0.64, [(first, verdict, 0.64), (flipped, found_by_search(rival), 0.60)],
                         acceptance_radius=0.1)
    assert not out.success and "178°" in out.failure_reason and "0.60 against 0.64" in out.failure_reason


def test_the_search_clock_stops_before_a_pass_would_end_past_the_limit(monkeypatch):
    """A pass is taken to last as long as the last one (before the first search pass: everything since the
    preprocessing began, here since the clock started)."""
    import hybridpoint.search as search

    now = [10.0]
    monkeypatch.setattr(search, "_now", lambda: now[0])
    clock = SearchClock(4.0)  # deadline 14
    now[0] = 11.5
    clock.begin_search()  # the first pass took 1.5 s
    assert not clock.out_of_time()  # 11.5 + 1.5 <= 14
    now[0] = 12.0
    clock.lap()  # a search pass of 0.5 s
    assert not clock.out_of_time()  # 12.0 + 0.5
    now[0] = 13.6
    clock.lap()  # one of 1.6 s
    assert clock.out_of_time() and clock.stopped  # 13.6 + 1.6 > 14
    unlimited = SearchClock(None)
    now[0] = 1e9
    assert not unlimited.out_of_time()


def test_the_first_search_pass_is_estimated_without_reading_and_loading(monkeypatch):
    """Reading large clouds or loading a model is a one-off cost: it counts towards the limit, but the first search
    pass is taken to last as long as the preprocessing and the first pass only."""
    import hybridpoint.search as search

    now = [0.0]
    monkeypatch.setattr(search, "_now", lambda: now[0])
    clock = SearchClock(10.0)  # deadline 10
    now[0] = 6.0
    clock.begin_preprocessing()  # reading and loading took 6 s
    now[0] = 7.0
    clock.begin_search()  # preprocessing and the first pass: 1 s
    assert clock.pass_seconds == 1.0 and not clock.out_of_time()  # 7 + 1 <= 10 (counting the 6 s: 7 + 7 > 10)
    now[0] = 9.5
    assert clock.out_of_time()  # 9.5 + 1 > 10: the reading still counts towards the limit
