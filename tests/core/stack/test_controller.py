import dataclasses
import math

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from optcar_core.config import ConfigError
from optcar_core.control.cost import TrackingCostConfig
from optcar_core.control.mppi import MPPIConfig
from optcar_core.control.pwm import ActuationConfig, PwmController
from optcar_core.models.checkpoint import CheckpointError, save_checkpoint
from optcar_core.models.fkd import FKDConfig, build_model
from optcar_core.reference import ReferencePath
from optcar_core.stack.controller import (
    ControllerConfig,
    ControllerRuntime,
    Level,
    ReferenceConfig,
    load_controller_config,
)
from optcar_core.stack.mock_vehicle import MockVehicle, MockVehicleConfig
from optcar_core.state import PX, PY, VX

N = 20  # horizon in these tests (small, for speed)
MPPI_SMALL = dataclasses.replace(MPPIConfig(), samples=32, horizon=N)


def config(**changes):
    return ControllerConfig(mppi=MPPI_SMALL, **changes)


def at_rest(x, y, yaw):
    s = np.zeros(13)
    s[PX], s[PY], s[5], s[6] = x, y, math.sin(yaw / 2), math.cos(yaw / 2)
    return s


START = ReferencePath.figure8(amplitude=8.3).start_pose()  # (8.3, 0), heading +pi/2
CRUISE = np.tile([2.0, 0.0], (N, 1))  # the reset plan: v_ref = 2 m/s (TrackingCostConfig's default), straight
S0 = at_rest(START.x, START.y, START.yaw)


def history(rows, state=S0):
    return dict(states=np.tile(state, (rows, 1)).astype(np.float32), actions=np.zeros((rows, 2), np.float32),
                current_state=state.astype(np.float32))


def test_neutral_while_the_history_is_short():
    rt = ControllerRuntime(config(min_history=5))
    out = rt.step(**history(3))
    assert out.level is Level.WARN and out.message == "history 3/5 steps"
    assert_allclose(out.action, [0.0, 0.0])
    assert out.plan is None and out.rollouts is None and out.context is None
    assert rt.stats.count == 1 and out.loop_ms > 0.0 and rt.errors == 0
    # MPPI did not run: the first real step is the same as a fresh runtime's
    assert_allclose(rt.step(**history(5)).action, ControllerRuntime(config(min_history=5)).step(**history(5)).action)


@pytest.mark.parametrize("horizon", [N, 50])
def test_dbm_mppi_drives_forward_from_rest_on_the_figure8_start(horizon):
    rt = ControllerRuntime(ControllerConfig(mppi=dataclasses.replace(MPPI_SMALL, horizon=horizon)))
    assert rt.model_name == "dbm" and rt.min_history == 1 and rt.history == 250
    out = rt.step(**history(250), want_rollouts=True)
    assert out.level is Level.OK and out.message == "ok"
    # standing still (last action 0), the rate limit allows at most 0.5 m/s and 0.05 rad in the first step
    assert 0.0 < out.action[0] <= 0.5 + 1e-6 and abs(out.action[1]) <= 0.05 + 1e-6
    assert out.plan.shape == (horizon, 13) and np.all(np.isfinite(out.plan))
    # the predicted car rolls forward up the start heading (+y)
    assert out.plan[-1, VX] > 0.2 and out.plan[-1, PY] > START.y + 0.02 and abs(out.plan[-1, PX] - START.x) < 0.5
    assert out.rollouts.shape == (16, horizon, 13) and out.context is None
    # the shown rollouts' costs S_k, for colouring them: the marker subset of the samples' costs
    assert out.rollout_costs.shape == (16,) and np.all(np.isfinite(out.rollout_costs))
    assert rt.step(**history(250)).rollout_costs is None


def test_an_exception_in_the_dynamics_is_an_error_and_the_next_step_recovers(monkeypatch):
    rt = ControllerRuntime(config())
    rt.step(**history(250))

    def boom(state, actions, context):
        raise RuntimeError("boom")

    monkeypatch.setattr(rt.mppi.dynamics, "rollout", boom)
    out = rt.step(**history(250))
    assert out.level is Level.ERROR and "RuntimeError: boom" in out.message
    assert_allclose(out.action, [0.0, 0.0]) and rt.errors == 1 and rt.stats.count == 2
    assert_allclose(rt.mppi.plan, CRUISE)  # MPPI was reset
    monkeypatch.undo()
    out = rt.step(**history(250))
    assert out.level is Level.OK
    # it starts again from the reset plan and seed, exactly as a fresh runtime does
    assert_allclose(out.action, ControllerRuntime(config()).step(**history(250)).action)


