"""Shared by the benchmark scripts (run as ``python benchmarks/bench_x.py``, so this folder is
on ``sys.path``): wall-clock timing of a callable."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def time_ms(fn: Callable[[], object], repeats: int, sync: Callable[[], None]
            ) -> tuple[float, float]:
    """Median and 90th percentile, in ms, of ``repeats`` calls of ``fn`` after 3 warm-up calls
    (allocator, kernel selection); ``sync`` waits for the device (CUDA) before each reading."""
    for _ in range(3):
        fn()
    sync()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        samples.append((time.perf_counter() - start) * 1e3)
    samples.sort()
    p90 = samples[min(len(samples) - 1, int(round(0.9 * (len(samples) - 1))))]
    return statistics.median(samples), p90
