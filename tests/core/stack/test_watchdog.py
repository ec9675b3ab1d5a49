import math

import pytest
from numpy.testing import assert_allclose

from optcar_core.stack.watchdog import Watchdog


class FakeClock:
    def __init__(self, t=0.0):
        self.t = t

    def __call__(self):
        return self.t


def test_never_fed_channels_are_stale():
    dog = Watchdog(clock=FakeClock())
    assert dog.stale() == ("command", "state") and not dog.ok
    assert dog.age("state") == math.inf


def test_fresh_within_timeout_and_stale_after_it():
    clock = FakeClock(10.0)
    dog = Watchdog(0.1, clock=clock)
    dog.feed("state")
    clock.t = 10.05
    dog.feed("command")
    assert dog.stale() == () and dog.ok
    # state fed 0.1 s ago: fresh exactly at the timeout (age <= timeout), stale just after
    clock.t = 10.1
    assert dog.ok
    clock.t = 10.1001
    assert dog.stale() == ("state",) and not dog.ok
    assert_allclose([dog.age("state"), dog.age("command")], [0.1001, 0.0501])
    clock.t = 10.2
    assert dog.stale() == ("command", "state")
    dog.feed("state")
    dog.feed("command")
    assert dog.ok


def test_reset_makes_every_channel_stale_until_fed():
    clock = FakeClock()
    dog = Watchdog(0.5, channels=("odom", "cmd", "imu"), clock=clock)
    for name in dog.channels:
        dog.feed(name)
    assert dog.ok
    dog.reset()
    assert dog.stale() == ("odom", "cmd", "imu")
    dog.feed("cmd")
    assert dog.stale() == ("odom", "imu")


def test_default_clock_is_steady():
    dog = Watchdog(5.0, channels=("x",))
    dog.feed("x")
    assert dog.ok and 0.0 <= dog.age("x") < 5.0


@pytest.mark.parametrize("timeout", [0.0, -0.1, math.nan, math.inf, True, "0.1"])
def test_timeout_must_be_positive(timeout):
    with pytest.raises(ValueError, match="timeout"):
        Watchdog(timeout)


def test_bad_channels_and_unknown_feeds_are_errors():
    with pytest.raises(ValueError, match="channels"):
        Watchdog(channels=())
    with pytest.raises(ValueError, match="channels"):
        Watchdog(channels="command")   # a bare string, not a sequence of names
    with pytest.raises(ValueError, match="distinct"):
        Watchdog(channels=("a", "a"))
    dog = Watchdog(clock=FakeClock())
    with pytest.raises(KeyError, match="'cmd'.*command, state"):
        dog.feed("cmd")
