"""The one controller builder: the runtime, the closed loop and the bench get the same controller from it,
and what the runtime does (IKD clipping, reset plan, the DBM parameters source) holds in all of them."""

import dataclasses

import numpy as np
import pytest
import torch
from numpy.testing import assert_array_equal

from optcar_core.config import ConfigError
from optcar_core.control.cost import TrackingCostConfig
from optcar_core.control.mppi import MPPIConfig
from optcar_core.control.rollout_models import History, IKDCommand
from optcar_core.dynamics import dbm, plant
from optcar_core.eval import closed_loop
from optcar_core.models.checkpoint import save_checkpoint
from optcar_core.models.fkd import FKDConfig, build_model
from optcar_core.reference import ReferencePath
from optcar_core.stack import builder, controller as runtime_module
from optcar_core.stack.builder import ControllerSpec, build_controller, dbm_params, dbm_source
from optcar_core.stack.controller import ControllerConfig, ControllerRuntime, ReferenceConfig

K, N, M = 16, 10, 10
SMALL = dataclasses.replace(MPPIConfig(), samples=K, horizon=N)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("builder")
    out = {}
    for arch in ("optcar", "ikd"):
        torch.manual_seed(0)
        model = build_model(FKDConfig(arch=arch, history=M, horizon=N, d_model=32, ff=64))
        out[arch] = save_checkpoint(root / f"{arch}.pt", model, metadata={"note": "untrained"})
    return out


def spy(monkeypatch, module):
    """The (controller, spec) of every build_controller call made through ``module``'s name for it."""
    built = []
    build = builder.build_controller

    def recording(spec, path=None, **kwargs):
        made = build(spec, path, **kwargs)
        built.append(made)
        return made

    monkeypatch.setattr(module, "build_controller", recording)
    return built


def fingerprint(c):
    """What makes two controllers the same: the spec (its arch check and history cap apart), the
    settings MPPI and the cost got, the DBM, the model, the history used and the path."""
    return (dataclasses.replace(c.spec, arch=None, history=c.history), c.mppi.config, c.cost_config, c.dbm,
            c.model_name, c.history, c.path.xy.tobytes())


def rest_at_start(c):
    start = c.path.start_pose()
    s = dbm.to_state13(np.array([start.x, start.y, start.yaw, 0.0, 0.0, 0.0, 0.0]))
    return torch.as_tensor(s, dtype=torch.float32)


@pytest.mark.parametrize("model", ["dbm", "optcar"])
def test_runtime_closed_loop_and_bench_build_the_same_controller(monkeypatch, checkpoints, model):
    """The same inputs (K x N, v_ref 4 m/s, the road figure-8, the target DBM with no delay, or one FKD
    checkpoint) through the node's config, the closed loop's and the bench's arguments: one controller,
    so the same first command for the same seed, state and history."""
    from optcar_core import bench

    ckpt = None if model == "dbm" else str(checkpoints[model])
    history = 250 if model == "dbm" else M
    rt = ControllerRuntime(ControllerConfig(model=ckpt or "dbm", sysid="target", history=history, mppi=SMALL,
                                            cost=TrackingCostConfig(v_ref=4.0),
                                            reference=ReferenceConfig(amplitude=8.3)))
    cfg = closed_loop.ClosedLoopConfig(controller="dbm" if model == "dbm" else "fkd", plant="dbm", terrain="road",
                                       speed=4.0, delay_steps=0, history=history, mppi=SMALL)
    loop, _, _ = closed_loop.controller_for(cfg, model=ckpt)
    timed = spy(monkeypatch, builder)  # bench imports the builder when it runs
    result = bench.bench_mppi(model=model, checkpoint=ckpt, device="cpu", samples=K, horizon=N, steps=3, warmup=0)
    assert result["samples"] == K and len(timed) == 1
    bench_controller = timed[0]

    controllers = [rt.controller, loop, bench_controller]
    assert fingerprint(rt.controller) == fingerprint(loop) == fingerprint(bench_controller)
    state = rest_at_start(loop)
    past = History(state.expand(loop.history, -1).clone(), torch.zeros(loop.history, 2))
    commands, plans = [], []
    for c in controllers:
        c.reset()  # the bench's has been stepped: back to the seed and the reset plan
        command, result = c.step(state, past, previous_action=past.actions[-1])
        commands.append(command.numpy())
        plans.append(result.plan.numpy())
    assert_array_equal(commands[0], commands[1])
    assert_array_equal(commands[0], commands[2])
    assert_array_equal(plans[0], plans[2])
    # and end to end: the runtime's first step is the closed loop's first command
    run = closed_loop.run_closed_loop(dataclasses.replace(cfg, seconds=0.02), model=ckpt)
    out = ControllerRuntime(rt.config).step(states=np.tile(run.states[0], (history, 1)), actions=np.zeros((history, 2)),
                                            current_state=run.states[0])
    assert_array_equal(out.action, run.actions[0])


