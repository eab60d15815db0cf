"""Checked-in tiny bags (tests/fixtures/bags) keep reading the same: format stability.

``tiny_s1``: one S1 episode of 2 rows, 3 vehicles, vehicle 2 done in the first transition,
4-dim features, written by ``write_episodes(make_episode(0, ticks=2, done_at={1: 0},
features_dim=4), start_time_ns=1 s, checkpoint_id="fixture")``. ``tiny_killed``: the same
MCAP with its summary cut off and no metadata.yaml, as a SIGKILLed recorder leaves it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from trainer.dataset import load_episodes

from test_bagio import assert_same, make_episode

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "bags"


def test_tiny_fixture_reads_as_written() -> None:
    res = load_episodes(FIXTURES / "tiny_s1")
    assert res.report.clean, res.report.summary()
    (ep,) = res.episodes
    assert_same(make_episode(0, ticks=2, done_at={1: 0}, features_dim=4), ep,
                extras=("features", "yaw_rad", "pairwise_risk"))
    np.testing.assert_array_equal(ep.alive[:, 1], [True, False])
    np.testing.assert_array_equal(ep.extra["stamps_ns"], [1_000_000_000, 1_100_000_000])


def test_killed_fixture_is_recovered() -> None:
    res = load_episodes(FIXTURES / "tiny_killed")
    assert res.report.recovered == [str(FIXTURES / "tiny_killed")]
    assert any("truncated" in note for note in res.report.notes)
    assert_same(make_episode(0, ticks=2, done_at={1: 0}, features_dim=4), res.episodes[0])
