"""``ros2 run trainer record`` + ``ros2 run trainer replay`` as a user runs them (harness)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from test_bagio import assert_same, make_episode

from trainer.bags.bagio import write_episodes
from trainer.bags.dataset import load_episodes


@pytest.mark.system
def test_ros2_run_replay_into_record(ros_system, tmp_path: Path) -> None:  # noqa: ANN001
    """A bag replayed by one node and recorded by another reads back identical."""
    eps = [make_episode(0, ticks=3, done_at={0: 1}, features_dim=4),
           make_episode(1, ticks=2, features_dim=4)]
    write_episodes(tmp_path / "src", eps)
    rec = ros_system.start("trainer", "record", params={
        "output": str(tmp_path / "rec"), "discovery_period_s": 0.1})
    rec.wait_for_log("recording into")
    play = ros_system.start("trainer", "replay", params={
        "bag": str(tmp_path / "src"), "mode": "as_fast", "wait_for_subscribers_s": 20.0})
    assert play.wait_exit(60) == 0, play.log()
    assert "replayed" in play.log()
    time.sleep(0.5)
    assert ros_system.stop(rec) == 0
    assert "recorded" in rec.log()
    res = load_episodes(tmp_path / "rec")
    assert res.report.clean, res.report.summary()
    for a, b in zip(eps, res.episodes, strict=True):
        assert_same(a, b, extras=("features",))