def test_a_nan_rollout_is_an_error(monkeypatch):
    rt = ControllerRuntime(config())
    monkeypatch.setattr(rt.mppi.dynamics, "rollout",
                        lambda state, actions, context: torch.full((*actions.shape[:2], 13), math.nan))
    out = rt.step(**history(250))
    assert out.level is Level.ERROR and "non-finite" in out.message and rt.errors == 1
    assert_allclose(out.action, [0.0, 0.0])


def test_bad_inputs_never_raise():
    rt = ControllerRuntime(config())
    out = rt.step(states=np.zeros((4, 12)), actions=np.zeros((4, 2)), current_state=S0)
    assert out.level is Level.ERROR and "(n, 13)" in out.message
    bad = history(10)
    bad["current_state"] = np.full(13, np.nan)
    assert rt.step(**bad).level is Level.ERROR and rt.errors == 2


def test_a_neutral_step_after_driving_resets_the_plan():
    rt = ControllerRuntime(config(min_history=5))
    for _ in range(3):
        rt.step(**history(10))
    assert not np.allclose(rt.mppi.plan, CRUISE)
    assert rt.step(**history(2)).level is Level.WARN
    assert_allclose(rt.mppi.plan, CRUISE)
    assert_allclose(rt.mppi.previous_action, [0.0, 0.0])


def test_zero_reset_plan():
    rt = ControllerRuntime(config(reset_plan="zero"))
    assert_allclose(rt.mppi.plan, np.zeros((N, 2)))
    with pytest.raises(ValueError, match="ControllerConfig.reset_plan"):
        config(reset_plan="coast")


def test_the_last_history_action_is_the_rate_limit_start():
    rt = ControllerRuntime(config())
    h = history(250)
    h["actions"][-1] = [3.0, 0.2]  # the car was last given 3 m/s and 0.2 rad
    out = rt.step(**h)
    # within rate_max (0.5 m/s, 0.05 rad) of that action
    assert abs(out.action[0] - 3.0) <= 0.5 + 1e-5 and abs(out.action[1] - 0.2) <= 0.05 + 1e-6


def test_warm_up_leaves_the_runtime_as_fresh():
    rt = ControllerRuntime(config())
    assert rt.warm_up()
    assert_allclose(rt.step(**history(250)).action, ControllerRuntime(config()).step(**history(250)).action)
    assert not ControllerRuntime(config(reference=ReferenceConfig(kind="topic"))).warm_up()


# --- FKD and IKD checkpoints ------------------------------------------------------------------------


def checkpoint(tmp_path, arch, **kw):
    torch.manual_seed(0)
    model = build_model(FKDConfig(arch=arch, history=20, horizon=N, d_model=32, ff=64, **kw))
    return save_checkpoint(tmp_path / f"{arch}.pt", model, metadata={"note": "untrained"})


@pytest.mark.parametrize("arch, context_dim", [("optcar", 32), ("anycar", 32), ("nocontext", None)])
def test_fkd_runtime_runs_and_returns_the_context(tmp_path, arch, context_dim):
    rt = ControllerRuntime(config(model=str(checkpoint(tmp_path, arch)), history=250))
    assert rt.model_name == f"{arch}:{arch}.pt"
    # the history is capped at the checkpoint's M = 20, which is also the default min_history
    assert (rt.history, rt.min_history) == ((20, 20) if context_dim else (250, 1))
    if context_dim:
        out = rt.step(**history(12))
        assert out.level is Level.WARN and out.message == "history 12/20 steps"
    out = rt.step(**history(300))
    assert out.level is Level.OK, out.message
    assert np.all(np.isfinite(out.action)) and out.plan.shape == (N, 13)
    if context_dim is None:
        assert out.context is None
    else:
        assert out.context.shape == (context_dim,) and np.all(np.isfinite(out.context))


