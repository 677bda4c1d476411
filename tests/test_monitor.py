"""The monitor's bookkeeping of the live path: latency statistics in constant memory."""

import numpy as np

from torquewatch.monitor import LatencyStats


def test_latency_quantiles_in_constant_memory_match_the_exact_ones():
    rng = np.random.default_rng(3)
    values = np.concatenate([rng.gamma(2.0, 0.3, 200_000), rng.uniform(2.0, 40.0, 500)])  # ms, a long tail
    stats = LatencyStats()
    size = stats._bins.nbytes
    for value in values:
        stats.add(float(value))
    assert stats._bins.nbytes == size and stats.count == len(values)  # nothing grows with the samples
    summary = stats.summary()
    assert abs(summary["median"] - np.median(values)) <= 0.05
    assert abs(summary["p99"] - np.quantile(values, 0.99)) <= 0.05
    assert LatencyStats().summary() == {"median": None, "p99": None}
    beyond = LatencyStats(max_ms=10.0)
    for value in (1.0, 2.0, 500.0):
        beyond.add(value)
    assert beyond.quantile(1.0) == 500.0 and beyond.quantile(0.5) == 2.005
    beyond.add(float("nan"))
    assert beyond.count == 3
