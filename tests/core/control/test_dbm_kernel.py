"""The fused Triton DBM rollout (control/dbm_kernel.py) against DBMDynamics' torch path.

Without a GPU the kernel runs under Triton's CPU interpreter (TRITON_INTERPRET=1, which Triton reads at
import, hence the subprocess); on CUDA it runs compiled, and inside MPPI's captured graph.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from numpy.testing import assert_allclose

from optcar_core.control import dbm_kernel
from optcar_core.control.cost import TrackingCost, TrackingCostConfig
from optcar_core.control.mppi import MPPI, MPPIConfig
from optcar_core.control.rollout_models import DBMDynamics, History
from optcar_core.dynamics import dbm
from optcar_core.reference import ReferencePath
from optcar_core.state import from_planar

PARAMS = dbm.load_params()

# Forward: samples past every clamp (wheel speed [-2, 8] m/s, steer 0.41 rad), 30 steps. Reverse: backing
# (v_long < 0 takes the sign and |v_long| branches, and atan2 into its x < 0 octants), compared over 6
# steps: backing slowly, this DBM's tyre forces are stiff at dt = 0.02 s and its lateral velocity flips
# sign every step, multiplying any rounding by ~1.6 a step (torch's float32 path is 1 m off its float64
# path after 23 steps), so only the first steps say anything about the kernel.
INTERPRETED = r"""
import json, sys, torch
from optcar_core.control import dbm_kernel
from optcar_core.control.rollout_models import DBMDynamics
from optcar_core.dynamics import dbm
params = dbm.load_params()
g = torch.Generator().manual_seed(3)
k, n = 24, 30
drive = torch.stack([-4.0 + 14.0 * torch.rand(k, n, generator=g), 1.2 * (torch.rand(k, n, generator=g) - 0.5)], -1)
back = torch.stack([-2.0 + 1.5 * torch.rand(k, n, generator=g), 0.2 * (torch.rand(k, n, generator=g) - 0.5)], -1)
errors = {}
for name, x0, actions, steps in (("forward", [1.0, -2.0, 0.7, 3.0, 0.2, 0.5, 3.4], drive, 30),
                                 ("reverse", [0.0, 0.0, -2.9, -1.5, 0.05, -0.1, -1.5], back, 6)):
    x0 = torch.tensor(x0)
    for delay in (0, 3):
        pending = torch.tensor([[5.0, 0.3], [-3.0, -0.6], [2.0, 0.0]])[:delay] if delay else None
        exact = DBMDynamics(params, kernel=False, delay_steps=delay, dtype=torch.float64)._states(
            x0.double(), actions.double(), None if pending is None else pending.double())
        torch32 = DBMDynamics(params, kernel=False, delay_steps=delay)._states(x0, actions, pending)
        fused = dbm_kernel.rollout(dbm.to_state13(x0), x0[6], actions, pending, params, 0.02)
        errors[f"{name}/D={delay}"] = [float((fused.double() - exact)[:, :steps].abs().max()),
                                       float((torch32.double() - exact)[:, :steps].abs().max())]
# no wheel-speed estimate: v_w = v_long (dbm.from_state13's default)
x0 = torch.tensor([1.0, -2.0, 0.7, 3.0, 0.2, 0.5, 3.0])
exact = DBMDynamics(params, kernel=False, dtype=torch.float64)._states(x0.double(), drive.double(), None)
fused = dbm_kernel.rollout(dbm.to_state13(x0), None, drive, None, params, 0.02)
errors["no v_w"] = [float((fused.double() - exact).abs().max()),
                    float((DBMDynamics(params, kernel=False)._states(x0, drive, None).double() - exact).abs().max())]
# the glue: DBMDynamics(kernel=True) from a 13-D state, a history's wheel-speed estimate and pending actions
from optcar_core.control.rollout_models import History
state = dbm.to_state13(torch.tensor([1.0, -2.0, 0.7, 3.0, 0.2, 0.5, 0.0]))
history = History(state.expand(12, -1).clone(), torch.tensor([[4.0, 0.1]]).expand(12, -1).clone())
fused, plain = DBMDynamics(params, kernel=True, delay_steps=2), DBMDynamics(params, kernel=False, delay_steps=2)
errors["DBMDynamics"] = [float((fused.rollout(state, drive, fused.prepare(history, state))
                                - plain.rollout(state, drive, plain.prepare(history, state))).abs().max()), 1.0]