def test_bf16_runs_the_fkd_network_under_autocast(tmp_path):
    """bf16: true reaches FKDDynamics (autocast on the runtime's device); the step still drives."""
    rt = ControllerRuntime(config(model=str(checkpoint(tmp_path, "optcar")), bf16=True))
    assert rt.mppi.dynamics.inner.autocast is torch.bfloat16
    out = rt.step(**history(20))
    assert out.level is Level.OK and np.all(np.isfinite(out.action))
    assert ControllerRuntime(config(model=str(checkpoint(tmp_path, "optcar")))).mppi.dynamics.inner.autocast is None
    with pytest.raises(ValueError, match="ControllerConfig.bf16 must be true or false"):
        config(bf16="yes")


def test_ikd_runtime_plans_with_the_dbm_and_commands_within_the_limits(tmp_path):
    rt = ControllerRuntime(config(model=str(checkpoint(tmp_path, "ikd"))))
    assert rt.model_name == "ikd:ikd.pt" and rt.min_history == 20
    out = rt.step(**history(20))
    assert out.level is Level.OK and out.context is None and out.plan.shape == (N, 13)
    assert -2.0 <= out.action[0] <= 8.0 and abs(out.action[1]) <= 0.41 + 1e-6


def test_bad_checkpoints_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        ControllerRuntime(config(model=str(tmp_path / "missing.pt")))
    short = checkpoint(tmp_path, "optcar")
    with pytest.raises(ValueError, match="fewer than mppi.horizon"):
        ControllerRuntime(ControllerConfig(model=str(short), mppi=dataclasses.replace(MPPI_SMALL, horizon=30)))
    with pytest.raises(ValueError, match="min_history"):
        ControllerRuntime(config(model=str(short), min_history=25, history=30))


# --- references -------------------------------------------------------------------------------------


def test_topic_reference_waits_for_points_then_follows_them():
    rt = ControllerRuntime(config(reference=ReferenceConfig(kind="topic")))
    out = rt.step(**history(250))
    assert out.level is Level.WARN and out.message == "no reference yet" and rt.path is None
    # a straight 20 m line up the start heading, starting at the car
    line = np.stack([np.full(41, START.x), np.linspace(0.0, 20.0, 41)], -1)
    rt.set_reference_points(line)
    assert not rt.path.closed
    assert_allclose(rt.path.length, 20.0)
    out = rt.step(**history(250))
    assert out.level is Level.OK and out.action[0] > 0.0 and out.plan[-1, PY] > 0.0


def test_reference_points_close_when_the_ends_meet():
    rt = ControllerRuntime(config(reference=ReferenceConfig(kind="topic")))
    phi = np.linspace(0.0, 2 * math.pi, 60)[:-1]  # a 5 m circle whose ends are 0.53 m apart
    circle = np.stack([5.0 * np.cos(phi), 5.0 * np.sin(phi)], -1)
    rt.set_reference_points(circle)
    assert not rt.path.closed
    rt.set_reference_points(np.concatenate([circle, circle[:1] + [0.0, -0.3]]))  # now 0.3 m apart
    assert rt.path.closed
    with pytest.raises(ValueError, match=r"shape \(n >= 2, 2\)"):
        rt.set_reference_points(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="finite"):
        rt.set_reference_points([[0.0, 0.0], [np.nan, 1.0]])


# --- configuration ----------------------------------------------------------------------------------


