"""The controller's view of the output stage: waiting (WARN), alive (OK), gone (ERROR), back."""

import pytest

from optcar_core.stack.output_monitor import OutputMonitor, OutputState


class FakeClock:
    def __init__(self, t=0.0):
        self.t = t

    def __call__(self):
        return self.t


def test_waiting_until_the_first_heartbeat_then_alive_then_gone_after_the_timeout_and_back():
    clock = FakeClock(100.0)
    m = OutputMonitor(0.5, clock=clock)
    s = m.status()
    assert s.state is OutputState.WAITING and s.level == "WARN" and "/optcar/output" in s.message
    clock.t += 30.0  # waiting never turns into gone: nothing was there to lose
    assert m.status().state is OutputState.WAITING
    m.beat()
    clock.t += 0.5
    assert m.status().state is OutputState.ALIVE and m.status().level == "OK"
    clock.t += 0.01
    s = m.status()
    assert s.state is OutputState.GONE and s.level == "ERROR" and "0.51 s" in s.message and m.losses == 1
    assert m.status().state is OutputState.GONE and m.losses == 1  # counted once
    m.beat()
    assert m.status().state is OutputState.ALIVE
    clock.t += 1.0
    assert m.status().state is OutputState.GONE and m.losses == 2


def test_the_timeout_must_be_positive():
    with pytest.raises(ValueError, match="timeout"):
        OutputMonitor(0.0)
