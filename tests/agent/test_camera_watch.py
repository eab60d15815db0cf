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