def test_config_from_dotted_parameters_and_yaml(tmp_path):
    cfg = ControllerConfig.from_mapping({"mppi.samples": 64, "mppi.noise_sigma": [0.5, 0.1], "cost.v_ref": 3.0,
                                         "reference.kind": "topic", "history": 100})
    assert cfg.mppi.samples == 64 and cfg.mppi.noise_sigma == (0.5, 0.1) and cfg.cost.v_ref == 3.0
    assert cfg.reference.kind == "topic" and cfg.history == 100 and cfg.mppi.horizon == 50
    with pytest.raises(ConfigError, match="field 'mppi'.*unknown field.*sample"):
        ControllerConfig.from_mapping({"mppi.sample": 64})
    with pytest.raises(ConfigError, match="field 'period'"):
        ControllerConfig.from_mapping({"period": "fast"})
    path = tmp_path / "controller.yaml"
    path.write_text("model: dbm\nsysid: plant:wet_grass_slope\nmppi:\n  samples: 16\ncost:\n  v_ref: 4.0\n")
    cfg = load_controller_config(path)
    assert cfg.mppi.samples == 16 and cfg.cost.v_ref == 4.0
    # "plant:<terrain>" is the terrain plant's linearised DBM: wet grass has lower cornering stiffness
    wet = ControllerRuntime(cfg).mppi.dynamics.inner.params
    road = ControllerRuntime(config()).mppi.dynamics.inner.params
    assert wet.cornering_stiffness_front < road.cornering_stiffness_front
    path.write_text("mppi:\n  samples: 1\n")
    with pytest.raises(ConfigError, match=f"{path}.*samples"):
        load_controller_config(path)


def test_min_history_is_bounded_on_the_record_as_the_node_declared_it():
    from optcar_core.config import Bounds, field_bounds

    # mppi_controller's former RANGES = {"min_history": (-1, SIZE_LIMITS["history"])}: -1 is the "none" sentinel
    # (the parameters widen the ROS range to it); the record takes None, or 0 to the largest history
    assert field_bounds(ControllerConfig)["min_history"] == Bounds(0, 5000)


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match="ControllerConfig.period .* must equal mppi.dt"):
        ControllerConfig(period=0.05)
    with pytest.raises(ValueError, match="ControllerConfig.min_history"):
        ControllerConfig(history=10, min_history=11)
    with pytest.raises(ValueError, match=r"^ControllerConfig.min_history must be an integer in \[0, 5000\], got -1$"):
        ControllerConfig(min_history=-1)
    with pytest.raises(ValueError, match=r"^ControllerConfig.min_history must be an integer in \[0, 5000\], got 2.0$"):
        ControllerConfig(min_history=2.0)
    assert ControllerConfig(min_history=None).min_history is None and ControllerConfig(min_history=0).min_history == 0
    with pytest.raises(ValueError, match="ReferenceConfig.kind"):
        ReferenceConfig(kind="circle")
    with pytest.raises(ValueError, match="ControllerConfig.sysid 'nosuchcar'"):
        ControllerRuntime(config(sysid="nosuchcar"))
    with pytest.raises(ValueError, match="ControllerConfig.device"):
        ControllerRuntime(config(device="tpu:0"))


def test_sysid_takes_the_params_file_that_optcar_sysid_writes(tmp_path):
    """``sysid: <params.yaml>`` (what ``optcar sysid --out`` writes with ``dbm.save_params``) is the DBM of
    model "dbm", in place of a preset or the plant's linearisation; a missing or broken file names itself."""
    from optcar_core.dynamics import dbm

    target = dbm.load_params("target")
    identified = dataclasses.replace(target, cornering_stiffness_front=123.0, drive_constant=17.5)
    path = tmp_path / "road.yaml"
    dbm.save_params(identified, path, header="optcar sysid (a test stand-in)")
    rt = ControllerRuntime(config(sysid=str(path)))
    assert rt.mppi.dynamics.inner.params == identified != target
    # the file's model is the one MPPI rolls out: the same step plans another trajectory than the preset's
    plan = rt.step(**history(250)).plan
    assert not np.allclose(plan, ControllerRuntime(config()).step(**history(250)).plan)
    with pytest.raises(ConfigError, match=r"ControllerConfig.sysid .*nosuch\.yaml: cannot read"):
        ControllerRuntime(config(sysid=str(tmp_path / "nosuch.yaml")))
    (tmp_path / "broken.yaml").write_text(path.read_text().replace("mass:", "mas:"))
    with pytest.raises(ConfigError, match=r"broken\.yaml: unknown field\(s\) mas"):
        ControllerRuntime(config(sysid=str(tmp_path / "broken.yaml")))


def test_selection_reaches_mppi():
    assert ControllerRuntime(config()).mppi.config.selection == "weighted"
    best = ControllerRuntime(ControllerConfig(mppi=dataclasses.replace(MPPI_SMALL, selection="best")))
    assert best.mppi.config.selection == "best"
    out = best.step(**history(250), want_rollouts=True)
    assert out.level is Level.OK
    with pytest.raises(ConfigError, match="MPPIConfig.selection must be one of weighted, best"):
        ControllerConfig.from_mapping({"mppi.selection": "median"})