def test_each_caller_goes_through_the_builder(monkeypatch):
    runtime_built = spy(monkeypatch, runtime_module)
    loop_built = spy(monkeypatch, closed_loop)
    ControllerRuntime(ControllerConfig(mppi=SMALL))
    closed_loop.run_closed_loop(closed_loop.ClosedLoopConfig(plant="dbm", seconds=0.04, history=M, mppi=SMALL))
    assert len(runtime_built) == 1 and len(loop_built) == 1


def test_the_ikd_command_is_clipped_in_the_closed_loop_as_in_the_runtime(monkeypatch, checkpoints):
    """An IKD model that asks for more than the action box: both the closed loop and the runtime apply
    the box's corner, [8 m/s, -0.41 rad]."""
    def wild(self, history, state, planned_states):
        return torch.tensor([[20.0, -1.0]]).expand(planned_states.shape[0], -1)

    monkeypatch.setattr(IKDCommand, "__call__", wild)
    cfg = closed_loop.ClosedLoopConfig(controller="ikd", plant="plant", speed=2.0, seconds=0.1, history=M, mppi=SMALL)
    run = closed_loop.run_closed_loop(cfg, model=checkpoints["ikd"])
    assert_array_equal(run.actions, np.tile([8.0, -0.41], (5, 1)).astype(np.float32))
    rt = ControllerRuntime(ControllerConfig(model=str(checkpoints["ikd"]), history=M, mppi=SMALL))
    out = rt.step(states=np.tile(run.states[0], (M, 1)), actions=np.zeros((M, 2)), current_state=run.states[0])
    assert_array_equal(out.action, run.actions[0])


def test_the_closed_loop_starts_from_the_runtimes_cruise_plan():
    c, _, _ = closed_loop.controller_for(closed_loop.ClosedLoopConfig(plant="dbm", speed=3.0, history=M, mppi=SMALL))
    assert_array_equal(c.mppi.plan.numpy(), np.tile([3.0, 0.0], (N, 1)))
    assert_array_equal(c.mppi.previous_action.numpy(), [0.0, 0.0])


# --- the DBM parameters source ---------------------------------------------------------------------------


def test_sysid_names_a_preset_a_file_or_the_plants_linearisation(tmp_path):
    assert [dbm_source(s) for s in ("target", "plant:road", "params.yaml", "out/params")] == [
        "preset", "plant linearisation (oracle)", "file", "file"]
    assert dbm_params("target") == dbm.load_params("target")
    assert dbm_params("plant:wet_grass_slope") == plant.TerrainPlant(terrain="wet_grass_slope").dbm_params()
    identified = dataclasses.replace(dbm.load_params("target"), drive_constant=17.5)
    dbm.save_params(identified, tmp_path / "params.yaml", header="optcar sysid (a test stand-in)")
    assert dbm_params(str(tmp_path / "params.yaml")) == identified
    with pytest.raises(ConfigError, match=r"^sysid 'nosuchcar': unknown vehicle preset"):
        dbm_params("nosuchcar")
    with pytest.raises(ConfigError, match=r"^my field 'plant:nosuch': .*nosuch"):
        dbm_params("plant:nosuch", label="my field")


