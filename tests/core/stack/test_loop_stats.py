import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from optcar_core.stack.loop_stats import LoopStats


def test_percentiles_by_hand():
    stats = LoopStats()
    for ms in range(1, 11):
        stats.record(ms)
    # 1..10 with linear interpolation: p50 at rank 4.5 -> 5.5; p99 at rank 0.99 * 9 = 8.91 -> 9 + 0.91 = 9.91
    assert_allclose([stats.p50, stats.p99], [5.5, 9.91])
    assert stats.count == 10 and stats.deadline_misses == 0


def test_window_keeps_the_last_samples_and_misses_count_them_all():
    stats = LoopStats(window=4, deadline_ms=5.0)
    for ms in range(1, 11):
        stats.record(ms)
    # the window holds 7, 8, 9, 10: p50 = 8.5; p99 at rank 0.99 * 3 = 2.97 -> 9 + 0.97 = 9.97
    assert_allclose([stats.p50, stats.p99], [8.5, 9.97])
    # 6..10 are above 5 ms (5 itself is on time), although 6 is no longer in the window
    assert stats.deadline_misses == 5 and stats.count == 10
    assert stats.as_dict() == {"loop_p50_ms": stats.p50, "loop_p99_ms": stats.p99, "deadline_misses": 5, "steps": 10}


def test_ring_is_preallocated_and_matches_numpy_over_many_samples():
    rng = np.random.default_rng(0)
    samples = rng.exponential(10.0, 5000)
    stats = LoopStats(window=1000, deadline_ms=20.0)
    buffer = stats._ring
    for ms in samples:
        stats.record(ms)
    assert stats._ring is buffer and buffer.shape == (1000,)
    assert_allclose([stats.p50, stats.p99], np.percentile(samples[-1000:], [50, 99]))
    assert stats.deadline_misses == int(np.sum(samples > 20.0))


def test_empty_and_non_finite():
    stats = LoopStats(deadline_ms=20.0)
    assert math.isnan(stats.p50) and math.isnan(stats.as_dict()["loop_p99_ms"]) and stats.as_dict()["steps"] == 0
    stats.record(float("nan"))
    assert stats.deadline_misses == 1
    stats.reset()
    assert stats.count == 0 and stats.deadline_misses == 0


@pytest.mark.parametrize("kwargs, field", [({"window": 0}, "window"), ({"window": 2.5}, "window"),
                                           ({"deadline_ms": -1.0}, "deadline_ms")])
def test_bad_arguments_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        LoopStats(**kwargs)
