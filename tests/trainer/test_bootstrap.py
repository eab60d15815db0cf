"""trainer.reporting.bootstrap: the protocol's paired bootstrap comparison (pure)."""

from __future__ import annotations

import numpy as np
import pytest

from trainer.reporting.bootstrap import paired_bootstrap


def test_a_clear_difference_is_told_and_its_interval_holds_the_mean():
    rng = np.random.default_rng(1)
    b = rng.normal(0.0, 1.0, size=(3, 50))
    a = b + 0.5 + rng.normal(0.0, 0.1, size=(3, 50))  # paired: A = B + 0.5, little noise
    c = paired_bootstrap(a, b)
    assert c.low < c.mean < c.high and c.low > 0.4 and c.high < 0.6
    assert c.verdict == "A ahead" and paired_bootstrap(b, a).verdict == "B ahead"
    assert "A ahead" in str(c) and "10000 resamples" in str(c)


def test_pairing_removes_the_episode_to_episode_spread():
    """Episodes differ a lot (hard and easy seeds) but A is a little ahead on every one: the
    paired interval excludes zero, while the episodes' own spread is far larger."""
    rng = np.random.default_rng(2)
    hardness = rng.normal(0.0, 50.0, size=(3, 50))
    a, b = hardness + 1.0, hardness.copy()
    c = paired_bootstrap(a, b)
    assert c.verdict == "A ahead" and c.low == pytest.approx(1.0) == c.high
    assert np.std(a) > 40  # unpaired, the spread would swamp a difference of 1


def test_no_difference_is_not_distinguishable_and_the_result_is_reproducible():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(3, 50)), rng.normal(size=(3, 50))
    c = paired_bootstrap(a, b)
    assert c.verdict == "not distinguishable" and c.low < 0 < c.high
    assert paired_bootstrap(a, b) == c  # fixed bootstrap seed
    assert paired_bootstrap(a, b, seed=1) != c


def test_the_interval_narrows_with_more_episodes():
    rng = np.random.default_rng(4)
    wide = paired_bootstrap(rng.normal(size=(3, 10)), rng.normal(size=(3, 10)))
    narrow = paired_bootstrap(rng.normal(size=(3, 400)), rng.normal(size=(3, 400)))
    assert narrow.high - narrow.low < wide.high - wide.low


@pytest.mark.parametrize("a, b, match", [
    (np.zeros((3, 5)), np.zeros((2, 5)), "one shape"),
    (np.zeros(5), np.zeros(5), "one shape"),
    (np.full((1, 2), np.nan), np.zeros((1, 2)), "finite"),
])
def test_bad_input_is_refused(a, b, match):
    with pytest.raises(ValueError, match=match):
        paired_bootstrap(a, b)
