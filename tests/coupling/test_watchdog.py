"""Unit tests of the watchdog's limit and of the progress line's ETA (broker.broker)."""
from __future__ import annotations

import pytest

from broker.broker import (STALL_BEFORE_FIRST_WINDOW_S, STALL_MIN_S, STALL_WINDOWS, Broker,
                           Member, format_duration)


def _broker(stall_timeout: float, *members: Member) -> Broker:
    b = Broker.__new__(Broker)          # the limit needs only the case and the members
    b.case = {"coupling": {"stall_timeout": stall_timeout}}
    b.members = {m.name: m for m in members}
    return b


def test_a_given_stall_timeout_is_used_as_it_is():
    assert _broker(7.5, Member("a", "fluid", windows=3, slowest_s=100.0)).stall_limit() == 7.5


def test_the_automatic_limit_follows_the_slowest_window_but_not_the_first():
    # before any window: the start-up limit (window 0 may hold Numba compiles)
    assert _broker(0.0, Member("a", "fluid")).stall_limit() == STALL_BEFORE_FIRST_WINDOW_S
    # only window 0 done: judged by it
    one = Member("a", "fluid", windows=1, first_s=4.0)
    assert _broker(0.0, one).stall_limit() == STALL_WINDOWS * 4.0
    # later: the slowest window after the first (a 60 s compile in window 0 is ignored)
    later = Member("a", "fluid", windows=50, first_s=60.0, slowest_s=2.0)
    fast = Member("b", "structure", windows=50, first_s=1.0, slowest_s=0.01)
    assert _broker(0.0, later, fast).stall_limit() == STALL_WINDOWS * 2.0
    # never below the floor
    quick = Member("a", "fluid", windows=50, first_s=0.1, slowest_s=0.001)
    assert _broker(0.0, quick).stall_limit() == STALL_MIN_S


@pytest.mark.parametrize("seconds, text", [
    (0.4, "0 s"), (42, "42 s"), (185, "3 min 5 s"), (7 * 3600 + 12 * 60, "7 h 12 min"),
    (3 * 86400 + 5 * 3600, "3 d 5 h"), (12 * 86400, "12 d"), (1e300, "> 100 years"),
    (float("nan"), "unknown"), (float("inf"), "unknown"), (-1, "unknown"),
])
def test_the_eta_reads_as_a_duration(seconds, text):
    assert format_duration(seconds) == text