def test_cost_horizon_and_dt_follow_mppi():
    rt = ControllerRuntime(ControllerConfig(mppi=MPPI_SMALL, cost=TrackingCostConfig(horizon=50, v_ref=3.0)))
    assert rt.mppi.cost.config.horizon == N and rt.mppi.cost.config.v_ref == 3.0


# --- with the mock vehicle ----------------------------------------------------------------------------


def test_closed_loop_with_the_mock_vehicle_through_the_pwm_chain():
    rt = ControllerRuntime(config(cost=TrackingCostConfig(v_ref=2.0)))
    car = MockVehicle(MockVehicleConfig())
    pwm = PwmController(ActuationConfig())
    state = car.initial_odometry()[-1].state
    states, actions = [state], [np.zeros(2)]  # history padded with the car at rest
    for _ in range(40):
        out = rt.step(states=np.array(states[-250:]), actions=np.array(actions[-250:]), current_state=state)
        assert out.level is Level.OK, out.message
        car.apply_pulses(*pwm.update(out.action[0], out.action[1], state[VX], 0.02))
        states.append(state)
        actions.append(out.action)
        state = car.advance()[-1].state
    assert rt.stats.count == 40 and rt.errors == 0
    # 0.8 s after the start the car rolls forward up the start heading and stays near the curve
    assert state[VX] > 0.3 and state[PY] > 0.05 and abs(state[PX] - START.x) < 0.2


# --- frames, references from a file, the laid figure-8 ------------------------------------------------


def test_a_reference_path_in_another_frame_is_refused_naming_both_frames():
    from optcar_core.frames import FrameError

    rt = ControllerRuntime(config(reference=ReferenceConfig(kind="topic"), frame_id="world"))
    line = np.stack([np.zeros(5), np.linspace(0.0, 4.0, 5)], -1)
    with pytest.raises(FrameError, match=r"frame 'odom', but the stack's odom frame is 'world'"):
        rt.set_reference_points(line, frame_id="odom")
    assert rt.path is None
    rt.set_reference_points(line, frame_id="world")
    assert rt.path is not None


def test_kind_file_drives_along_the_file_and_a_bad_file_is_named(tmp_path):
    # a straight 20 m line up the start heading from the car, at 3 m/s
    ref = tmp_path / "line.csv"
    ref.write_text("x,y,speed\n" + "".join(f"{START.x},{y},3.0\n" for y in range(0, 21, 2)))
    rt = ControllerRuntime(config(reference=ReferenceConfig(kind="file", file=str(ref))))
    assert not rt.path.closed and rt.path.length == pytest.approx(20.0) and np.all(rt.path.speed == 3.0)
    out = rt.step(**history(250))
    assert out.level is Level.OK and out.action[0] > 0.0 and out.plan[-1, PY] > 0.0
    with pytest.raises(ValueError, match=r"ReferenceConfig.file must be set with kind 'file'"):
        ReferenceConfig(kind="file")
    with pytest.raises(ValueError, match=r"nosuch\.csv: cannot read the reference file"):
        ControllerRuntime(config(reference=ReferenceConfig(kind="file", file=str(tmp_path / "nosuch.csv"))))


def test_every_step_reports_the_reference_speed_it_tracks(tmp_path):
    """ControlOutput.v_ref: the live cost.v_ref for a reference without speeds (driving or neutral, a
    tuned value at once); for a file with speeds, the file's speed at the car's closest point."""
    rt = ControllerRuntime(config(min_history=5))
    assert rt.step(**history(3)).v_ref == 2.0  # neutral (history 3/5): cost.v_ref, TrackingCostConfig's default
    assert rt.step(**history(250)).v_ref == 2.0
    rt.tune({"cost.v_ref": 3.5})
    assert rt.step(**history(250)).v_ref == 3.5  # 3.5 is exact in float32
    # a 20 m line up the start heading at 1 + y / 10 m/s: at y = 10 m (a vertex) the speed is 2.0 m/s
    ref = tmp_path / "ramp.csv"
    ref.write_text("x,y,speed\n" + "".join(f"{START.x},{y},{1 + y / 10}\n" for y in range(0, 21, 2)))
    rt = ControllerRuntime(config(min_history=5, reference=ReferenceConfig(kind="file", file=str(ref))))
    assert rt.step(**history(3)).v_ref is None  # neutral: no point is tracked
    out = rt.step(**history(250, at_rest(START.x, 10.0, START.yaw)))
    assert out.level is Level.OK and out.v_ref == pytest.approx(2.0, abs=1e-5)
    rt.tune({"cost.v_ref": 5.0})  # the file's speeds take its place
    assert rt.step(**history(250, at_rest(START.x, 10.0, START.yaw))).v_ref == pytest.approx(2.0, abs=1e-5)


