"""The simulated car behind the mock_vehicle node: pulses in, odometry samples out, in simulated time.

Names used below:

- ``dt``: the control step (s); ``f``: the odometry rate (Hz), ``h = 1 / f`` the odometry period;
  ``r = dt f`` odometry samples per control step (an integer >= 1).
- Odometry sample ``k`` has stamp ``k h`` and holds the state at that time. With latency ``l = L h``
  (``L`` an integer >= 0) it is delivered at ``(k + L) h``.
- Control step ``n`` runs from ``t = n dt`` to ``t + dt``; ``advance`` returns the samples delivered in
  ``(t, t + dt]``, i.e. those with ``n r < k + L <= (n + 1) r``.

The physics runs at the odometry rate: the plant's period is ``h`` and one ``advance`` takes ``r`` plant
steps with the command held. For the terrain plant the transport delay is given in plant periods, so it
becomes ``delay_steps r`` (the same delay in seconds) and the RK4 sub-steps per period become
``ceil(substeps / r)`` (at least as fine as at 50 Hz). With the defaults (2 sub-steps of 10 ms at 50 Hz)
100 Hz odometry integrates with exactly the same 10 ms steps, so the states on the control grid do not
depend on the odometry rate; 200 Hz integrates with 5 ms steps. The DBM takes one RK4 step of ``h``.

The car starts at rest at the figure-8 start pose (``theta = 0``, heading ``+pi/2``, moved by
``origin`` and turned by ``yaw`` like the controller's reference), as ``eval.closed_loop`` does;
the default amplitude is 8.3 m on the road, 15 m elsewhere. Pulses are inverted with
``control.pwm.plant_command`` into the wheel-speed set-point and steering angle that the plant is
driven with. The lockstep protocol (when to call ``advance``) is the node's.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any, Mapping, NamedTuple

import numpy as np

from ..config import bounded, check_bounds, load_record, record_from_mapping
from ..control.pwm import ActuationConfig, Pulses, plant_command
from ..defaults import DT
from ..dynamics import dbm, plant
from ..dynamics.terrain import load_terrain
from ..reference import Pose2D, ReferencePath, figure8_amplitude

__all__ = ["MockVehicleConfig", "OdomOut", "MockVehicle", "load_mock_vehicle_config"]

PLANTS = ("plant", "dbm")
_GRID_TOL = 1e-6  # how far dt * f and latency * f may be from an integer


@dataclass(frozen=True)
class MockVehicleConfig:
    """Settings of the mock vehicle; every field is a YAML key (``load_mock_vehicle_config``)."""

    plant: str = "plant"          # "plant" (terrain plant) or "dbm"
    terrain: str = "road"         # preset name or YAML path (terrains include the cart)
    vehicle: str = "target"       # DBM parameters (preset name or YAML path) for plant "dbm"
    dt: float = bounded(DT, 0.001, 1.0)  # control step, s
    odom_rate_hz: float = bounded(50.0, 1.0, 1000.0)  # odometry samples per second; dt * odom_rate_hz: an integer
    latency: float = bounded(0.0, 0.0, 1.0)  # s, odometry delivered this late; a multiple of 1 / odom_rate_hz
    noise: bool = False           # corrupt the odometry with white noise of noise_std (plant.OdometryNoise)
    # position m, orientation rad, linear m/s, angular rad/s
    noise_std: tuple[float, float, float, float] = (0.01, 0.005, 0.05, 0.02)
    seed: int = bounded(0, 0, 2**31 - 1)  # of the odometry noise
    # figure-8 A for the start pose, bounded as the controller's reference.amplitude; None: 8.3 on road, 15 elsewhere
    amplitude: float | None = bounded(None, 0.1, 1000.0)
    origin: tuple[float, float] = (0.0, 0.0)  # m: the figure-8's centre, as the controller's reference.origin
    yaw: float = bounded(0.0, -2.0 * math.pi, 2.0 * math.pi)  # rad: the figure-8's turn, as reference.yaw
    actuation: ActuationConfig = field(default_factory=ActuationConfig)  # the maps the pulses are inverted with

    def __post_init__(self) -> None:
        def fail(name: str, why: str) -> None:
            raise ValueError(f"MockVehicleConfig.{name} {why}, got {getattr(self, name)!r}")

        check_bounds(self)
        if self.plant not in PLANTS:
            fail("plant", f"must be one of {', '.join(PLANTS)}")
        for name in ("terrain", "vehicle"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                fail(name, "must be a preset name or a YAML path")
        ratio = self.dt * self.odom_rate_hz
        if round(ratio) < 1 or abs(ratio - round(ratio)) > _GRID_TOL:
            raise ValueError(f"MockVehicleConfig.odom_rate_hz ({self.odom_rate_hz!r}) must give a whole number "
                             f"(>= 1) of samples per control step dt = {self.dt!r} s, got {ratio:g}")
        lag = self.latency * self.odom_rate_hz
        if abs(lag - round(lag)) > _GRID_TOL:
            fail("latency", f"must be a multiple of 1 / odom_rate_hz = {1.0 / self.odom_rate_hz:g} s")
        if len(self.noise_std) != 4 or not all(math.isfinite(v) and v >= 0.0 for v in self.noise_std):
            fail("noise_std", "must hold 4 finite standard deviations >= 0 (position, orientation, linear, angular)")
        if len(self.origin) != 2 or not all(math.isfinite(v) for v in self.origin):
            fail("origin", "must be finite: the figure-8's centre [x, y] (m)")

    @property
    def samples_per_step(self) -> int:
        """``r``: odometry samples per control step."""
        return int(round(self.dt * self.odom_rate_hz))

    @property
    def latency_samples(self) -> int:
        """``L``: the latency in odometry periods."""
        return int(round(self.latency * self.odom_rate_hz))


def load_mock_vehicle_config(source: str | FilePath | Mapping[str, Any]) -> MockVehicleConfig:
    """A ``MockVehicleConfig`` from a YAML file or a mapping (e.g. node parameters); errors name the field."""
    if isinstance(source, Mapping):
        return record_from_mapping(MockVehicleConfig, source, source="mock vehicle config")
    return load_record(MockVehicleConfig, source)


class OdomOut(NamedTuple):
    """One odometry sample: what /odom carries."""

    stamp: float        # s, sim time of the state (not of its delivery)
    state: np.ndarray   # (13,) noisy if the config says so


class MockVehicle:
    """A car on a terrain (or the DBM) driven by pulse widths, stepping one control period per ``advance``."""

    def __init__(self, config: MockVehicleConfig = MockVehicleConfig()) -> None:
        if not isinstance(config, MockVehicleConfig):
            raise ValueError(f"MockVehicle: config must be a MockVehicleConfig, got {type(config).__name__}")
        self.config = c = config
        self._r = c.samples_per_step
        self._lag = c.latency_samples
        self._rate = float(c.odom_rate_hz)
        h = 1.0 / self._rate
        terrain = load_terrain(c.terrain)
        self.amplitude = c.amplitude if c.amplitude is not None else figure8_amplitude(terrain.name)
        # Where the controller lays its reference (reference.origin, reference.yaw), so that the car
        # starts on it rather than on the unmoved figure-8.
        figure8 = ReferencePath.figure8(amplitude=self.amplitude)
        self.start_pose: Pose2D = figure8.transformed(c.origin, c.yaw).start_pose()
        p = self.start_pose
        if c.plant == "dbm":
            params = dbm.load_params(c.vehicle)
            self._step = lambda x, u: dbm.step(x, u, params, h)
            self._observe = dbm.to_state13
            self._x = np.array([p.x, p.y, p.yaw, 0.0, 0.0, 0.0, 0.0])
        else:
            base = plant.PlantParams()
            vehicle = base.replace(delay_steps=base.delay_steps * self._r, substeps=-(-base.substeps // self._r))
            world = plant.TerrainPlant(vehicle, terrain, dt=h)
            self._step = world.step
            self._observe = world.to_state13
            self._x = world.initial_state(px=p.x, py=p.y, yaw=p.yaw)
        self._noise = plant.OdometryNoise(*c.noise_std) if c.noise else None
        self._rng = np.random.default_rng(c.seed)
        self._pulses = Pulses(c.actuation.esc.pulses.neutral_us, c.actuation.servo.pulses.neutral_us)
        self._command = np.array(plant_command(self._pulses, c.actuation), dtype=float)
        self._sample = 0  # index k of the current state's odometry sample
        self._pending: collections.deque[tuple[int, OdomOut]] = collections.deque()
        first = self._measure(0)
        self._initial = [first] if self._lag == 0 else []
        if self._lag:
            self._pending.append((0, first))
        self.trajectory: list[tuple[float, np.ndarray]] = [(0.0, self.true_state)]

    # --- state -------------------------------------------------------------------------------------

    @property
    def time(self) -> float:
        """Sim time (s) of the current state: ``n dt`` after ``n`` advances."""
        return self._sample / self._rate

    @property
    def true_state(self) -> np.ndarray:
        """The ground-truth 13-D state now (planar, as the plant and the DBM export it)."""
        return np.array(self._observe(self._x), dtype=float)

    @property
    def pulses(self) -> Pulses:
        """The pulse widths held now."""
        return self._pulses

    @property
    def command(self) -> np.ndarray:
        """``[d_w, steer]`` the plant is driven with (the inverted pulses)."""
        return self._command.copy()

    # --- I/O -----------------------------------------------------------------------------------------

    def apply_pulses(self, esc_us: float, servo_us: float) -> None:
        """Hold these pulse widths (us) until the next call; out-of-range or non-finite ones are clamped
        to the calibrated range or neutral, as the pulse maps do."""
        self._pulses = Pulses(float(esc_us), float(servo_us))
        self._command = np.array(plant_command(self._pulses, self.config.actuation), dtype=float)

    def initial_odometry(self) -> list[OdomOut]:
        """The samples to publish at t = 0, before the first ``advance``: the t = 0 sample without latency,
        none with latency (it is delivered by a later ``advance``)."""
        return [OdomOut(o.stamp, o.state.copy()) for o in self._initial]

    def advance(self) -> list[OdomOut]:
        """One control step: ``r`` plant steps under the held command; returns the samples delivered
        in ``(t, t + dt]``, oldest first, and moves ``time`` on by ``dt``."""
        for _ in range(self._r):
            self._x = self._step(self._x, self._command)
            self._sample += 1
            if not np.all(np.isfinite(self._x)):
                raise FloatingPointError(f"MockVehicle: the {self.config.plant} state became non-finite at "
                                         f"t = {self.time:.3f} s (command {self._command.tolist()})")
            self._pending.append((self._sample, self._measure(self._sample)))
        self.trajectory.append((self.time, self.true_state))
        out = []
        while self._pending and self._pending[0][0] + self._lag <= self._sample:
            out.append(self._pending.popleft()[1])
        return out

    def _measure(self, k: int) -> OdomOut:
        state = self.true_state
        if self._noise is not None:
            state = np.asarray(plant.corrupt_odometry(state, self._noise, generator=self._rng), dtype=float)
        return OdomOut(k / self._rate, state)
