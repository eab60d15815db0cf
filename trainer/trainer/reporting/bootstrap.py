"""The protocol's comparison rule: a paired bootstrap interval of "method A minus method B".

docs/protocol.md: "A beats B" on a metric when the 95 % interval of the difference excludes
zero. Each resample draws the training seeds with replacement and, within each drawn seed, the
test episodes with replacement; A and B share the draw (the same episode seeds, and seed
index ``s`` of A with seed index ``s`` of B), so the interval is of the paired difference. The
bootstrap seed is fixed, so a table regenerated from the same episodes gives the same
intervals. Pure: numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["Comparison", "paired_bootstrap"]

#: resamples and bootstrap seed of the protocol
RESAMPLES = 10_000
SEED = 0


@dataclass(frozen=True)
class Comparison:
    """The mean paired difference A - B and its bootstrap interval."""

    mean: float
    low: float
    high: float
    level: float
    resamples: int

    @property
    def verdict(self) -> str:
        """``A ahead`` / ``B ahead`` when the interval excludes zero, else ``not
        distinguishable``."""
        if self.low > 0:
            return "A ahead"
        if self.high < 0:
            return "B ahead"
        return "not distinguishable"

    def __str__(self) -> str:
        return (f"{self.mean:+.3f} [{self.low:+.3f}, {self.high:+.3f}] "
                f"({self.level:.0%} paired bootstrap, {self.resamples} resamples): "
                f"{self.verdict}")


def paired_bootstrap(a: npt.ArrayLike, b: npt.ArrayLike, *, resamples: int = RESAMPLES,
                     seed: int = SEED, level: float = 0.95) -> Comparison:
    """Interval of mean(A) - mean(B) for per-episode metrics shaped (training seeds, test
    episodes), the same episode seeds in the same columns of A and B."""
    a_arr, b_arr = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a_arr.ndim != 2 or a_arr.shape != b_arr.shape or 0 in a_arr.shape:
        raise ValueError(f"A and B must have one shape (training seeds, test episodes), got "
                         f"{a_arr.shape} and {b_arr.shape}")
    if not (np.isfinite(a_arr).all() and np.isfinite(b_arr).all()):
        raise ValueError("A and B must be finite (a missing episode is not a number)")
    if resamples < 1 or not 0 < level < 1:
        raise ValueError(f"resamples must be >= 1 and level in (0, 1), got {resamples}, "
                         f"{level}")
    diff = a_arr - b_arr
    seeds, episodes = diff.shape
    rng = np.random.default_rng(seed)
    drawn_seeds = rng.integers(0, seeds, size=(resamples, seeds))
    drawn_episodes = rng.integers(0, episodes, size=(resamples, seeds, episodes))
    stats = diff[drawn_seeds[:, :, None], drawn_episodes].mean(axis=(1, 2))
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(stats, [tail, 1.0 - tail])
    return Comparison(float(diff.mean()), float(low), float(high), level, resamples)
