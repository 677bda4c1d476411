"""The monitor's bookkeeping of the live path: latency statistics in constant memory."""

import numpy as np
import pytest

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


def test_latency_quantiles_are_within_half_a_bin_of_the_samples():
    """Nearest-rank quantiles from the histogram: within 0.005 ms (half a 0.01 ms bin) of the exact sample, for
    values anywhere in their bins (a ceil for the bin index, or the bin's edge reported, is off by more)."""
    from torquewatch.monitor import LatencyStats

    rng = np.random.default_rng(3)
    values = rng.uniform(0.0, 5.0, 5001)
    stats = LatencyStats()
    for v in values:
        stats.add(float(v))
    ordered = np.sort(values)
    for p in (0.01, 0.25, 0.5, 0.9, 0.99):
        exact = ordered[max(1, int(np.ceil(p * len(values)))) - 1]
        assert abs(stats.quantile(p) - exact) <= 0.005 + 1e-12, p
    edge = LatencyStats()
    edge.add(0.0199)  # in the bin [0.01, 0.02): its centre is 0.015
    assert edge.quantile(0.5) == pytest.approx(0.015)
