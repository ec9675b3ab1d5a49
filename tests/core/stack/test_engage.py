import pytest

from optcar_core.stack.engage import CommandMux, EngageConditions, EngageConfig, EngageGate

FRESH = EngageConditions(state_fresh=True, controller_error=False)


class FakeClock:
    def __init__(self, t=0.0):
        self.t = t

    def __call__(self):
        return self.t


def make(**kw):
    clock = FakeClock(100.0)
    return EngageGate(EngageConfig(**kw), clock=clock), clock


def test_starts_disengaged_and_stays_so_without_a_request():
    gate, clock = make(deadman_timeout=0.2)
    gate.deadman(True)
    for _ in range(5):
        clock.t += 0.05
        gate.deadman(True)
        assert not gate.update(FRESH).engaged
    assert gate.state.reason == "not engaged since start-up"


def test_engage_needs_the_deadman_held():
    gate, clock = make()
    r = gate.request(True, FRESH)
    assert not r.success and "no deadman (joy) message yet" in r.message and not gate.engaged
    gate.deadman(False)
    r = gate.request(True, FRESH)
    assert not r.success and "deadman (joy) not held" in r.message
    gate.deadman(True)
    assert gate.request(True, FRESH).message == "engaged"
    assert gate.request(True, FRESH).message == "already engaged"
    assert gate.engaged and gate.state.engagements == 1


def test_engage_refused_on_stale_odometry_or_controller_error():
    gate, _ = make(deadman="none")
    r = gate.request(True, EngageConditions(state_fresh=False, controller_error=True))
    assert not r.success
    assert r.message == "not engaged: odometry (/optcar/state) stale; the controller reports ERROR"


def test_deadman_released_disengages_and_holding_again_does_not_reengage():
    gate, clock = make()
    gate.deadman(True)
    assert gate.request(True, FRESH).success
    gate.deadman(False)
    s = gate.update(FRESH)
    assert not s.engaged and s.reason == "disengaged: deadman (joy) not held" and s.disengagements == 1
    gate.deadman(True)
    assert not gate.update(FRESH).engaged  # stays disengaged until engaged again
    assert gate.request(True, FRESH).success and gate.state.engagements == 2


def test_silent_deadman_disengages_after_its_timeout():
    clock = FakeClock(0.0)
    gate = EngageGate(EngageConfig(deadman="heartbeat", deadman_timeout=0.25), clock=clock)
    gate.deadman(True)
    assert gate.request(True, FRESH).success
    # last heartbeat at t = 0: still fresh at 0.25 (age <= timeout, exact in binary), lost at 0.26
    clock.t = 0.25
    assert gate.update(FRESH).engaged
    clock.t = 0.26
    s = gate.update(FRESH)
    assert not s.engaged and "deadman (heartbeat) silent for 0.26 s" in s.reason


@pytest.mark.parametrize("conditions, why", [
    (EngageConditions(state_fresh=False, controller_error=False), "odometry (/optcar/state) stale"),
    (EngageConditions(state_fresh=True, controller_error=True), "the controller reports ERROR"),
])
def test_stale_odometry_and_controller_error_disengage_and_latch(conditions, why):
    gate, _ = make(deadman="none")
    assert gate.request(True, FRESH).success
    s = gate.update(conditions)
    assert not s.engaged and s.reason == f"disengaged: {why}"
    assert not gate.update(FRESH).engaged  # the condition is back: still disengaged


def test_disengage_request_always_granted():
    gate, _ = make(deadman="none")
    assert gate.request(False, FRESH).message == "already disengaged"
    gate.request(True, FRESH)
    r = gate.request(False, EngageConditions(False, True))
    assert r.success and r.message == "disengaged" and not gate.engaged


def test_a_new_gate_is_disengaged_whatever_the_old_one_was():
    # a restart builds a new gate: nothing carries over
    gate, _ = make(deadman="none")
    gate.request(True, FRESH)
    assert gate.engaged
    again, _ = make(deadman="none")
    assert not again.engaged and again.update(FRESH).engaged is False


def test_auto_engages_when_nothing_blocks_and_again_after_a_loss():
    gate, _ = make(deadman="none", auto=True)
    assert not gate.update(EngageConditions(False, False)).engaged
    assert gate.update(FRESH).engaged
    assert not gate.update(EngageConditions(False, False)).engaged
    assert gate.update(FRESH).engaged and gate.state.engagements == 2


@pytest.mark.parametrize("kw, match", [
    ({"deadman": "button"}, "EngageConfig.deadman must be one of joy, heartbeat, none, got 'button'"),
    ({"deadman_timeout": 0.0}, r"EngageConfig.deadman_timeout must be a number in \[0.005, 10\], got 0.0"),
    ({"deadman_timeout": 11.0}, r"EngageConfig.deadman_timeout must be a number in \[0.005, 10\], got 11.0"),
    ({"auto": 1}, "EngageConfig.auto must be true or false, got 1"),
])
def test_bad_config_names_the_field_and_value(kw, match):
    with pytest.raises(ValueError, match=match):
        EngageConfig(**kw)


def test_mux_teleop_wins_while_fresh_then_autonomy():
    clock = FakeClock(0.0)
    mux = CommandMux(0.1, clock=clock)
    assert mux.offer("autonomy") and mux.active == "autonomy"
    assert mux.offer("teleop")
    clock.t = 0.05
    assert not mux.offer("autonomy")          # teleop 0.05 s old: teleop drives
    clock.t = 0.1
    assert not mux.offer("autonomy")          # 0.1 s old: still fresh (age <= timeout)
    clock.t = 0.11
    assert mux.offer("autonomy") and mux.active == "autonomy"
    assert mux.switches == 2                  # autonomy -> teleop -> autonomy
    with pytest.raises(ValueError, match="CommandMux source must be one of teleop, autonomy, got 'joy'"):
        mux.offer("joy")


def test_the_deadman_timeout_bounds_are_the_range_pwm_output_declared_before():
    from optcar_core.config import Bounds, field_bounds

    # pwm_output's former ENGAGE_RANGES = {"engage.deadman_timeout": (0.005, 10.0)}
    assert field_bounds(EngageConfig, "engage.") == {"engage.deadman_timeout": Bounds(0.005, 10.0)}
