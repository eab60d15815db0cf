"""Checked-in tiny bags (tests/fixtures/bags) keep reading the same: format stability.

``tiny_s1``: one S1 episode of 2 rows, 3 vehicles, vehicle 2 done in the first transition,
4-dim features, written by ``write_episodes(make_episode(0, ticks=2, done_at={1: 0},
features_dim=4), start_time_ns=1 s, checkpoint_id="fixture")``. ``tiny_killed``: the same
MCAP with its summary cut off and no metadata.yaml, as a SIGKILLed recorder leaves it.

The fixtures were written before ``EpisodeData``'s risk fields moved to the post-action state
(s_{t+1}). The bags themselves mean the same as ever (each step info carries the risk of the
state at its own tick); that writer put ``p_tot[t]`` in the step info of tick ``t`` and zeros
in the last one, so the reader now finds them one row earlier, with row 0's in the
initial-risk extras. :func:`_as_written_before` states exactly that.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from test_bagio import assert_same, make_episode

from trainer.bags.dataset import load_episodes
from trainer.bags.schema import INITIAL_RISK_KEYS, EpisodeData, initial_risk_extra

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "bags"


def _as_written_before() -> EpisodeData:
    """make_episode's fixture episode as the reader sees it now (module docstring)."""
    ep = make_episode(0, ticks=2, done_at={1: 0}, features_dim=4)
    ep.extra.update(initial_risk_extra(ep.p_tot[0], ep.credit[0], float(ep.p_tot_system[0])))
    ep.p_tot = np.concatenate([ep.p_tot[1:], np.zeros_like(ep.p_tot[:1])])
    ep.credit = np.concatenate([ep.credit[1:], np.zeros_like(ep.credit[:1])])
    ep.p_tot_system = np.concatenate([ep.p_tot_system[1:], np.zeros(1, np.float32)])
    return ep


def test_tiny_fixture_reads_as_written() -> None:
    res = load_episodes(FIXTURES / "tiny_s1")
    assert res.report.clean, res.report.summary()
    (ep,) = res.episodes
    expect = _as_written_before()
    assert_same(expect, ep, extras=("features", "yaw_rad", "pairwise_risk", *INITIAL_RISK_KEYS))
    np.testing.assert_array_equal(ep.alive[:, 1], [True, False])
    np.testing.assert_array_equal(ep.extra["stamps_ns"], [1_000_000_000, 1_100_000_000])


def test_killed_fixture_is_recovered() -> None:
    res = load_episodes(FIXTURES / "tiny_killed")
    assert res.report.recovered == [str(FIXTURES / "tiny_killed")]
    assert any("truncated" in note for note in res.report.notes)
    assert_same(_as_written_before(), res.episodes[0], extras=INITIAL_RISK_KEYS)
