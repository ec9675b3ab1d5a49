r"""``optcar sysid``: per-terrain system identification of the DBM (paper section 4.3, Eq. (sysid), appendix C).

    optcar sysid --data BAG|DIR [BAG|DIR ...] --vehicle vehicle.yaml --out params.yaml
                 [--loss linear|soft_l1|huber|cauchy] [--f-scale X] [--max-nfev N] [--plot PNG]
                 [--config sysid.yaml] [--terrain NAME] [--no-progress] [--json]

Names: a *segment* is a run of consecutive ``dt`` grid states ``s_0 .. s_{L-1}`` (13-D, ``state.py``) with
the held commands ``a_k = [d_w, steer]`` applied from ``s_k`` to ``s_{k+1}`` (``a_{L-1}`` is never
applied); a *transition* is ``(s_k, a_k, s_{k+1})``. ``psi`` are the six ``IDENTIFIED_PARAMS``
(``T_w, C_a, C_tf, C_tr, C_r, C_d``); every other field of ``DBMParams`` (mass, inertia, lengths,
limits) is taken from the vehicle YAML, whose identified fields are also the prior and initial guess.

The fit (Eq. (sysid)) minimises ``sum_j rho(|r_j(psi)|^2)`` over the fit transitions ``j = (k -> k+1)``
with ``scipy.optimize.least_squares`` (trust-region reflective, box bounds), where

- ``x_k = [p_x, p_y, yaw, v_long, v_lat, r, v_w[k]]`` is the DBM state of ``s_k`` (``to_planar``) and
  ``F_psi = dbm.step`` (one RK4 step of ``dt``, the command held);
- the wheel-edge speed ``v_w`` is not observed. Its ODE ``dv_w/dt = (d~ - v_w) / T_w`` does not depend
  on the rest of the state, so one RK4 step with ``d~ = clip(d_w, v_w_min, v_w_max)`` held gives exactly
  ``v_w[k+1] = a v_w[k] + (1 - a) d~[k]`` with ``h = dt / T_w`` and
  ``a = 1 - h + h^2/2 - h^3/6 + h^4/24``: a first-order filter of the commands (``wheel_speeds``,
  ``scipy.signal.lfilter`` over all segments at once), started at ``v_w[0] = v_long[0]`` (rolling
  without slip). The start value is a guess, so the first ``burn_in_s`` of every segment (default
  1 s, four prior time constants) gives no fit transition; ``v_w`` is recomputed for every ``psi``;
- ``r_j = w * (F_psi(x_k, a_k) - x_{k+1}) / sigma`` per ``RESIDUAL_FIELDS``: the position change
  in the body frame of ``s_k`` (``p_long, p_lat``), the yaw, ``v_long``, ``v_lat`` and ``r``.
  ``sigma`` is a robust scale of that dimension's *measured one-step change* over the fit
  transitions, ``1.4826 median |x_{k+1} - x_k|`` (the standard deviation a zero-mean Gaussian
  change of that median magnitude would have). Dividing by it makes the residuals unit-free, so
  that m/s and rad/s weigh alike, and reads as "error relative to how much this dimension moves in
  one step". A noise level would be the statistically natural scale, but it cannot be estimated
  reliably from one recording: simulated odometry has none (a zero scale) and filtered odometry
  has strongly correlated noise, which second-difference estimators misjudge. ``w`` are the
  ``ResidualWeights``: by default the pose terms have weight 0. Over one step the pose changes by
  the measured velocity times ``dt`` plus an ``O(dt^2)`` term that depends on ``psi``, so a pose
  residual mostly measures how consistent the recorded pose and velocity are, not ``psi``;
- ``rho`` is the loss (``linear`` is Eq. (sysid); ``soft_l1``, ``huber``, ``cauchy`` are robust to
  outliers such as localisation glitches) with ``f_scale`` in units of ``sigma``;
- the optimisation variable is ``theta = psi / psi_scale`` with ``psi_scale`` the prior (clipped
  into the box; the box's upper bound / 10 for a zero prior), so every ``theta`` starts near 1;
- the bounds are a box per parameter (``ParamBounds``; defaults generous for a 5-20 kg car).

Transitions are left out of the fit (and of the one-step evaluation) when ``min(|v_long[k]|,
|v_long[k+1]|) < min_speed`` (default 0.3 m/s): there ``sign(v_long)`` in the rolling resistance
switches and the slip angles ``atan2(., v_long)`` are ill-conditioned (at 0.3 m/s the lateral
dynamics of the target car are stiff enough that one RK4 step of 0.02 s is near its stability
limit), so the DBM is not a meaningful model at standstill.

Held-out data: the recording is cut into blocks of ``holdout_block_s`` (default 5 s, counted over
all segments in order) and every ``holdout_every``-th block (default the 5th: 20 %) is held out of
the fit. The reported errors are on the held-out data (``evaluated_on = "held-out"``), or on the fit
data when there is none (``"fit"``; ``holdout_every = 0``, or too little data to spare):

- one-step RMSE: ``v_long`` [m/s], ``v_lat`` [m/s], ``yaw_rate`` [rad/s] and ``position`` (the planar
  distance) [m] of ``F_psi(x_k, a_k)`` against ``s_{k+1}``;
- 1-second open-loop RMSE: from every ``open_loop_stride``-th step ``k >= burn-in`` whose whole window
  is evaluation data, ``dbm.rollout`` of ``horizon`` (50) steps from the measured ``x_k`` (``v_w`` from
  the filter under the same parameters) with the measured commands; the RMS over all starts and all
  steps ``1 .. horizon`` of the planar position distance [m], the wrapped yaw error [rad] and the
  ``v_long`` error [m/s].

Both are computed with the prior ("before") and the fit ("after"). Warnings (``SysIdResult.warnings``):
fewer than ``warn_transitions`` fit transitions (default 3000, one minute; below ``min_transitions`` it
raises a ``ValueError`` naming the data), ``least_squares`` did not converge (``status <= 0``, e.g.
``max_nfev`` reached), a parameter at a bound (within ``bound_tol`` relative: ``|psi - b| <= bound_tol
max(|b|, psi_scale)``) and a fit with a larger open-loop RMSE than the prior (held-out when there is
some). ``optcar sysid`` (``commands.sysid``) writes the parameters with ``dbm.save_params`` (loadable by
``dbm.load_params``), the header naming the data, the date, the errors before and after and the warnings.

Data (``load_segments``): rosbag2 bags (a directory with ``metadata.yaml`` or ``*.mcap``, or an
``.mcap`` file) through ``data.from_bag.bag_to_segments``, and corpus directories through
``data.store.open_corpus``; trajectories of a bag-converted corpus that are overlapping pieces of one
recorded segment (``Corpus.segment_pieces``: labels ``segment`` and ``start_s``, and ``bag`` and
``source`` where present) are joined back into it, so no transition counts twice.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, NamedTuple, Sequence

import numpy as np

from . import __version__
from .bags import is_bag
from .config import record_to_mapping
from .defaults import DT
from .dynamics import dbm
from .dynamics.dbm import DBMParams
from .summary import JSONObject

if TYPE_CHECKING:
    from numpy.typing import ArrayLike
    from tqdm import tqdm

    from .data.store import Corpus

    # A segment as ``identify`` takes it: ``(states (L, 13), actions (L, 2))``, a ``DataSegment`` or any pair
    # of arrays (``_check_segments`` checks the shapes).
    Segment = tuple[ArrayLike, ArrayLike]

__all__ = [
    "IDENTIFIED_PARAMS",
    "RESIDUAL_FIELDS",
    "ONE_STEP_METRICS",
    "OPEN_LOOP_METRICS",
    "LOSSES",
    "UNITS",
    "ParamBounds",
    "ResidualWeights",
    "SysIdConfig",
    "DataSegment",
    "Transitions",
    "SysIdResult",
    "wheel_filter_coefficient",
    "wheel_speeds",
    "load_segments",
    "transitions",
    "lateral_envelope",
    "identify",
    "params_header",
    "plot_fit",
]

IDENTIFIED_PARAMS: tuple[str, ...] = (
    "wheel_time_constant",
    "drive_constant",
    "cornering_stiffness_front",
    "cornering_stiffness_rear",
    "rolling_resistance",
    "drag_coefficient",
)
RESIDUAL_FIELDS: tuple[str, ...] = ("p_long", "p_lat", "yaw", "v_long", "v_lat", "yaw_rate")
ONE_STEP_METRICS: tuple[str, ...] = ("v_long", "v_lat", "yaw_rate", "position")
OPEN_LOOP_METRICS: tuple[str, ...] = ("position", "yaw", "v_long")
LOSSES: tuple[str, ...] = ("linear", "soft_l1", "huber", "cauchy")

# the unit of each identified parameter and error metric, for people
UNITS = {"wheel_time_constant": "s", "drive_constant": "N s/m", "cornering_stiffness_front": "N/rad",
         "cornering_stiffness_rear": "N/rad", "rolling_resistance": "N", "drag_coefficient": "N s^2/m^2",
         "v_long": "m/s", "v_lat": "m/s", "yaw_rate": "rad/s", "position": "m", "yaw": "rad"}


@dataclass(frozen=True)
class ParamBounds:
    """The box ``(lower, upper)`` of each identified parameter (SI units, ``DBMParams``' field names)."""

    wheel_time_constant: tuple[float, float] = (0.02, 2.0)          # s
    drive_constant: tuple[float, float] = (1.0, 500.0)              # N s/m
    cornering_stiffness_front: tuple[float, float] = (10.0, 10000.0)  # N/rad
    cornering_stiffness_rear: tuple[float, float] = (10.0, 10000.0)   # N/rad
    rolling_resistance: tuple[float, float] = (0.0, 100.0)          # N
    drag_coefficient: tuple[float, float] = (0.0, 10.0)             # N s^2/m^2

    def __post_init__(self) -> None:
        for name in IDENTIFIED_PARAMS:
            box = getattr(self, name)
            if len(box) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in box):
                raise ValueError(f"ParamBounds.{name} must be two finite numbers (lower, upper), got {box!r}")
            lo, hi = float(box[0]), float(box[1])
            if not 0.0 <= lo < hi:
                raise ValueError(f"ParamBounds.{name} must satisfy 0 <= lower < upper, got {box!r}")
            if name == "wheel_time_constant" and lo <= 0.0:
                raise ValueError(f"ParamBounds.{name} lower bound must be positive, got {lo}")
            object.__setattr__(self, name, (lo, hi))

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lower, upper)`` in ``IDENTIFIED_PARAMS`` order."""
        boxes = np.array([getattr(self, name) for name in IDENTIFIED_PARAMS], dtype=np.float64)
        return boxes[:, 0], boxes[:, 1]


@dataclass(frozen=True)
class ResidualWeights:
    """Weights of the scaled residual dimensions (``RESIDUAL_FIELDS``); see the module docstring."""

    p_long: float = 0.0
    p_lat: float = 0.0
    yaw: float = 0.0
    v_long: float = 1.0
    v_lat: float = 1.0
    yaw_rate: float = 1.0

    def __post_init__(self) -> None:
        values = self.array()
        if not np.all(np.isfinite(values)) or np.any(values < 0.0) or not np.any(values > 0.0):
            raise ValueError(f"ResidualWeights must be finite and non-negative, at least one positive, got {self}")

    def array(self) -> np.ndarray:
        return np.array([float(getattr(self, name)) for name in RESIDUAL_FIELDS])


@dataclass(frozen=True)
class SysIdConfig:
    """Settings of ``identify`` and ``load_segments`` (YAML: ``config.load_record(SysIdConfig, path)``)."""

    dt: float = DT                   # s: the grid period of the data and of F_psi
    burn_in_s: float = 1.0           # s: no fit transition this early in a segment (v_w starts at v_long)
    min_speed: float = 0.3           # m/s: transitions slower than this are left out
    loss: str = "linear"             # see LOSSES
    f_scale: float = 1.0             # the robust loss's soft margin, in units of the residual scale
    max_nfev: int | None = None      # least_squares' limit (None: 100 x 6)
    tolerance: float = 1e-10         # least_squares' ftol, xtol and gtol
    bounds: ParamBounds = ParamBounds()
    weights: ResidualWeights = ResidualWeights()
    holdout_every: int = 5           # every n-th block is held out of the fit; 0: none
    holdout_block_s: float = 5.0     # s
    horizon: int = round(1.0 / DT)   # steps of the open-loop evaluation: 1 s, whatever the MPPI horizon
    open_loop_stride: int = 10       # steps between open-loop start points
    min_transitions: int = 250       # fewer fit transitions: ValueError
    warn_transitions: int = 3000     # fewer fit transitions: a warning (one minute at 50 Hz)
    bound_tol: float = 1e-3          # relative distance to a bound that counts as "at the bound"
    # steps from a command to the transition it first acts on (a_{k-d} drives s_k -> s_{k+1}): the
    # transport delay and actuator lags of the car; None: identified over 0 .. max_delay_steps
    delay_steps: int | None = None
    max_delay_steps: int = 8
    # the data's lateral-acceleration envelope (SysIdResult.lateral_envelope) is this quantile of
    # |v_long r| over the usable transitions: the largest but for the odd spike of noise
    envelope_quantile: float = 0.99
    odom_topic: str = "/odom"        # bags: the odometry topic
    cmd_topic: str = "/optcar/cmd"   # bags: the command topic

    def __post_init__(self) -> None:
        def positive(name: str) -> None:
            value = getattr(self, name)
            if (isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0
                    or not math.isfinite(value)):
                raise ValueError(f"SysIdConfig.{name} must be a positive number, got {value!r}")

        def count(name: str, low: int) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"SysIdConfig.{name} must be an integer >= {low}, got {value!r}")

        for name in ("dt", "f_scale", "tolerance", "holdout_block_s", "bound_tol"):
            positive(name)
        for name in ("burn_in_s", "min_speed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value < math.inf:
                raise ValueError(f"SysIdConfig.{name} must be a non-negative number, got {value!r}")
        if self.loss not in LOSSES:
            raise ValueError(f"SysIdConfig.loss must be one of {', '.join(LOSSES)}, got {self.loss!r}")
        if self.max_nfev is not None:
            count("max_nfev", 1)
        count("holdout_every", 0)
        if self.holdout_every == 1:
            raise ValueError("SysIdConfig.holdout_every must be 0 (no held-out data) or at least 2, got 1")
        count("horizon", 1)
        count("open_loop_stride", 1)
        count("min_transitions", 1)
        count("warn_transitions", 0)
        count("max_delay_steps", 0)
        if isinstance(self.envelope_quantile, bool) or not isinstance(self.envelope_quantile, (int, float)) \
                or not 0.5 <= self.envelope_quantile <= 1.0:
            raise ValueError(f"SysIdConfig.envelope_quantile must be in [0.5, 1], got {self.envelope_quantile!r}")
        if self.delay_steps is not None:
            count("delay_steps", 0)
        for name in ("delay_steps", "max_delay_steps"):
            value = getattr(self, name)
            if value is not None and value > self.burn_in_steps:
                raise ValueError(f"SysIdConfig.{name} = {value} must not exceed the burn-in "
                                 f"({self.burn_in_steps} steps): a delayed command must exist in every fit transition")

    @property
    def burn_in_steps(self) -> int:
        return int(round(self.burn_in_s / self.dt))


class DataSegment(NamedTuple):
    """One segment: ``states (L, 13)`` float64 and ``actions (L, 2)`` float64 (``actions[k]`` from state k to k+1)."""

    states: np.ndarray
    actions: np.ndarray


class Transitions(NamedTuple):
    """All segments of a fit, padded to one length ``T`` (``S`` segments), with the masks of the transitions.

    ``planar (S, T, 6)``: ``[px, py, yaw (unwrapped), v_long, v_lat, r]`` (padding repeats the last
    state); ``actions (S, T, 2)`` (zeros in the padding); ``lengths (S,)``; masks ``(S, T - 1)`` of
    transition ``k -> k+1``: ``usable`` (burn-in, speed and length), ``fit``, ``evaluation`` (the held-out
    ones, or ``fit`` when there are none); ``evaluated_on``: ``"held-out"`` or ``"fit"``; ``scale (6,)``:
    the residual scales ``sigma`` of ``RESIDUAL_FIELDS``; ``starts``: ``(segment, k)`` int arrays of the
    open-loop start points.
    """

    planar: np.ndarray
    actions: np.ndarray
    lengths: np.ndarray
    usable: np.ndarray
    fit: np.ndarray
    evaluation: np.ndarray
    evaluated_on: str
    scale: np.ndarray
    starts: tuple[np.ndarray, ...]  # np.nonzero of (segments, steps): two arrays


class SysIdResult(NamedTuple):
    """What ``identify`` found; ``as_dict()`` is its JSON form."""

    params: DBMParams
    prior: DBMParams
    one_step_rmse_before: dict[str, float]
    one_step_rmse_after: dict[str, float]
    open_loop_rmse_before: dict[str, float]
    open_loop_rmse_after: dict[str, float]
    converged: bool
    status: int
    message: str
    nfev: int
    at_bound: list[str]
    warnings: list[str]
    transitions: int               # fit transitions
    evaluation_transitions: int    # transitions behind the one-step RMSE
    open_loop_starts: int          # start points behind the open-loop RMSE
    evaluated_on: str              # "held-out" or "fit"
    segments: int
    # least_squares' cost (half the sum of rho) at the prior (clipped into the box), the fit
    cost_before: float
    cost_after: float
    residual_scale: dict[str, float]
    config: SysIdConfig
    source: str
    delay_steps: int = 0           # the command delay of the fit (SysIdConfig.delay_steps, or identified)
    # (delay, evaluation 1-s open-loop position RMSE of its fit) for every delay tried; () when given
    delay_search: tuple[tuple[int, float], ...] = ()
    # m/s^2: the config.envelope_quantile of |v_long r| (the lateral acceleration of a steady turn) over
    # the usable transitions. Within it the fit saw the car; beyond it the DBM, whose tires have no
    # friction limit, extrapolates the grip. Not a DBM parameter: saved beside them (dbm.ENVELOPE_KEY).
    lateral_envelope: float = 0.0

    def as_dict(self) -> JSONObject:
        lower, upper = self.config.bounds.arrays()
        return {
            "source": self.source,
            "identified": {name: {"prior": float(getattr(self.prior, name)), "fit": float(getattr(self.params, name)),
                                  "lower": float(lo), "upper": float(hi), "unit": UNITS[name]}
                           for name, lo, hi in zip(IDENTIFIED_PARAMS, lower, upper)},
            "params": record_to_mapping(self.params),
            "one_step_rmse_before": dict(self.one_step_rmse_before),
            "one_step_rmse_after": dict(self.one_step_rmse_after),
            "open_loop_rmse_before": dict(self.open_loop_rmse_before),
            "open_loop_rmse_after": dict(self.open_loop_rmse_after),
            "evaluated_on": self.evaluated_on,
            "converged": self.converged,
            "status": self.status,
            "message": self.message,
            "nfev": self.nfev,
            "at_bound": list(self.at_bound),
            "warnings": list(self.warnings),
            "transitions": self.transitions,
            "transition_seconds": self.transitions * self.config.dt,
            "evaluation_transitions": self.evaluation_transitions,
            "open_loop_starts": self.open_loop_starts,
            "segments": self.segments,
            "cost_before": self.cost_before,
            "cost_after": self.cost_after,
            "residual_scale": dict(self.residual_scale),
            "delay_steps": self.delay_steps,
            "delay_search": {str(d): rmse for d, rmse in self.delay_search},
            "lateral_envelope": self.lateral_envelope,
            "config": record_to_mapping(self.config),
        }


# --- the wheel speed -------------------------------------------------------------------------------------


def wheel_filter_coefficient(wheel_time_constant: float, dt: float) -> float:
    """``a`` of ``v_w[k+1] = a v_w[k] + (1 - a) d~[k]``: one RK4 step of ``dv_w/dt = (d~ - v_w) / T_w``."""
    h = dt / wheel_time_constant
    return 1.0 - h + h * h / 2.0 - h ** 3 / 6.0 + h ** 4 / 24.0


def wheel_speeds(commands: np.ndarray, v0: np.ndarray, params: DBMParams, dt: float) -> np.ndarray:
    """``v_w (..., T)`` under the commanded speeds ``commands (..., T)`` from ``v_w[..., 0] = v0 (...)``.

    ``v_w[k]`` is the wheel speed at state ``k``; the command at ``k`` drives it to ``k + 1`` (the last
    command is not used). Exactly what ``dbm.step`` integrates (module docstring).
    """
    from scipy.signal import lfilter

    commands = np.asarray(commands, dtype=np.float64)
    v0 = np.asarray(v0, dtype=np.float64)
    d = np.clip(commands[..., :-1], params.wheel_speed_min, params.wheel_speed_max)
    a = wheel_filter_coefficient(float(params.wheel_time_constant), dt)
    # y[k] = a y[k-1] + (1 - a) d[k] with y[-1] = v0: lfilter's state z = a v0.
    after, _ = lfilter([1.0 - a], [1.0, -a], d, axis=-1, zi=(a * v0)[..., None])
    return np.concatenate([v0[..., None], after], -1)


# --- data ------------------------------------------------------------------------------------------------


def _is_corpus(path: Path) -> bool:
    from .data.store import MANIFEST

    return (path.is_dir() and (path / MANIFEST).is_file()) or (path.is_file() and path.name == MANIFEST)


def _bag_segments(path: Path, config: SysIdConfig) -> list[DataSegment]:
    from .data.from_bag import ToDatasetConfig, bag_to_segments

    # Keep every segment that can give a fit transition after the burn-in: history + horizon + 1 states.
    horizon = max(1, config.burn_in_steps)
    bag_config = ToDatasetConfig(dt=config.dt, history=1, horizon=horizon, steps=horizon + 2,
                                 odom_topic=config.odom_topic, cmd_topic=config.cmd_topic)
    segments, report = bag_to_segments(path, bag_config)
    if not segments:
        raise ValueError(f"--data {path}: nothing usable in the bag: " + "; ".join(report.problems[-3:]))
    return [DataSegment(np.asarray(s.states, dtype=np.float64), np.asarray(s.actions, dtype=np.float64))
            for s in segments]


def _corpus_segments(path: Path, config: SysIdConfig, terrain: str | None) -> list[DataSegment]:
    from .data.store import open_corpus

    corpus = open_corpus(path)
    if not math.isclose(corpus.dt, config.dt, rel_tol=1e-9):
        raise ValueError(f"--data {path}: the corpus has dt = {corpus.dt} s, "
                         f"sysid runs at SysIdConfig.dt = {config.dt} s")
    lengths = corpus.lengths()
    keep = np.arange(corpus.n_trajectories)
    if terrain is not None:
        if "terrain" not in corpus.label_names:
            raise ValueError(f"--data {path}: the corpus has no 'terrain' label to select terrain {terrain!r} by")
        keep = keep[corpus.labels("terrain") == terrain]
    groups = corpus.segment_pieces(keep) if keep.size else None
    if groups is not None:
        # Pieces of one recorded segment overlap by M + N states (data.from_bag): put them back together.
        start = corpus.labels("start_s")
        out = []
        for members in groups:
            out += _join_pieces(corpus, members, [float(start[i]) for i in members], config.dt)
        return out
    out = []
    for i in keep.tolist():
        states, actions = corpus.trajectory(i)
        n = int(lengths[i])
        out.append(DataSegment(np.array(states[:n], dtype=np.float64), np.array(actions[:n], dtype=np.float64)))
    return out


def _join_pieces(corpus: Corpus, members: list[int], starts: list[float], dt: float) -> list[DataSegment]:
    """Pieces (sorted by start) of recorded segments; ones that overlap or touch are joined, later ones winning
    (a piece's last action may be padding, the next piece holds it as an ordinary step)."""
    lengths = corpus.lengths()
    offsets = [0] if len(starts) == 1 else [int(round((s - starts[0]) / dt)) for s in starts]  # one: maybe no start_s
    runs: list[list[int]] = []
    end = -math.inf
    for j, (i, off) in enumerate(zip(members, offsets)):
        last = off + int(lengths[i]) - 1
        if off > end + 1:
            runs.append([j])
            end = last
        else:
            runs[-1].append(j)
            end = max(end, last)
    out = []
    for run in runs:
        base = offsets[run[0]]
        total = max(offsets[j] + int(lengths[members[j]]) for j in run) - base
        states = np.empty((total, 13))
        actions = np.empty((total, 2))
        for j in run:
            s, a = corpus.trajectory(members[j])
            n, lo = int(lengths[members[j]]), offsets[j] - base
            states[lo:lo + n] = s[:n]
            actions[lo:lo + n] = a[:n]
        out.append(DataSegment(states, actions))
    return out


def load_segments(paths: Iterable[str | os.PathLike], config: SysIdConfig = SysIdConfig(), *,
                  terrain: str | None = None, show_progress: bool = False) -> list[DataSegment]:
    """The segments of rosbag2 bags and corpus directories (module docstring, "Data").

    ``terrain`` keeps only the corpus trajectories with that ``terrain`` label (bags have none). A path
    that does not exist, is neither a bag nor a corpus, or gives no segment raises a ``ValueError``
    naming it.
    """
    from .summary import progress

    paths = [Path(p) for p in paths]
    if not paths:
        raise ValueError("--data: no bag or corpus given")
    out: list[DataSegment] = []
    for path in progress(paths, desc="data", unit="path", disable=not show_progress or len(paths) < 2):
        if not path.exists():
            raise ValueError(f"--data {path}: no such file or directory")
        if _is_corpus(path):
            segments = _corpus_segments(path.parent if path.is_file() else path, config, terrain)
        elif is_bag(path):
            segments = _bag_segments(path, config)
        else:
            raise ValueError(f"--data {path}: neither a rosbag2 bag (metadata.yaml or .mcap) nor a corpus "
                             f"directory (manifest.json)")
        if not segments:
            raise ValueError(f"--data {path}: no trajectory" + (f" with terrain {terrain!r}" if terrain else ""))
        out += segments
    return out


# --- transitions -----------------------------------------------------------------------------------------


def _robust_scale(change: np.ndarray) -> np.ndarray:
    """``1.4826 median |change|`` per column, falling back to the RMS and then 1 where that is zero."""
    mag = np.abs(change)
    scale = 1.4826 * np.median(mag, axis=0) if len(mag) else np.zeros(mag.shape[1])
    rms = np.sqrt(np.mean(mag * mag, axis=0)) if len(mag) else np.zeros(mag.shape[1])
    scale = np.where(scale > 1e-12, scale, rms)
    return np.where(scale > 1e-12, scale, 1.0)


def _measured_change(planar: np.ndarray, seg: np.ndarray, k: np.ndarray) -> np.ndarray:
    """``x_{k+1} - x_k`` per ``RESIDUAL_FIELDS`` (position in the body frame of state k)."""
    cur, nxt = planar[seg, k], planar[seg, k + 1]
    return _compare(nxt[:, 0], nxt[:, 1], nxt[:, 2:], cur)


def _compare(px: np.ndarray, py: np.ndarray, rest: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``[p_long, p_lat, yaw, v_long, v_lat, r]`` of ``(px, py, rest=[yaw, v_long, v_lat, r])`` minus ``ref``,
    the position difference rotated into the body frame of ``ref``."""
    dx, dy = px - ref[:, 0], py - ref[:, 1]
    c, s = np.cos(ref[:, 2]), np.sin(ref[:, 2])
    dyaw = (rest[:, 0] - ref[:, 2] + math.pi) % (2.0 * math.pi) - math.pi
    return np.stack([c * dx + s * dy, -s * dx + c * dy, dyaw, rest[:, 1] - ref[:, 3], rest[:, 2] - ref[:, 4],
                     rest[:, 3] - ref[:, 5]], -1)


def _check_segments(segments: Sequence[Segment], source: str) -> list[tuple[np.ndarray, np.ndarray]]:
    from .state import STATE_DIM, to_planar

    out = []
    for i, seg in enumerate(segments):
        try:
            states, actions = seg
        except (TypeError, ValueError):
            raise ValueError(f"{source}: segment {i} must be a pair (states (L, 13), actions (L, 2))") from None
        states = np.asarray(states, dtype=np.float64)
        actions = np.asarray(actions, dtype=np.float64)
        if states.ndim != 2 or states.shape[1] != STATE_DIM or actions.shape != (states.shape[0], 2):
            raise ValueError(f"{source}: segment {i} must have states (L, 13) and actions (L, 2), got "
                             f"{states.shape} and {actions.shape}")
        if not (np.all(np.isfinite(states)) and np.all(np.isfinite(actions))):
            raise ValueError(f"{source}: segment {i} holds non-finite states or actions")
        if len(states) >= 2:
            p = to_planar(states)
            planar = np.stack([p.px, p.py, np.unwrap(p.yaw), p.v_long, p.v_lat, p.yaw_rate], -1)
            out.append((planar, actions))
    return out


def transitions(segments: Sequence[Segment], config: SysIdConfig = SysIdConfig(), *,
                source: str = "data", delay: int = 0) -> Transitions:
    """The padded segments, their transition masks and residual scales (module docstring).

    ``delay``: the commands in ``Transitions.actions`` are those in effect, ``a_{k-delay}`` at step
    ``k`` (the first command held before it: inside the burn-in, which no fit transition uses)."""
    segs = _check_segments(segments, source)
    if not segs:
        raise ValueError(f"{source}: no segment of at least 2 states")
    lengths = np.array([len(p) for p, _ in segs], dtype=np.int64)
    n_seg, t_max = len(segs), int(lengths.max())
    planar = np.empty((n_seg, t_max, 6))
    actions = np.zeros((n_seg, t_max, 2))
    for i, (p, a) in enumerate(segs):
        planar[i, :len(p)] = p
        planar[i, len(p):] = p[-1]
        actions[i, :len(a)] = a
    actions = dbm.delayed_commands(actions, delay)
    k = np.arange(t_max - 1)
    v = np.abs(planar[:, :, 3])
    usable = ((k[None, :] + 1 < lengths[:, None]) & (k[None, :] >= config.burn_in_steps)
              & (np.minimum(v[:, :-1], v[:, 1:]) >= config.min_speed))
    # Hold-out blocks are counted over the whole recording, segments in order.
    offsets = np.concatenate([[0], np.cumsum(lengths - 1)[:-1]])
    block = np.floor(((offsets[:, None] + k[None, :]) * config.dt + 1e-9) / config.holdout_block_s).astype(np.int64)
    held = (block % config.holdout_every == config.holdout_every - 1) if config.holdout_every else np.zeros_like(usable)
    fit, evaluation, on = usable & ~held, usable & held, "held-out"
    if not evaluation.any() or fit.sum() < config.min_transitions:
        fit, evaluation, held, on = usable, usable, np.ones_like(usable), "fit"
    seg_idx, k_idx = np.nonzero(fit)
    scale = _robust_scale(_measured_change(planar, seg_idx, k_idx))
    # Open-loop starts: after the burn-in, the whole window inside the segment and in the evaluation blocks.
    n = config.horizon
    cand = np.zeros_like(usable)
    cand[:, config.burn_in_steps::config.open_loop_stride] = True
    within = k[None, :] + n <= lengths[:, None] - 1
    window_ok = held.copy()
    if on == "held-out" and t_max - 1 >= n:
        window_ok[:, :t_max - n] &= held[:, n - 1:]   # the window's last transition k + n - 1 is held out too
    starts = np.nonzero(cand & within & window_ok)
    return Transitions(planar, actions, lengths, usable, fit, evaluation, on, scale, starts)


# --- the model on the data -------------------------------------------------------------------------------


def _with(prior: DBMParams, psi: np.ndarray) -> DBMParams:
    return prior.replace(**{name: float(v) for name, v in zip(IDENTIFIED_PARAMS, psi)})


def _dbm_states(tr: Transitions, params: DBMParams, dt: float) -> np.ndarray:
    """``(S, T, 7)`` DBM states of the data, ``v_w`` from the filter under ``params``."""
    v_w = wheel_speeds(tr.actions[:, :, 0], tr.planar[:, 0, 3], params, dt)
    return np.concatenate([tr.planar, v_w[:, :, None]], -1)


def _one_step(tr: Transitions, params: DBMParams, dt: float, mask: np.ndarray) -> np.ndarray:
    """Predicted minus measured ``[p_long, p_lat, yaw, v_long, v_lat, r]`` of the masked transitions."""
    seg, k = np.nonzero(mask)
    x = _dbm_states(tr, params, dt)
    pred = dbm.step(x[seg, k], tr.actions[seg, k], params, dt)
    return _compare(pred[:, 0], pred[:, 1], pred[:, 2:6], tr.planar[seg, k + 1])


def _one_step_rmse(tr: Transitions, params: DBMParams, dt: float) -> tuple[dict[str, float], int]:
    err = _one_step(tr, params, dt, tr.evaluation)
    if not len(err):
        return {m: math.nan for m in ONE_STEP_METRICS}, 0
    rms = np.sqrt(np.mean(err * err, axis=0))
    out = {"v_long": rms[3], "v_lat": rms[4], "yaw_rate": rms[5], "position": math.sqrt(rms[0] ** 2 + rms[1] ** 2)}
    return {m: float(v) for m, v in out.items()}, len(err)


def _open_loop(tr: Transitions, params: DBMParams, dt: float, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """``(predicted (B, N, 7), measured planar (B, N, 6))`` from the open-loop start points."""
    seg, k = tr.starts
    x = _dbm_states(tr, params, dt)
    steps = k[:, None] + np.arange(horizon)[None, :]
    pred = dbm.rollout(x[seg, k], tr.actions[seg[:, None], steps], params, dt)
    return pred, tr.planar[seg[:, None], steps + 1]


def _open_loop_rmse(tr: Transitions, params: DBMParams, dt: float, horizon: int) -> dict[str, float]:
    if not len(tr.starts[0]):
        return {m: math.nan for m in OPEN_LOOP_METRICS}
    pred, meas = _open_loop(tr, params, dt, horizon)
    pos = np.hypot(pred[..., 0] - meas[..., 0], pred[..., 1] - meas[..., 1])
    yaw = (pred[..., 2] - meas[..., 2] + math.pi) % (2.0 * math.pi) - math.pi
    vl = pred[..., 3] - meas[..., 3]
    return {name: float(np.sqrt(np.mean(e * e))) for name, e in (("position", pos), ("yaw", yaw), ("v_long", vl))}


class _Problem:
    """The scaled residuals of the fit transitions as a function of ``theta = psi / psi_scale``."""

    def __init__(self, tr: Transitions, prior: DBMParams, config: SysIdConfig, psi_scale: np.ndarray, bar: tqdm | None):
        self.prior, self.dt, self.psi_scale, self.bar = prior, config.dt, psi_scale, bar
        seg, k = np.nonzero(tr.fit)
        self.cur = tr.planar[seg, k]
        self.nxt = tr.planar[seg, k + 1]
        self.u = tr.actions[seg, k]
        self.seg, self.k = seg, k
        self.commands = tr.actions[:, :, 0]
        self.v0 = tr.planar[:, 0, 3]
        weights = config.weights.array()
        self.columns = np.flatnonzero(weights > 0.0)
        self.factor = (weights / tr.scale)[self.columns]

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        params = _with(self.prior, theta * self.psi_scale)
        v_w = wheel_speeds(self.commands, self.v0, params, self.dt)[self.seg, self.k]
        pred = dbm.step(np.concatenate([self.cur, v_w[:, None]], -1), self.u, params, self.dt)
        err = _compare(pred[:, 0], pred[:, 1], pred[:, 2:6], self.nxt)[:, self.columns] * self.factor
        if self.bar is not None:
            self.bar.update(1)
        return err.ravel()


def _cost(residuals: np.ndarray, loss: str, f_scale: float) -> float:
    """least_squares' cost ``0.5 sum rho(r^2)`` (``rho`` with ``f_scale``)."""
    z = (residuals / f_scale) ** 2
    if loss == "linear":
        rho = z
    elif loss == "soft_l1":
        rho = 2.0 * (np.sqrt(1.0 + z) - 1.0)
    elif loss == "huber":
        rho = np.where(z <= 1.0, z, 2.0 * np.sqrt(z) - 1.0)
    else:
        rho = np.log1p(z)
    return float(0.5 * f_scale ** 2 * np.sum(rho))


def identify(segments: Sequence[Segment], prior: DBMParams, config: SysIdConfig = SysIdConfig(), *,
             source: str = "data", show_progress: bool = False) -> SysIdResult:
    """Fit ``IDENTIFIED_PARAMS`` to the one-step transitions of ``segments`` from ``prior`` (module docstring).

    ``segments``: pairs ``(states (L, 13), actions (L, 2))`` on the ``config.dt`` grid (``load_segments``);
    ``source`` names the data in errors and warnings. Raises a ``ValueError`` naming ``source`` when
    fewer than ``config.min_transitions`` fit transitions remain.

    The command delay is ``config.delay_steps``, or, when that is None, the delay in
    ``0 .. config.max_delay_steps`` whose fit has the lowest 1-s open-loop position RMSE on the
    evaluation data: a fit that ignores the car's transport delay and servo lag makes the steering
    act too soon, and so lowers the cornering stiffnesses to slow the response (on the terrain plant
    the fitted stiffnesses were about a quarter of the car's).
    """
    from .summary import progress

    delays = [config.delay_steps] if config.delay_steps is not None else range(config.max_delay_steps + 1)
    base = transitions(segments, config, source=source)  # only the commands in effect depend on the delay
    envelope = lateral_envelope(base, config)  # of the states: the same at every delay
    with progress(desc="sysid", unit="eval", disable=not show_progress) as bar:
        fits = [_identify_at(base._replace(actions=dbm.delayed_commands(base.actions, d)), prior, config, d, source,
                             bar)._replace(lateral_envelope=envelope) for d in delays]
    if config.delay_steps is not None:
        return fits[0]
    search = tuple((r.delay_steps, r.open_loop_rmse_after["position"]) for r in fits)
    best = min(fits, key=lambda r: (r.open_loop_rmse_after["position"], r.delay_steps))
    warnings = list(best.warnings)
    if best.delay_steps == config.max_delay_steps and config.max_delay_steps > 0:
        warnings.append(f"the identified command delay is SysIdConfig.max_delay_steps = {config.max_delay_steps}: "
                        "the car's delay may be longer")
    return best._replace(delay_search=search, warnings=warnings)


def lateral_envelope(tr: Transitions, config: SysIdConfig = SysIdConfig()) -> float:
    """The data's lateral-acceleration envelope (m/s^2): ``config.envelope_quantile`` of ``|v_long r|``
    at the start states of the usable transitions (``SysIdResult.lateral_envelope``)."""
    planar = tr.planar[:, :-1]
    a_lat = np.abs(planar[..., 3] * planar[..., 5])[tr.usable]
    return float(np.quantile(a_lat, config.envelope_quantile)) if a_lat.size else 0.0


def _identify_at(tr: Transitions, prior: DBMParams, config: SysIdConfig, delay: int, source: str,
                 bar: "tqdm | None") -> SysIdResult:
    """``identify`` at one command delay: ``tr`` holds the commands in effect at that delay."""
    from scipy.optimize import least_squares

    n_fit = int(tr.fit.sum())
    dt = config.dt
    seconds = n_fit * dt
    if n_fit < config.min_transitions:
        raise ValueError(f"{source}: only {n_fit} usable transitions ({seconds:.1f} s at |v_long| >= "
                         f"{config.min_speed} m/s after the {config.burn_in_s} s burn-in of each of "
                         f"{len(tr.lengths)} segments); sysid needs at least SysIdConfig.min_transitions = "
                         f"{config.min_transitions}")
    warnings: list[str] = []
    if n_fit < config.warn_transitions:
        warnings.append(f"too little data: {n_fit} usable transitions ({seconds:.1f} s) in {source}; at least "
                        f"{config.warn_transitions} ({config.warn_transitions * dt:.0f} s) are recommended")
    lower, upper = config.bounds.arrays()
    psi0 = np.array([float(getattr(prior, name)) for name in IDENTIFIED_PARAMS])
    psi_scale = np.clip(psi0, lower, upper)
    psi_scale = np.where(psi_scale > 0.0, psi_scale, upper / 10.0)
    lo, hi = lower / psi_scale, upper / psi_scale
    theta0 = np.clip(psi0 / psi_scale, lo, hi)

    problem = _Problem(tr, prior, config, psi_scale, bar)
    r0 = problem.residuals(theta0)
    fit = least_squares(problem.residuals, theta0, bounds=(lo, hi), x_scale=1.0, loss=config.loss,
                        f_scale=config.f_scale, max_nfev=config.max_nfev, ftol=config.tolerance,
                        xtol=config.tolerance, gtol=config.tolerance, method="trf")
    psi = np.clip(fit.x * psi_scale, lower, upper)
    params = _with(prior, psi)
    converged = bool(fit.status > 0)
    if not converged:
        warnings.append(f"least_squares did not converge (status {fit.status}: {fit.message}; {fit.nfev} "
                        f"evaluations" + (f", max_nfev = {config.max_nfev}" if config.max_nfev else "") + ")")
    at_bound = []
    for name, v, a, b, s in zip(IDENTIFIED_PARAMS, psi, lower, upper, psi_scale):
        for bound, side in ((a, "lower"), (b, "upper")):
            if abs(v - bound) <= config.bound_tol * max(abs(bound), s):
                at_bound.append(name)
                warnings.append(f"{name} = {v:.6g} {UNITS[name]} is at its {side} bound {bound:g} "
                                f"(SysIdConfig.bounds.{name}); the data may not determine it, or the box is too tight")
                break
    ol_before = _open_loop_rmse(tr, prior, dt, config.horizon)
    ol_after = _open_loop_rmse(tr, params, dt, config.horizon)
    worse = [m for m in OPEN_LOOP_METRICS if ol_after[m] > ol_before[m]]
    if worse:
        warnings.append(f"the fit is worse than the prior on {tr.evaluated_on} 1-s open-loop RMSE of "
                        + ", ".join(f"{m} ({ol_before[m]:.4g} -> {ol_after[m]:.4g} {UNITS[m]})" for m in worse))
    os_before, n_eval = _one_step_rmse(tr, prior, dt)
    os_after, _ = _one_step_rmse(tr, params, dt)
    return SysIdResult(
        params=params, prior=prior,
        one_step_rmse_before=os_before, one_step_rmse_after=os_after,
        open_loop_rmse_before=ol_before, open_loop_rmse_after=ol_after,
        converged=converged, status=int(fit.status), message=str(fit.message), nfev=int(fit.nfev),
        at_bound=at_bound, warnings=warnings, transitions=n_fit, evaluation_transitions=n_eval,
        open_loop_starts=int(len(tr.starts[0])), evaluated_on=tr.evaluated_on, segments=int(len(tr.lengths)),
        cost_before=_cost(r0, config.loss, config.f_scale), cost_after=float(fit.cost),
        residual_scale={name: float(s) for name, s in zip(RESIDUAL_FIELDS, tr.scale)},
        config=config, source=source, delay_steps=delay)


# --- outputs ---------------------------------------------------------------------------------------------


def _rmse_line(before: dict[str, float], after: dict[str, float]) -> str:
    return ", ".join(f"{m} {before[m]:.4g} -> {after[m]:.4g} {UNITS[m]}" for m in before)


def params_header(result: SysIdResult, *, data: Sequence[str | os.PathLike] | str | None = None,
                  vehicle: str | os.PathLike | None = None) -> str:
    """The comment block of a written params.yaml: the data, the date, the errors before and after, warnings."""
    if data is None:
        data_text = result.source
    elif isinstance(data, (str, os.PathLike)):
        data_text = os.fspath(data)
    else:
        data_text = ", ".join(os.fspath(d) for d in data)
    when = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    lines = [
        f"DBM parameters identified by optcar sysid (optcar_core {__version__}) on {when}",
        f"data: {data_text}",
        f"  {result.segments} segments, {result.transitions} fit transitions "
        f"({result.transitions * result.config.dt:.1f} s); "
        f"errors on {result.evaluated_on} data ({result.evaluation_transitions} transitions, "
        f"{result.open_loop_starts} open-loop starts)",
        f"prior: {os.fspath(vehicle) if vehicle is not None else 'given DBMParams'}; identified: "
        + ", ".join(IDENTIFIED_PARAMS) + " (the other fields are the prior's)",
        f"fit: loss {result.config.loss}, {'converged' if result.converged else 'NOT converged'} after "
        f"{result.nfev} evaluations ({result.message})",
        f"command delay: {result.delay_steps} steps ({result.delay_steps * result.config.dt:.3f} s; "
        + ("identified: 1-s open-loop position RMSE by delay "
           + ", ".join(f"{d} {e:.4g}" for d, e in result.delay_search) if result.delay_search else "given") + ")",
        f"lateral-acceleration envelope of the data: {result.lateral_envelope:.3g} m/s^2 "
        f"(quantile {result.config.envelope_quantile:g} of |v_long r|; the DBM extrapolates beyond it)",
        "one-step RMSE (prior -> fit): " + _rmse_line(result.one_step_rmse_before, result.one_step_rmse_after),
        "1-s open-loop RMSE (prior -> fit): " + _rmse_line(result.open_loop_rmse_before, result.open_loop_rmse_after),
    ]
    lines += [f"warning: {w}" for w in result.warnings] or ["warnings: none"]
    return "\n".join(lines)


def plot_fit(result: SysIdResult, segments: Sequence[Segment], path: str | os.PathLike, *, rollouts: int = 8) -> Path:
    """A figure of the fit on its evaluation data, prior against fit.

    Top row: predicted against measured one-step change of ``v_long``, ``v_lat`` and ``yaw_rate``
    (the diagonal is a perfect model). Bottom row: ``rollouts`` 1-s open-loop rollouts over the
    measured path, with the prior and with the fit, and ``v_long`` of the same rollouts over time.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    config, dt = result.config, result.config.dt
    tr = transitions(segments, config, source=result.source, delay=result.delay_steps)
    path = Path(path)
    fig, axes = plt.subplots(2, 3, figsize=(15, 9))
    models = (("prior", result.prior, "tab:orange"), ("fit", result.params, "tab:blue"))
    seg, k = np.nonzero(tr.evaluation)
    keep = np.random.default_rng(0).permutation(len(seg))[:4000]
    mask = np.zeros_like(tr.evaluation)
    mask[seg[keep], k[keep]] = True
    measured = _measured_change(tr.planar, *np.nonzero(mask))
    errors = {label: _one_step(tr, params, dt, mask) for label, params, _ in models}  # once, not per column
    for col, (j, name) in enumerate(((3, "v_long"), (4, "v_lat"), (5, "yaw_rate"))):
        ax = axes[0, col]
        for label, _, color in models:
            err = errors[label]
            ax.plot(measured[:, j], measured[:, j] + err[:, j], ".", ms=2, color=color, alpha=0.5, label=label)
        lim = np.abs(measured[:, j]).max() if len(measured) else 1.0
        ax.plot([-lim, lim], [-lim, lim], "k-", lw=0.8)
        ax.set_xlabel(f"measured one-step change of {name} [{UNITS[name]}]")
        ax.set_ylabel(f"predicted one-step change [{UNITS[name]}]")
        ax.set_title(f"{name}: one-step RMSE {result.one_step_rmse_before[name]:.3g} -> "
                     f"{result.one_step_rmse_after[name]:.3g}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, markerscale=4)
    starts = tr.starts
    if len(starts[0]):
        pick = np.unique(np.round(np.linspace(0, len(starts[0]) - 1, min(rollouts, len(starts[0])))).astype(int))
        tr_pick = tr._replace(starts=(starts[0][pick], starts[1][pick]))
        t = np.arange(1, config.horizon + 1) * dt
        for col, (label, params, color) in enumerate(models):
            pred, meas = _open_loop(tr_pick, params, dt, config.horizon)
            ax = axes[1, col]
            for i in np.unique(tr_pick.starts[0]):
                n = tr.lengths[i]
                ax.plot(tr.planar[i, :n, 0], tr.planar[i, :n, 1], "-", color="0.8", lw=0.8)
            for b in range(len(pred)):
                ax.plot(meas[b, :, 0], meas[b, :, 1], "k-", lw=1.6, label="measured" if b == 0 else None)
                ax.plot(pred[b, :, 0], pred[b, :, 1], "-", color=color, lw=1.2, label=label if b == 0 else None)
                axes[1, 2].plot(t + 1.5 * config.horizon * dt * b, meas[b, :, 3], "k-", lw=1.4,
                                label="measured" if b == 0 and col == 0 else None)
                axes[1, 2].plot(t + 1.5 * config.horizon * dt * b, pred[b, :, 3], "-", color=color, lw=1.1,
                                label=label if b == 0 else None)
            rmse = result.open_loop_rmse_before if label == "prior" else result.open_loop_rmse_after
            ax.set_title(f"1-s open loop, {label}: RMSE {rmse['position']:.3g} m, {rmse['yaw']:.3g} rad")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
            ax.legend(fontsize=8)
        axes[1, 2].set_xlabel("time within each rollout, rollouts side by side [s]")
        axes[1, 2].set_ylabel("v_long [m/s]")
        axes[1, 2].set_title(f"1-s open loop v_long: RMSE {result.open_loop_rmse_before['v_long']:.3g} -> "
                             f"{result.open_loop_rmse_after['v_long']:.3g} m/s")
        axes[1, 2].grid(alpha=0.3)
        axes[1, 2].legend(fontsize=8)
    fig.suptitle(f"optcar sysid on {result.source}: {result.transitions} fit transitions, errors on "
                 f"{result.evaluated_on} data", fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
