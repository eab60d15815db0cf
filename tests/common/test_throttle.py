"""rccmarl_common.throttle: a new kind of warning is always told, a repeat at most 1/period."""

from __future__ import annotations

import pytest

from rccmarl_common.throttle import KindThrottle, warning_kind


def test_kind_blanks_ticks_and_values_but_keeps_vehicle_ids():
    tail = ": the attack did not finish within deadline_s=0.05; clean frame passed on"
    a, b, c = "vehicle 2 tick 1" + tail, "vehicle 2 tick 140" + tail, "vehicle 3 tick 140" + tail
    assert warning_kind(a) == warning_kind(b) != warning_kind(c)
    assert warning_kind("acted without features of vehicle(s) [3] (no message within 0.10 s)") \
        == "acted without features of vehicle(s) [3] (no message within # s)"
    two = "tick 40: acted without features of vehicle(s) [2, 3] (no message within 0.10 s)"
    assert warning_kind(two) == (
        "tick #: acted without features of vehicle(s) [2, 3] (no message within # s)")
    assert warning_kind(two) != warning_kind(two.replace("[2, 3]", "[2]"))


def test_a_different_kind_within_the_period_is_let_through():
    t = KindThrottle(period_s=1.0)
    assert t.allow("vehicle 2 tick 1: the attack did not finish", 10.0)
    assert not t.allow("vehicle 2 tick 2: the attack did not finish", 10.5)  # same kind, 0.5 s
    assert t.allow("vehicle 2 tick 2: its state did not arrive", 10.5)  # rclpy's would drop it
    assert t.allow("vehicle 2 tick 3: the attack did not finish", 11.0)  # period over


def test_memory_is_bounded_and_bad_period_refused():
    t = KindThrottle(period_s=60.0, max_kinds=3)
    for i, word in enumerate("abcd"):
        assert t.allow(f"problem {word}", float(i))
    assert len(t._last) == 3 and t.allow("problem a", 4.0)  # the oldest kind was forgotten
    with pytest.raises(ValueError, match="period_s"):
        KindThrottle(period_s=-1.0)



def test_repeats_are_told_as_a_count():
    t = KindThrottle(period_s=10.0)
    text = "features of vehicle 2: checkpoint 'x' is not this agent's 'y'"
    assert t.let_through(text, 0.0) == 0  # a new kind: told in full
    assert [t.let_through(text, now) for now in (0.1, 0.2, 9.9)] == [None] * 3
    assert t.let_through(text, 10.0) == 3  # three repeats held back since
    assert t.let_through(text.replace("vehicle 2", "vehicle 3"), 10.1) == 0  # another kind
    assert t.let_through(text, 12.0) is None
    assert t.let_through(text, 20.0) == 1