def test_the_figure8_is_laid_at_its_origin_and_yaw():
    # turned by pi and moved to (20, 10): the start (A, 0) heading +pi/2 becomes (20 - A, 10) heading -pi/2
    rt = ControllerRuntime(config(reference=ReferenceConfig(origin=(20.0, 10.0), yaw=math.pi)))
    start = rt.path.start_pose()
    assert (start.x, start.y) == (pytest.approx(20.0 - 8.3), pytest.approx(10.0))
    assert start.yaw == pytest.approx(-math.pi / 2)
    car = at_rest(start.x, start.y, start.yaw)
    out = rt.step(**history(250, car))
    assert out.level is Level.OK and out.action[0] > 0.0 and out.plan[-1, PY] < 10.0  # heading -y
    with pytest.raises(ValueError, match="ReferenceConfig.origin must be two finite numbers"):
        ReferenceConfig(origin=(0.0, math.inf))


# --- live tuning ------------------------------------------------------------------------------------


def test_a_tuned_v_ref_changes_the_plan_without_rebuilding_the_controller():
    """tune() writes the device tensors of the running MPPI and cost: the same objects plan faster after
    cost.v_ref 2 -> 6, and match a runtime built with v_ref = 6 (same seed and samples); the reset plan
    follows v_ref."""
    rt, fresh = ControllerRuntime(config()), ControllerRuntime(config(cost=TrackingCostConfig(v_ref=6.0)))
    mppi, cost = rt.mppi, rt.mppi.cost
    before = rt.step(**history(250))
    assert rt.tune({"cost.v_ref": 6.0, "mppi.lambda_": 0.1}).cost.v_ref == 6.0
    rt.reset()
    assert rt.mppi is mppi and rt.mppi.cost is cost and cost.config.v_ref == 6.0
    assert_allclose(rt.mppi.plan[:, 0].numpy(), 6.0)  # the cruise reset plan follows v_ref
    after, expected = rt.step(**history(250)), fresh.step(**history(250))
    assert_allclose(after.action, expected.action, rtol=1e-6)
    assert_allclose(after.plan, expected.plan, rtol=1e-5, atol=1e-6)
    assert not np.allclose(after.plan, before.plan)  # the change reached the plan
    # along the plan the speed target is 6 m/s, not 2: the plan ends faster
    assert np.hypot(after.plan[-1, 7], after.plan[-1, 8]) > np.hypot(before.plan[-1, 7], before.plan[-1, 8])


def test_tune_refuses_what_is_not_live_and_bad_values_without_changing_anything():
    rt = ControllerRuntime(config())
    with pytest.raises(ValueError, match=r"mppi.samples: cannot change at run time \(live: cost.v_ref"):
        rt.tune({"mppi.samples": 64})
    with pytest.raises(ValueError, match=r"TrackingCostConfig.gamma must be a number in \[1e-06, 1\], got 1.5"):
        rt.tune({"cost.v_ref": 3.0, "cost.gamma": 1.5})
    with pytest.raises(ValueError, match=r"MPPIConfig.lambda_ must be a number in \[1e-09, 1e\+09\], got 0.0"):
        rt.tune({"cost.v_ref": 3.0, "mppi.lambda_": 0.0})
    assert rt.config.cost.v_ref == 2.0 and rt.mppi.cost.config.v_ref == 2.0 and rt.mppi.config.lambda_ == 0.1
    assert rt.mppi.cost._v_ref.item() == 2.0
