"""CameraWatch: the agent notices a camera topic that went silent while states keep coming."""

from __future__ import annotations

from agent_node.runner import CameraWatch, TickExchange


def test_silence_is_reported_once_and_the_return_of_frames_too():
    watch = CameraWatch(silence_s=1.0)
    watch.state(1, now_s=0.0)
    assert watch.frame(1) == "" and watch.poll(5.0) == ""  # framed in time
    watch.state(2, now_s=10.0)
    assert watch.poll(10.9) == ""
    assert "camera topic is silent" in watch.poll(11.0)
    watch.state(3, now_s=11.0)
    assert watch.poll(12.5) == ""  # still silent: said once
    assert watch.silent_ticks == 2
    assert "back after 2 tick(s)" in watch.frame(4)
    assert not watch.silent


def test_a_frame_before_its_state_is_not_counted_missing():
    watch = CameraWatch(silence_s=0.5)
    watch.frame(7)
    watch.state(7, now_s=0.0)
    assert watch.poll(9.0) == ""


def test_missing_peers_names_neighbours_without_any_message():
    ex = TickExchange(peers=(2, 3), timeout_s=1.0)
    ex.add_neighbour(5, 2, (0.0, 0.0), None, done=True)
    assert ex.missing_peers(5) == [3]


def test_the_next_deadlines_are_the_earliest_time_limits_pending():
    """What the agent arms its one-shot timer at: the camera's and the neighbours' limits."""
    import numpy as np

    watch = CameraWatch(silence_s=0.5)
    assert watch.next_deadline() is None
    watch.state(1, now_s=2.0)
    watch.state(2, now_s=3.0)
    assert watch.next_deadline() == 2.5
    watch.frame(1)
    assert watch.next_deadline() == 3.5
    watch.frame(2)
    assert watch.next_deadline() is None

    ex = TickExchange(peers=(2, 3), timeout_s=1.0)
    assert ex.next_deadline() is None
    ex.add_state(10, object())
    assert ex.next_deadline() is None  # not encoded yet: nothing waits for neighbours
    ex.set_features(10, np.zeros(4, np.float32), now_s=5.0)
    assert ex.next_deadline() == 6.0
    ex.add_neighbour(10, 2, (0.0, 0.0), np.zeros(4, np.float32), done=False)
    assert ex.next_deadline() == 6.0  # vehicle 3 still awaited
    ex.add_neighbour(10, 3, (0.0, 0.0), None, done=True)
    assert ex.next_deadline() is None  # everyone heard
    ex.add_state(20, object())
    ex.set_features(20, np.zeros(4, np.float32), now_s=7.0)
    assert ex.ready(20, 8.0) == (True, True)  # timed out: both are absent from now on
    ex.take(20)
    assert ex.next_deadline() is None
