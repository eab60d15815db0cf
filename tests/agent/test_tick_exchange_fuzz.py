"""TickExchange under malformed input (issue 13, fuzzing): stale, future and repeated stamps
cannot push the tick in progress out, and rejected neighbour messages change nothing."""

from __future__ import annotations

import numpy as np

from agent_node.runner import TickExchange

DT = 100_000_000  # one tick at 10 Hz, in ns
T0 = 50 * DT


def _img(value: int = 1) -> np.ndarray:
    return np.full((80, 160, 3), value, np.uint8)


def test_states_older_repeated_or_far_ahead_are_refused():
    ex = TickExchange(peers=(2,), timeout_s=1.0)
    assert ex.accept_state(T0, now_s=0.0, tick=50) == ""
    assert "stale" in ex.accept_state(T0 - 5 * DT, now_s=0.1, tick=50)
    assert "second state" in ex.accept_state(T0, now_s=0.1, tick=50)
    assert "from the future" in ex.accept_state(T0 + 1000 * DT, now_s=0.1, tick=50)
    assert ex.current == T0
    assert ex.accept_state(T0 + DT, now_s=0.2, tick=50) == "", "the next tick is accepted"
    assert ex.current == T0 + DT


def test_a_restarted_clock_is_accepted_after_reanchor_s_without_states():
    ex = TickExchange(peers=(2,), timeout_s=1.0, reanchor_s=3.0)
    ex.accept_state(T0, now_s=0.0, tick=50)
    assert "stale" in ex.accept_state(0, now_s=2.9, tick=0)
    assert ex.accept_state(0, now_s=3.1, tick=0) == ""
    assert ex.current == 0


def test_a_stale_state_of_a_later_tick_never_reanchors():
    """The fuzzer's stale states (the current tick number, a stamp 100 s back) reached the
    agents whenever the flooded sim took over 3 s for a tick; they were acted on, and the
    agents' authentic controls carried the junk stamps."""
    ex = TickExchange(peers=(2,), timeout_s=1.0, reanchor_s=3.0)
    ex.accept_state(T0, now_s=0.0, tick=50)
    assert "stale" in ex.accept_state(T0 - 1000 * DT, now_s=10.0, tick=50)
    assert ex.current == T0
    assert ex.accept_state(T0 + DT, now_s=10.1, tick=51) == "", "the sim's next tick"


def test_a_flood_of_stale_and_future_frames_leaves_the_tick_in_progress_intact():
    ex = TickExchange(peers=(2,), timeout_s=1.0, keep_ticks=8)
    ex.accept_state(T0, now_s=0.0, tick=50)
    ex.add_state(T0, object())
    rejected = 0
    for i in range(500):
        for key in (T0 - (i + 1) * DT, T0 + (1000 + i) * DT):
            if ex.admit(key):
                rejected += 1
            else:
                ex.add_image(key, _img())
    assert rejected == 1000, "every stale and far-future stamp is refused"
    assert ex.add_image(T0, _img(7))
    obs = ex.observation(T0)
    assert obs is not None and int(obs[0][0, 0, 0]) == 7


def test_the_first_frame_of_a_tick_is_kept():
    ex = TickExchange(peers=(), timeout_s=1.0)
    ex.accept_state(T0, now_s=0.0, tick=50)
    assert ex.add_image(T0, _img(3))
    assert not ex.add_image(T0, _img(9)), "a second frame of the stamp is refused"
    ex.add_state(T0, object())
    obs = ex.observation(T0)
    assert obs is not None and int(obs[0][0, 0, 0]) == 3


def test_a_neighbours_first_authentic_features_are_not_replaced():
    ex = TickExchange(peers=(2,), timeout_s=1.0)
    ex.accept_state(T0, now_s=0.0, tick=50)
    ex.add_image(T0, _img())
    ex.add_state(T0, object())
    ex.set_features(T0, np.zeros(4, np.float32), now_s=0.0)
    good = np.ones(4, np.float32)
    ex.add_neighbour(T0, 2, (1.0, 2.0), good, done=False)
    ex.add_neighbour(T0, 2, (9.0, 9.0), None, done=True)
    assert ex.ready(T0, now_s=0.0) == (True, False)
    _, usable = ex.take(T0)
    assert len(usable) == 1 and usable[0][0] == (1.0, 2.0)
    assert np.array_equal(usable[0][1], good)


def test_neighbour_features_of_old_or_far_future_ticks_are_not_admitted():
    ex = TickExchange(peers=(2,), timeout_s=1.0)
    assert ex.admit(T0 + 10**12) == "", "before the first state anything is kept (bounded)"
    ex.accept_state(T0, now_s=0.0, tick=50)
    assert "stale" in ex.admit(T0 - DT)
    assert ex.admit(T0) == "" and ex.admit(T0 + DT) == ""
    assert "future" in ex.admit(T0 + 11 * DT)
