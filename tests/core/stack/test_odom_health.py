"""Odometry rate and latency checks (stack/odom_health.py)."""

import math

import pytest

from optcar_core.config import Bounds, field_bounds
from optcar_core.stack.odom_health import OdomHealth, OdomHealthConfig


def feed(health, rate_hz, seconds, *, start=0.0, latency=0.0):
    """Samples at ``rate_hz`` from ``start`` for ``seconds``, each arriving ``latency`` after its stamp."""
    n = round(rate_hz * seconds)
    for k in range(n):
        now = start + k / rate_hz
        health.record(now - latency, now)
    return start + (n - 1) / rate_hz


def test_a_steady_50_hz_localiser_is_ok():
    health = OdomHealth()
    last = feed(health, 50.0, 2.0, latency=0.01)
    s = health.status(last)
    # The window (last - 1 s, last] holds the arrivals last - 0.98 ... last: 50 samples, 50 Hz.
    assert s.level == "OK" and s.problems == () and s.rate_hz == pytest.approx(50.0)
    assert s.latency_max_s == pytest.approx(0.01)


def test_the_rate_is_judged_only_after_a_whole_window():
    health = OdomHealth(OdomHealthConfig(min_rate=20.0))
    last = feed(health, 5.0, 0.6)  # 3 samples at 0, 0.2, 0.4: too few for 20 Hz, but 0.4 s < 1 s of window
    s = health.status(last)
    assert s.level == "OK" and math.isnan(s.rate_hz)
    last = feed(health, 5.0, 1.0, start=last + 0.2)  # 5 more: 0.6 ... 1.4
    s = health.status(last)
    # (0.4, 1.4] holds 0.6, 0.8, 1.0, 1.2, 1.4: 5 Hz, below 20 Hz.
    assert s.level == "WARN" and s.rate_hz == pytest.approx(5.0)
    assert s.problems == ("odometry at 5.0 Hz (min_rate 20)",)


def test_late_odometry_is_a_warning_and_a_stop_is_an_error():
    health = OdomHealth(OdomHealthConfig(max_latency=0.1))
    last = feed(health, 50.0, 1.5, latency=0.25)
    s = health.status(last)
    assert s.level == "WARN" and s.problems == ("odometry 250 ms late (max_latency 100 ms)",)
    # Nothing for 1 s after the last sample: the window is empty.
    s = health.status(last + 1.0)
    assert s.level == "ERROR" and s.problems == ("no odometry for over 1 s",) and s.rate_hz == 0.0
    # It comes back, on time.
    feed(health, 50.0, 1.2, start=last + 3.0)
    assert health.status(last + 3.0 + 1.18).level == "OK"


def test_checks_at_zero_are_off_and_a_clock_that_goes_back_starts_over():
    health = OdomHealth(OdomHealthConfig(min_rate=0.0, max_latency=0.0))
    last = feed(health, 2.0, 3.0, latency=5.0)
    assert health.status(last).level == "OK"
    health = OdomHealth()
    feed(health, 50.0, 2.0, start=100.0)
    health.record(0.0, 0.0)  # a new simulation from t = 0
    s = health.status(0.0)
    assert s.level == "OK" and math.isnan(s.rate_hz)
    assert OdomHealth().status(5.0).level == "OK"  # no sample yet: nothing to judge


@pytest.mark.parametrize("field,value", [("min_rate", -1.0), ("max_latency", math.nan), ("window", 0.0),
                                         ("min_rate", True)])
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"OdomHealthConfig.{field}"):
        OdomHealthConfig(**{field: value})


@pytest.mark.parametrize("field, value, message", [
    ("min_rate", 1000.5, "OdomHealthConfig.min_rate must be a number in [0, 1000] (0: off), got 1000.5"),
    ("max_latency", -0.1, "OdomHealthConfig.max_latency must be a number in [0, 10] (0: off), got -0.1"),
    ("window", 0.01, "OdomHealthConfig.window must be a number in [0.05, 60], got 0.01"),
])
def test_a_setting_out_of_its_bounds_names_the_field_the_range_and_the_value(field, value, message):
    with pytest.raises(ValueError) as info:
        OdomHealthConfig(**{field: value})
    assert str(info.value) == message


def test_the_bounds_are_the_ranges_odom_ingest_declared_before():
    # odom_ingest's former HEALTH_RANGES; 0 turns the rate and the latency checks off
    was = {"health.min_rate": (0.0, 1000.0), "health.max_latency": (0.0, 10.0), "health.window": (0.05, 60.0)}
    off = {"health.min_rate": 0.0, "health.max_latency": 0.0}
    assert field_bounds(OdomHealthConfig, "health.") == {n: Bounds(lo, hi, off.get(n)) for n, (lo, hi) in was.items()}
