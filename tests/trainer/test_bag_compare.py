"""trainer.bags.compare: bags keyed by topic and stamp, compared by payload digest (no ROS)."""

from __future__ import annotations

import shutil

from test_bagio import make_episode

from trainer.bags.bagio import write_episodes
from trainer.bags.compare import compare_bags, main


def test_the_same_episode_written_twice_is_identical(tmp_path):
    ep = make_episode(0, ticks=4)
    write_episodes(tmp_path / "a", [ep])
    write_episodes(tmp_path / "b", [ep])
    diff = compare_bags(tmp_path / "a", tmp_path / "b")
    # camera, state, features and control of 3 vehicles for 4 ticks (no attacked frames)
    assert diff.identical and diff.counts == (48, 48), diff.lines()
    assert diff.first_difference_ns() is None and diff.lines()[-1] == "identical"
    assert main([str(tmp_path / "a"), str(tmp_path / "b")]) == 0


def test_one_changed_action_is_found_at_its_topic_and_stamp(tmp_path, capsys):
    ep = make_episode(0, ticks=4)
    write_episodes(tmp_path / "a", [ep], start_time_ns=5_000_000_000)
    ep.raw_actions[2, 1, 0] += 0.25  # vehicle 2's command of tick 2
    write_episodes(tmp_path / "b", [ep], start_time_ns=5_000_000_000)
    diff = compare_bags(tmp_path / "a", tmp_path / "b")
    assert list(diff.changed) == ["/vehicle_2/control"] and not diff.only_a and not diff.only_b
    (stamp,) = diff.changed["/vehicle_2/control"]
    assert diff.first_difference_ns() == stamp
    assert main([str(tmp_path / "a"), str(tmp_path / "b")]) == 1
    out = capsys.readouterr().out
    assert "/vehicle_2/control: 1 differ, first at" in out and "first difference at" in out


def test_messages_in_one_bag_only_and_a_leaf_filter(tmp_path):
    write_episodes(tmp_path / "long", [make_episode(0, ticks=4)])
    write_episodes(tmp_path / "short", [make_episode(0, ticks=3)])
    diff = compare_bags(tmp_path / "long", tmp_path / "short", leaves=("state",))
    assert set(diff.only_a) == {"/vehicle_1/state", "/vehicle_2/state", "/vehicle_3/state"}
    assert all(v == [300_000_000] for v in diff.only_a.values()), diff.only_a  # tick 3
    assert not diff.only_b and diff.counts == (12, 9)


def test_a_missing_or_empty_bag_is_a_one_line_error(tmp_path, capsys):
    write_episodes(tmp_path / "a", [make_episode(0, ticks=2)])
    assert main([str(tmp_path / "a"), str(tmp_path / "nope")]) == 2
    assert "no such bag" in capsys.readouterr().err
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    leaf = "camera/image_attacked"
    assert main([str(tmp_path / "a"), str(tmp_path / "b"), "--leaves", leaf]) == 2
    assert "no messages on the leaves camera/image_attacked" in capsys.readouterr().err