def test_the_rollouts_take_the_delay_that_sysid_identified(tmp_path):
    # A sysid file that names a 3-step delay: ControllerSpec.delay_steps None takes it, a number wins over
    # it, and a preset (or a file without one) gives 0. The closed loop with --dbm-params takes it instead
    # of the plant's own 4 steps (transport 2 + servo lag 2), which is an oracle.
    dbm.save_params(dbm.load_params("target"), tmp_path / "road.yaml", delay_steps=3)
    dbm.save_params(dbm.load_params("target"), tmp_path / "old.yaml")
    road, old = str(tmp_path / "road.yaml"), str(tmp_path / "old.yaml")
    assert builder.identified_delay(road) == 3 and builder.identified_delay(old) is None
    assert builder.identified_delay("target") is None and builder.identified_delay("plant:road") is None

    def delay(**spec):
        return build_controller(ControllerSpec(mppi=SMALL, **spec)).dynamics.delay_steps

    assert delay(sysid=road, delay_steps=None) == 3
    assert delay(sysid=road, delay_steps=1) == 1
    assert delay(sysid=old, delay_steps=None) == delay(delay_steps=None) == 0
    assert ControllerConfig(sysid=road, delay_steps=None, mppi=SMALL).spec().delay_steps is None
    dbm.save_params(dbm.load_params("target"), tmp_path / "long.yaml", delay_steps=N)
    with pytest.raises(ConfigError, match=r"long\.yaml.*identified command delay \(10 steps\).*horizon"):
        build_controller(ControllerSpec(sysid=str(tmp_path / "long.yaml"), delay_steps=None, mppi=SMALL))

    cfg = closed_loop.ClosedLoopConfig(plant="plant", speed=2.0, seconds=0.04, history=M, mppi=SMALL)

    def loop_delay(**changes):
        return closed_loop.controller_for(dataclasses.replace(cfg, **changes))[0].dynamics.delay_steps

    assert (loop_delay(), loop_delay(dbm_params=road), loop_delay(dbm_params=old)) == (4, 3, 4)
    assert loop_delay(dbm_params=road, delay_steps=2) == 2
    assert closed_loop.run_closed_loop(dataclasses.replace(cfg, dbm_params=road)).delay_steps == 3


def test_errors_name_the_callers_field():
    with pytest.raises(ConfigError, match=r"^--dbm-params 'nosuchcar'"):
        build_controller(ControllerSpec(sysid="nosuchcar", mppi=SMALL), names={"sysid": "--dbm-params"})
    with pytest.raises(ValueError, match=r"^ControllerSpec.device 'tpu:0'"):
        build_controller(ControllerSpec(device="tpu:0", mppi=SMALL))
    with pytest.raises(ValueError, match="ControllerSpec.delay_steps"):
        ControllerSpec(delay_steps=N, mppi=SMALL)
    with pytest.raises(ValueError, match="ControllerSpec.arch"):
        ControllerSpec(arch="gpt")


def test_a_checkpoint_of_the_wrong_kind_is_refused(checkpoints):
    with pytest.raises(ValueError, match="an IKD checkpoint, where a forward model"):
        build_controller(ControllerSpec(model=str(checkpoints["ikd"]), arch="fkd", mppi=SMALL))
    with pytest.raises(ValueError, match="arch"):
        build_controller(ControllerSpec(model=str(checkpoints["optcar"]), arch="ikd", mppi=SMALL))
    with pytest.raises(ValueError, match="fewer than mppi.horizon"):
        build_controller(ControllerSpec(model=str(checkpoints["optcar"]),
                                        mppi=dataclasses.replace(SMALL, horizon=N + 1)))


def test_without_a_path_the_controller_waits_for_one():
    c = build_controller(ControllerSpec(mppi=SMALL))
    assert c.path is None and not c.warm_up()
    path = ReferencePath.figure8(amplitude=8.3)
    c.set_path(path)
    assert c.path is path and c.warm_up()
    assert c.mppi.cost.config.horizon == N


def test_the_default_model_is_the_shipped_ft_rs_when_there_is_one(monkeypatch, checkpoints, tmp_path):
    import shutil

    from optcar_core.models import shipped

    monkeypatch.setattr(shipped, "SHIPPED_DIR", tmp_path)
    spec = ControllerSpec(model="default", mppi=SMALL, history=M, device="cpu")
    assert build_controller(spec).model_name == "dbm"  # nothing shipped: DBM-MPPI
    shutil.copyfile(checkpoints["optcar"], tmp_path / "optcar-ft-rs.pt")
    assert build_controller(spec).model_name == "dbm"  # a file without its model card is not shipped
    (tmp_path / "optcar-ft-rs.md").write_text("# Model card: optcar-ft-rs\n")
    c = build_controller(spec)
    assert c.model_name == "optcar:optcar-ft-rs" and c.network is not None