# the wheel-speed estimate over histories of one chunk, a full one and two chunks (256 steps each)
from optcar_core.state import from_planar
for m in (1, 250, 300):
    states = from_planar(*(torch.randn(m, generator=g) for _ in range(6)))
    commands = torch.stack([-4.0 + 14.0 * torch.rand(m, generator=g), torch.randn(m, generator=g)], -1)
    exact = DBMDynamics(params, kernel=False, dtype=torch.float64).wheel_speed(
        History(states.double(), commands.double()))
    got = DBMDynamics(params, kernel=True).wheel_speed(History(states, commands))
    torch32 = DBMDynamics(params, kernel=False).wheel_speed(History(states, commands))
    errors[f"wheel speed M={m}"] = [abs(float(got) - float(exact)), abs(float(torch32) - float(exact))]
print(json.dumps({"interpreted": dbm_kernel.INTERPRETED,
                  "default_kernel_on_cpu": DBMDynamics(params).kernel, "errors": errors}))
"""


@pytest.mark.slow
def test_kernel_matches_the_torch_rollout_under_the_interpreter():
    pytest.importorskip("triton")
    core = Path(dbm_kernel.__file__).resolve().parents[2]
    env = dict(os.environ, TRITON_INTERPRET="1",
               PYTHONPATH=os.pathsep.join([str(core), os.environ.get("PYTHONPATH", "")]))
    done = subprocess.run([sys.executable, "-c", INTERPRETED], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["interpreted"] and report["default_kernel_on_cpu"] is False
    assert len(report["errors"]) == 9
    for case, (fused, torch32) in report["errors"].items():
        # Both run in float32 (the kernel in another order, with a polynomial atan good to 9e-8 rad):
        # against the float64 rollout the kernel is as close as torch's own float32 path, a few ulps of
        # states of magnitude up to ~10 after 30 steps.
        # ("DBMDynamics" compares the two float32 paths directly: its second number is a placeholder.)
        assert fused <= 3.0 * torch32 + 1e-6 and fused < 1e-5, (case, fused, torch32)


def test_kernel_is_off_on_the_cpu_and_true_requires_it():
    assert DBMDynamics(PARAMS).kernel is False  # the CPU keeps the torch (numpy) path
    if not dbm_kernel.INTERPRETED:
        with pytest.raises(ValueError, match="kernel=True needs Triton"):
            DBMDynamics(PARAMS, kernel=True)
    assert not dbm_kernel.supports(PARAMS, torch.device("cuda"), torch.float64)
    batched = PARAMS.replace(mass=torch.tensor([20.0, 21.0]))  # per-vehicle arrays stay on the torch path
    assert not dbm_kernel.supports(batched, torch.device("cuda"), torch.float32)


needs_kernel = pytest.mark.skipif(not (torch.cuda.is_available() and dbm_kernel.available()),
                                  reason="needs CUDA and Triton")


@needs_kernel
def test_kernel_matches_the_torch_rollout_on_cuda():
    fused = DBMDynamics(PARAMS, device="cuda", delay_steps=4)
    plain = DBMDynamics(PARAMS, device="cuda", delay_steps=4, kernel=False)
    assert fused.kernel and not plain.kernel
    g = torch.Generator().manual_seed(0)
    actions = torch.stack([-3.0 + 12.0 * torch.rand(600, 50, generator=g), torch.rand(600, 50, generator=g) - 0.5], -1)
    state = from_planar(*(torch.tensor(v) for v in (1.0, -2.0, 0.7, 3.0, 0.2, 0.5))).cuda()
    history = History(state.expand(20, -1).clone(), torch.tensor([[3.0, 0.1]]).expand(20, -1).clone().cuda())
    a = plain.rollout(state, actions.cuda(), plain.prepare(history, state))
    b = fused.rollout(state, actions.cuda(), fused.prepare(history, state))
    assert_allclose(b.cpu().numpy(), a.cpu().numpy(), atol=2e-5, rtol=2e-6)


@needs_kernel
def test_graph_captured_mppi_with_the_kernel_acts_like_the_torch_path():
    """Same seed, same samples: the captured step with the fused rollout picks the torch path's action."""
    path = ReferencePath.figure8(amplitude=8.3)
    start = path.start_pose()
    state = from_planar(*(torch.tensor(v, dtype=torch.float32)
                          for v in (start.x, start.y, start.yaw, 3.0, 0.0, 0.0))).cuda()
    actions = []
    for kernel, graph in ((False, False), (True, True)):
        cost = TrackingCost(path, TrackingCostConfig(v_ref=4.0), device="cuda")
        mppi = MPPI(MPPIConfig(cuda_graph=graph), DBMDynamics(PARAMS, device="cuda", kernel=kernel), cost,
                    device="cuda")
        actions.append(torch.stack([mppi.step(state).action.clone() for _ in range(5)]).cpu().numpy())
    assert_allclose(actions[1], actions[0], atol=1e-4)
