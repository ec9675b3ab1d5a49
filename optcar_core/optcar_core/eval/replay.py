"""``optcar replay``: offline evaluation of rollout models and of the controller along a recorded drive.

    optcar replay BAG [--model CKPT [--model CKPT2 ...]] --out DIR [--dbm PARAMS | --terrain NAME]
                  [--stride 10] [--samples 128] [--json]

The bag becomes segments on the ``dt`` grid (``data.from_bag.bag_to_segments``: states ``s_k`` and the
zero-order-held actions ``a_k``, applied from ``s_k`` to ``s_{k+1}``). Names used below:

- ``M`` the full history (``ReplayConfig.history``, raised to the largest checkpoint history), ``N``
  the prediction horizon (50 steps). An *instant* is a step ``t`` of a segment with ``M <= t`` and
  ``t + N <= n - 1`` (``n`` the segment's steps), every ``stride``-th from ``t = M``: history
  ``s_{t-M..t-1}``, ``a_{t-M..t-1}``, current state ``s_t``, recorded actions ``a_{t..t+N-1}`` and the
  recorded future ``s_{t+1..t+N}``.
- Every model predicts ``s^_{t+1..t+N}`` from the same instant. The per-instant errors at step ``k``
  are ``e_pos,k = ||p^_k - p_k||`` (3-D world position) and ``e_yaw,k = |wrap(yaw^_k - yaw_k)|``; at
  horizon ``h``: ``ade_*_h = mean_{k<=h} e_*,k`` and ``fde_*_h = e_*,h`` (``metrics.horizon_errors``, as in
  ``train.evaluate``). A group's value is the mean over its instants.
- Groups: all instants; speed bins of ``v = hypot(vx, vy)`` of ``s_t`` (``edges[j] <= v < edges[j+1]``,
  as ``eval.open_loop``); time blocks of ``block_seconds`` from the first segment's first stamp.
- The DBM (``--dbm PARAMS``: a vehicle preset, a YAML path or ``plant:<terrain>``, as the controller's
  ``sysid``) is always one of the models: ``control.rollout_models.DBMDynamics`` in float64, its wheel speed
  estimated from the history as inside MPPI, no input delay (the recorded actions already are the
  applied ones).
- Would-be commands: at every ``command_stride``-th instant (at least ``warm_steps - 1`` steps after
  ``t = M``) the controller (``stack.controller.ControllerRuntime`` with the first checkpoint, or
  DBM-MPPI) is reset and stepped on the recorded histories of ``t - warm_steps + 1 .. t``; its command at
  ``t`` is compared with the recorded ``a_t``: ``mae_v_cmd = mean |v^ - v|``, ``mae_steer = mean
  |steer^ - steer|`` over the steps where the controller drove (level OK); neutral steps are counted.

Outputs in ``DIR``: ``report.md`` (tables and plots), ``errors.png`` (mean error against the step of the
horizon, one line per model), ``birdseye.png`` (the drive and the predicted rollouts at a few instants)
and ``summary.json``. The command's text tables (``commands.replay``) are ``eval.open_loop.format_report``'s,
with the time blocks as a label.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, NamedTuple, Sequence

import numpy as np
import torch

from .. import metrics
from ..backend import TensorOptions
from ..control.rollout_models import DBMDynamics, History
from ..defaults import DT, HISTORY, HORIZON
from ..dynamics import dbm, plant
from ..dynamics.dbm import DBMParams
from ..geometry import yaw_from_quat
from ..models.checkpoint import load_checkpoint
from ..models.fkd import FKD, KinodynamicModel, parameter_count, to_world
from ..state import PX, PY, QUAT, VX, VY
from ..summary import Summary, emit, markdown_table, progress
from .open_loop import DEFAULT_HORIZONS, DEFAULT_SPEED_BINS, speed_bin_name

if TYPE_CHECKING:
    from ..data.from_bag import Segment
    from ..stack.controller import ControllerRuntime

__all__ = [
    "ReplayError",
    "ReplayConfig",
    "Instant",
    "Predictor",
    "dbm_params",
    "dbm_predictor",
    "fkd_predictor",
    "sample_instants",
    "evaluate_predictions",
    "evaluate_commands",
    "replay_segments",
    "replay_bag",
    "plot_errors",
    "plot_birdseye",
    "format_markdown",
]

_PLANT = plant.PLANT_SPEC
_TIME_LABEL = "time"


class ReplayError(ValueError):
    """A bag or option that gives nothing to evaluate; the message names the bag."""


@dataclass(frozen=True)
class ReplayConfig:
    """What ``replay_segments`` evaluates (module docstring for the names)."""

    history: int = HISTORY             # M, raised to the largest checkpoint history
    horizon: int = HORIZON             # N
    horizons: tuple[int, ...] = DEFAULT_HORIZONS
    stride: int = 10                   # steps between instants
    speed_bins: tuple[float, ...] = DEFAULT_SPEED_BINS
    block_seconds: float = 5.0         # time-block length
    batch_size: int = 256              # instants per model call
    commands: bool = True              # run the controller at sampled instants
    samples: int = 128                 # controller K
    command_stride: int = 50           # steps between controller instants
    warm_steps: int = 3                # controller steps (reset first) ending at each controller instant
    rollout_instants: int = 4          # instants drawn in the bird's-eye plot
    device: str = "cpu"
    dt: float = DT

    def __post_init__(self) -> None:
        for name in ("history", "horizon", "stride", "batch_size", "samples", "command_stride", "warm_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ReplayConfig.{name} must be a positive integer, got {value!r}")
        if self.samples < 2:
            raise ValueError(f"ReplayConfig.samples must be >= 2 (MPPI), got {self.samples!r}")
        if not self.horizons or any(isinstance(h, bool) or int(h) != h or not 1 <= h for h in self.horizons):
            raise ValueError(f"ReplayConfig.horizons must be positive integers, got {list(self.horizons)}")
        edges = [float(e) for e in self.speed_bins]
        if len(edges) < 2 or any(math.isnan(e) for e in edges) or any(b <= a for a, b in zip(edges, edges[1:])):
            raise ValueError(f"ReplayConfig.speed_bins must be >= 2 strictly increasing edges, got {edges}")
        if not (math.isfinite(self.block_seconds) and self.block_seconds > 0.0):
            raise ValueError(f"ReplayConfig.block_seconds must be a positive number, got {self.block_seconds!r}")
        if not (isinstance(self.rollout_instants, int) and self.rollout_instants >= 0):
            raise ValueError(f"ReplayConfig.rollout_instants must be an integer >= 0, got {self.rollout_instants!r}")


class Instant(NamedTuple):
    segment: int   # index into the segments
    step: int      # t within the segment
    stamp: float   # s, the segment's stamp of s_t


class Predictor(NamedTuple):
    """One model: ``predict(hist_states (B, M, 13), hist_actions (B, M, 2), current (B, 13),
    actions (B, N, 2))`` -> world states or poses ``(B, N, >= 7)`` (position, quaternion first), float64 numpy."""

    name: str
    kind: str          # "dbm" or the checkpoint's arch
    source: str        # the DBM parameter spec or the checkpoint path
    parameters: int    # learnable parameters (0 for the DBM)
    predict: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def dbm_params(spec: str) -> DBMParams:
    """DBM parameters from a vehicle preset, a YAML path or ``plant:<terrain>`` (the controller's ``sysid``)."""
    try:
        return plant.dbm_params_for(spec)
    except ValueError as exc:
        raise ValueError(f"--dbm {spec!r}: {exc}") from exc


def dbm_predictor(spec: str | DBMParams, *, dt: float = DT, name: str = "dbm") -> Predictor:
    """The DBM in float64 (``DBMDynamics``: wheel speed from the history, then RK4 under the actions)."""
    params = dbm_params(spec) if isinstance(spec, str) else spec
    dyn = DBMDynamics(params, dtype=torch.float64, dt=dt)

    def predict(hs: np.ndarray, ha: np.ndarray, cur: np.ndarray, actions: np.ndarray) -> np.ndarray:
        # a history of rows has a wheel-speed estimate (None only without one)
        v_w = np.array([float(dyn.wheel_speed(History(torch.from_numpy(s), torch.from_numpy(a))))  # type: ignore[arg-type]
                        for s, a in zip(hs, ha)])
        x0 = dbm.from_state13(cur, v_w)
        return np.asarray(dbm.to_state13(dbm.rollout(x0, actions, dyn.params, dt)), dtype=np.float64)

    return Predictor(name, "dbm", spec if isinstance(spec, str) else "params", 0, predict)


def fkd_predictor(model: KinodynamicModel, *, name: str, source: str = "",
                  device: str | torch.device = "cpu") -> Predictor:
    """A forward model (arch optcar, anycar or nocontext): encode the last ``M_k`` history steps, roll out."""
    if not isinstance(model, FKD):
        raise ValueError(f"{source or name}: arch {model.config.arch!r} predicts commands, not states; "
                         "replay compares forward models (optcar, anycar, nocontext)")
    dev = torch.device(device)
    model = model.to(dev).eval()
    m = model.config.history

    @torch.no_grad()
    def predict(hs: np.ndarray, ha: np.ndarray, cur: np.ndarray, actions: np.ndarray) -> np.ndarray:
        f: TensorOptions = dict(device=dev, dtype=torch.float32)
        current = torch.as_tensor(cur, **f)
        c = model.encode(torch.as_tensor(hs[:, -m:], **f), torch.as_tensor(ha[:, -m:], **f), current)
        pred = model.rollout(current, torch.as_tensor(actions, **f), c)
        positions, quaternions = to_world(pred, current)
        return torch.cat([positions, quaternions], -1).to("cpu", torch.float64).numpy()

    return Predictor(name, model.config.arch, source, parameter_count(model), predict)


def sample_instants(segments: Sequence[Segment], *, history: int, horizon: int, stride: int,
                    offset: int = 0) -> list[Instant]:
    """Every ``stride``-th instant ``t = M + offset, ...`` with ``t + N <= n - 1`` of each segment."""
    out = []
    for i, seg in enumerate(segments):
        n = len(seg.states)
        for t in range(history + offset, n - horizon, stride):
            out.append(Instant(i, t, float(seg.stamps[t])))
    return out


def _gather(segments: Sequence[Segment], instants: Sequence[Instant], m: int, n: int):
    hs = np.stack([segments[i].states[t - m:t] for i, t, _ in instants]).astype(np.float64)
    ha = np.stack([segments[i].actions[t - m:t] for i, t, _ in instants]).astype(np.float64)
    cur = np.stack([segments[i].states[t] for i, t, _ in instants]).astype(np.float64)
    fa = np.stack([segments[i].actions[t:t + n] for i, t, _ in instants]).astype(np.float64)
    fs = np.stack([segments[i].states[t + 1:t + n + 1] for i, t, _ in instants]).astype(np.float64)
    return hs, ha, cur, fa, fs


def _errors(pred: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(e_pos (B, N), e_yaw (B, N))`` of predicted against recorded world poses (``metrics``' per-step errors)."""
    e_pos = metrics.position_errors(pred[..., :3], true[..., :3])
    e_yaw = metrics.yaw_errors(yaw_from_quat(pred[..., 3:7]), yaw_from_quat(true[..., QUAT]))
    return e_pos, e_yaw


def _group(per: dict[str, np.ndarray], mask: np.ndarray) -> Summary:
    count = int(mask.sum())
    return {"count": count, **{k: (float(v[mask].mean()) if count else math.nan) for k, v in per.items()}}


def evaluate_predictions(segments: Sequence[Segment], predictors: Sequence[Predictor],
                         config: ReplayConfig = ReplayConfig(), *,
                         show_progress: bool = False) -> tuple[Summary, dict[str, np.ndarray]]:
    """Open-loop errors of each predictor on the same instants (module docstring).

    Returns ``(summary, predictions)``: the summary has the instant selection and ``checkpoints`` (one
    entry per predictor, the layout of ``eval.open_loop.evaluate_models`` with the time blocks under
    ``labels["time"]``, plus ``curve_pos``/``curve_yaw``, the mean error at each step ``k = 1..N``);
    ``predictions`` maps each name to its world poses ``(B, N, 7)`` and ``"_true"`` to the recorded ones.
    """
    if not predictors:
        raise ValueError("replay: no models to evaluate")
    m, n = config.history, config.horizon
    horizons = metrics.fitting_horizons(config.horizons, n)
    instants = sample_instants(segments, history=m, horizon=n, stride=config.stride)
    if not instants:
        longest = max((len(s.states) for s in segments), default=0)
        raise ReplayError(f"no instant with a full history of {m} steps and {n} future steps "
                          f"(longest segment: {longest} steps)")
    edges = [float(e) for e in config.speed_bins]
    t0 = min(float(s.stamps[0]) for s in segments)
    block = np.floor((np.array([s for _, _, s in instants]) - t0) / config.block_seconds).astype(np.int64)
    blocks = np.unique(block)
    block_names = [f"{b * config.block_seconds:g}-{(b + 1) * config.block_seconds:g} s" for b in blocks]
    started = time.perf_counter()
    speeds, true_all = [], []
    preds: dict[str, list[np.ndarray]] = {p.name: [] for p in predictors}
    pos_err: dict[str, list[np.ndarray]] = {p.name: [] for p in predictors}
    yaw_err: dict[str, list[np.ndarray]] = {p.name: [] for p in predictors}
    bar = progress(total=len(instants) * len(predictors), desc="replay open-loop", unit="prediction",
                   disable=not show_progress)
    for lo in range(0, len(instants), config.batch_size):
        hs, ha, cur, fa, fs = _gather(segments, instants[lo:lo + config.batch_size], m, n)
        speeds.append(np.hypot(cur[:, VX], cur[:, VY]))
        true_all.append(np.concatenate([fs[..., :3], fs[..., QUAT]], -1))
        for p in predictors:
            out = np.asarray(p.predict(hs, ha, cur, fa), dtype=np.float64)
            if out.shape[:2] != (len(cur), n) or out.shape[-1] < 7:
                raise ValueError(f"model {p.name}: predicted shape {out.shape}, expected ({len(cur)}, {n}, >= 7)")
            out = out[..., :7]
            e_pos, e_yaw = _errors(out, fs)
            preds[p.name].append(out)
            pos_err[p.name].append(e_pos)
            yaw_err[p.name].append(e_yaw)
            bar.update(len(cur))
    bar.close()
    speed = np.concatenate(speeds)
    results = []
    for p in predictors:
        e_pos, e_yaw = np.concatenate(pos_err[p.name]), np.concatenate(yaw_err[p.name])
        per = metrics.horizon_errors(e_pos, e_yaw, horizons)
        everything = np.ones(len(speed), dtype=bool)
        results.append({
            "name": p.name, "arch": p.kind, "source": p.source, "parameters": p.parameters,
            "history": m, "horizon": n, "horizons": list(horizons),
            "overall": _group(per, everything),
            "speed_bins": [{"low": lo_, "high": hi, **_group(per, (speed >= lo_) & (speed < hi))}
                           for lo_, hi in zip(edges, edges[1:])],
            "labels": {_TIME_LABEL: {name: _group(per, block == b) for name, b in zip(block_names, blocks)}},
            "curve_pos": e_pos.mean(0).tolist(), "curve_yaw": e_yaw.mean(0).tolist(),
            "finite": bool(np.all(np.isfinite(e_pos)) and np.all(np.isfinite(e_yaw))),
        })
    seconds = time.perf_counter() - started
    summary = {
        "segments": len(segments), "trajectories": len(segments), "windows": len(instants),
        "instants": len(instants), "history": m, "horizon": n, "stride": config.stride, "horizons": list(horizons),
        "speed_bins": edges, "block_seconds": config.block_seconds, "labels": [_TIME_LABEL], "split": "recorded",
        "device": str(config.device), "seconds": seconds, "checkpoints": results,
        "instant_list": [[i, t, s] for i, t, s in instants],
    }
    predictions = {name: np.concatenate(v) for name, v in preds.items()}
    predictions["_true"] = np.concatenate(true_all)
    return summary, predictions


def evaluate_commands(segments: Sequence[Segment], runtime: ControllerRuntime, config: ReplayConfig = ReplayConfig(),
                      *, history: int | None = None, show_progress: bool = False) -> Summary:
    """The controller's would-be commands against the recorded ones (module docstring).

    ``runtime`` is a ``ControllerRuntime`` (or anything with its ``reset()`` and ``step(...)``).
    """
    m = config.history if history is None else history
    w = config.warm_steps
    instants = sample_instants(segments, history=m, horizon=config.horizon, stride=config.command_stride,
                               offset=w - 1)
    levels: dict[str, int] = {}
    dv, ds, rows = [], [], []
    bar = progress(instants, desc="replay commands", unit="instant", disable=not show_progress)
    for i, t, stamp in bar:
        seg = segments[i]
        runtime.reset()
        out = None
        for tt in range(t - w + 1, t + 1):
            out = runtime.step(states=seg.states[tt - m:tt], actions=seg.actions[tt - m:tt],
                               current_state=seg.states[tt])
        assert out is not None
        level = getattr(out.level, "name", str(out.level))
        levels[level] = levels.get(level, 0) + 1
        recorded = np.asarray(seg.actions[t], dtype=np.float64)
        action = np.asarray(out.action, dtype=np.float64)
        row = {"segment": i, "step": t, "stamp": stamp, "level": level, "v_cmd": float(action[0]),
               "steer": float(action[1]), "recorded_v_cmd": float(recorded[0]),
               "recorded_steer": float(recorded[1])}
        if level == "OK":
            dv.append(abs(action[0] - recorded[0]))
            ds.append(abs(action[1] - recorded[1]))
        else:
            row["message"] = out.message
        rows.append(row)
    return {
        "controller": getattr(runtime, "model_name", type(runtime).__name__), "samples": config.samples,
        "warm_steps": w, "command_stride": config.command_stride, "instants": len(instants), "ok": len(dv),
        "levels": levels,
        "mae_v_cmd": float(np.mean(dv)) if dv else math.nan, "mae_steer": float(np.mean(ds)) if ds else math.nan,
        "steps": rows,
    }


def _controller(config: ReplayConfig, *, model: str, sysid: str, controller_config: str | Path | None,
                reference: np.ndarray | None):
    from ..stack.controller import ControllerConfig, ControllerRuntime, load_controller_config

    base = load_controller_config(controller_config) if controller_config is not None else ControllerConfig()
    cfg = dataclasses.replace(base, model=model, sysid=sysid, device=config.device,
                              mppi=dataclasses.replace(base.mppi, samples=config.samples))
    runtime = ControllerRuntime(cfg)
    if reference is not None:
        runtime.set_reference_points(reference)
    return runtime


def replay_segments(segments: Sequence[Segment], *, checkpoints: Sequence[str | Path] = (), dbm: str = "target",
                    config: ReplayConfig = ReplayConfig(), controller_config: str | Path | None = None,
                    reference: np.ndarray | None = None, out_dir: str | Path | None = None,
                    header: Summary | None = None, show_progress: bool = False) -> Summary:
    """Open-loop errors of ``checkpoints`` and the DBM, and the would-be commands, along ``segments``.

    ``segments`` have ``stamps (n,)``, ``states (n, 13)`` and ``actions (n, 2)`` on the ``dt`` grid
    (``data.from_bag.Segment``). ``reference (k, 2)`` is the path the controller tracks (default: its
    configured figure-8). ``header`` fields go first in the summary. With ``out_dir`` the plots,
    ``report.md`` and ``summary.json`` are written there.
    """
    paths = [Path(p) for p in checkpoints]
    loaded = [load_checkpoint(p, map_location=config.device) for p in paths]
    m = max([config.history, *(net.config.history for net, _ in loaded)])
    for p, (net, _) in zip(paths, loaded):
        if net.config.horizon < config.horizon:
            raise ValueError(f"{p}: the model predicts {net.config.horizon} steps, fewer than the replay "
                             f"horizon ({config.horizon})")
        if abs(net.config.dt - config.dt) > 1e-9:
            raise ValueError(f"{p}: the model's dt ({net.config.dt} s) differs from the replay dt ({config.dt} s)")
    config = dataclasses.replace(config, history=m)
    stems = [p.stem for p in paths]
    names = [s if stems.count(s) == 1 and not s.startswith("dbm") else str(p) for s, p in zip(stems, paths)]
    predictors = [fkd_predictor(net, name=name, source=str(p), device=config.device)
                  for name, p, (net, _) in zip(names, paths, loaded)]
    predictors.append(dbm_predictor(dbm, dt=config.dt, name=f"dbm ({dbm})"))
    started = time.perf_counter()
    result, predictions = evaluate_predictions(segments, predictors, config, show_progress=show_progress)
    summary: Summary = {"command": "replay", **(header or {}), "dbm": dbm, **result}
    if config.commands:
        runtime = _controller(config, model=str(paths[0]) if paths else "dbm", sysid=dbm,
                              controller_config=controller_config, reference=reference)
        summary["commands"] = evaluate_commands(segments, runtime, config, history=m, show_progress=show_progress)
    else:
        summary["commands"] = None
    summary["seconds"] = time.perf_counter() - started
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        summary["plots"] = {"errors": str(plot_errors(summary, out / "errors.png")),
                            "birdseye": str(plot_birdseye(segments, summary, predictions, out / "birdseye.png",
                                                          count=config.rollout_instants))}
        summary["report"] = str(out / "report.md")
        summary["summary_json"] = str(out / "summary.json")
        (out / "report.md").write_text(format_markdown(summary))
        with open(out / "summary.json", "w") as f:
            emit(summary, as_json=True, stream=f)
    return summary


def _read_reference(bag_path: Path, topic: str = "/optcar/reference") -> np.ndarray | None:
    """The last reference path recorded in the bag (points ``(k, 2)``), or None when there is none."""
    from ..bags import open_bag

    with open_bag(bag_path) as bag:
        if topic not in bag.topics or bag.topics[topic].count == 0:
            return None
        last = None
        for _, msg in bag.messages(topic, msgtype="nav_msgs/msg/Path"):
            last = msg
    if last is None:
        return None
    pts = np.array([[p.pose.position.x, p.pose.position.y] for p in last.poses], dtype=np.float64)
    return pts if len(pts) >= 2 else None


def replay_bag(bag: str | Path, *, checkpoints: Sequence[str | Path] = (), dbm: str | None = None,
               terrain: str | None = None, config: ReplayConfig = ReplayConfig(),
               controller_config: str | Path | None = None, out_dir: str | Path | None = None,
               show_progress: bool = False) -> Summary:
    """``replay_segments`` on the segments of ``bag`` (``bag_to_segments`` with this ``M`` and ``N``).

    ``dbm`` defaults to ``plant:<terrain>`` with a ``terrain``, else ``"target"``. Raises ``ReplayError``
    naming the bag when it yields no usable segment (the conversion's dropped reasons in the message).
    """
    from ..data.from_bag import ToDatasetConfig, bag_to_segments

    bag = Path(bag)
    spec = dbm if dbm is not None else (f"{_PLANT}{terrain}" if terrain else "target")
    dbm_params(spec)  # a bad spec fails before the bag is read
    m = max([config.history, *(load_checkpoint(p)[0].config.history for p in checkpoints)])
    need = m + config.horizon + 1
    # steps = M + N + 1: keep every segment that holds one instant (the corpus default T is longer).
    segments, report = bag_to_segments(bag, ToDatasetConfig(dt=config.dt, history=m, horizon=config.horizon,
                                                            steps=need))
    usable = [s for s in segments if len(s.states) >= need]
    if not usable:
        dropped = getattr(report, "dropped", [])
        why = "; ".join(f"{d.reason} ({d.steps} steps)" for d in dropped[:8]) or "nothing was kept"
        problems = "; ".join(getattr(report, "problems", [])[:4])
        raise ReplayError(f"bag {bag}: no usable segment of at least {need} steps (history {m} + horizon "
                          f"{config.horizon} + 1): {why}" + (f"; problems: {problems}" if problems else ""))
    header = {"bag": str(bag), "data": str(bag), "conversion": report.as_dict()}
    reference = _read_reference(bag) if config.commands else None
    return replay_segments(usable, checkpoints=checkpoints, dbm=spec, config=config,
                           controller_config=controller_config, reference=reference, out_dir=out_dir,
                           header=header, show_progress=show_progress)


# --- report -------------------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_errors(summary: Summary, path: str | Path) -> Path:
    """Mean position and yaw error against the step of the horizon, one line per model."""
    plt = _plt()
    path = Path(path)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    steps = np.arange(1, summary["horizon"] + 1)
    for r in summary["checkpoints"]:
        axes[0].plot(steps, r["curve_pos"], lw=1.5, label=r["name"])
        axes[1].plot(steps, r["curve_yaw"], lw=1.5, label=r["name"])
    for ax, unit in zip(axes, ("position error [m]", "yaw error [rad]")):
        ax.set_xlabel(f"step of the horizon ({DT:g} s)")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"open-loop errors along the recorded drive, {summary['instants']:,} instants")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_birdseye(segments: Sequence[Segment], summary: Summary, predictions: dict[str, np.ndarray],
                  path: str | Path, *, count: int = 4) -> Path:
    """The recorded drive with each model's predicted rollout at ``count`` evenly spaced instants."""
    plt = _plt()
    path = Path(path)
    fig, ax = plt.subplots(figsize=(8, 6))
    for i, seg in enumerate(segments):
        ax.plot(seg.states[:, PX], seg.states[:, PY], color="0.6", lw=1, label="recorded" if i == 0 else None)
    b = len(predictions["_true"])
    chosen = np.unique(np.round(np.linspace(0, b - 1, count)).astype(int)) if count and b else np.array([], int)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    names = [r["name"] for r in summary["checkpoints"]]
    for j, k in enumerate(chosen):
        true = predictions["_true"][k]
        ax.plot(true[:, 0], true[:, 1], "k-", lw=2.2, label="recorded future" if j == 0 else None)
        ax.plot(true[0, 0], true[0, 1], "ko", ms=3)
        for c, name in enumerate(names):
            p = predictions[name][k]
            ax.plot(p[:, 0], p[:, 1], "-", color=colors[c % len(colors)], lw=1.2, label=name if j == 0 else None)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"recorded drive and {summary['horizon']}-step rollouts at {len(chosen)} instants")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _families(result: Summary) -> list[str]:
    return list(dict.fromkeys(k.rsplit("_", 1)[0] for k in result["overall"] if k != "count"))


def format_markdown(summary: Summary) -> str:
    """``report.md``: the selection, the error tables by horizon, speed bin and time block, the commands, the plots."""
    results = summary["checkpoints"]
    horizons = summary["horizons"]
    last = horizons[-1]
    lines = [f"# Replay of {summary.get('bag', 'recorded segments')}", "",
             f"{summary['instants']:,} instants (every {summary['stride']} steps with a full history of "
             f"{summary['history']} steps) in {summary['segments']} segments; horizon {summary['horizon']} steps "
             f"of {DT:g} s; DBM parameters `{summary['dbm']}`.", ""]
    conv = summary.get("conversion") or {}
    if conv.get("dropped") or conv.get("problems"):
        lines += ["Conversion: " + f"{len(conv.get('kept', []))} segments kept, {len(conv.get('dropped', []))} "
                  f"dropped; problems: {'; '.join(map(str, conv.get('problems', []))) or 'none'}.", ""]
    lines += ["## Open-loop errors by horizon", ""]
    rows = [{"model": r["name"], "metric": f, **{f"h={h}": r["overall"][f"{f}_{h}"] for h in horizons}}
            for r in results for f in _families(r)]
    lines += [markdown_table(rows, ["model", "metric", *(f"h={h}" for h in horizons)]), ""]
    bins = results[0]["speed_bins"]
    names = [speed_bin_name(b["low"], b["high"]) for b in bins]
    lines += [f"## By speed of the current state (h={last})", ""]
    rows = [{"model": "", "metric": "instants", **{n: b["count"] for n, b in zip(names, bins)}}]
    rows += [{"model": r["name"], "metric": f"{f}_{last}",
              **{n: b[f"{f}_{last}"] for n, b in zip(names, r["speed_bins"])}}
             for r in results for f in ("ade_pos", "ade_yaw")]
    lines += [markdown_table(rows, ["model", "metric", *names]), ""]
    blocks = list(results[0]["labels"][_TIME_LABEL])
    lines += [f"## By time block of {summary['block_seconds']:g} s (h={last})", ""]
    rows = [{"model": "", "metric": "instants", **{b: results[0]["labels"][_TIME_LABEL][b]["count"] for b in blocks}}]
    rows += [{"model": r["name"], "metric": f"{f}_{last}",
              **{b: r["labels"][_TIME_LABEL][b][f"{f}_{last}"] for b in blocks}}
             for r in results for f in ("ade_pos", "ade_yaw")]
    lines += [markdown_table(rows, ["model", "metric", *blocks]), ""]
    cmd = summary.get("commands")
    lines += ["## Would-be commands", ""]
    if cmd is None:
        lines += ["Not run.", ""]
    else:
        lines += [f"Controller `{cmd['controller']}` with K = {cmd['samples']} samples, reset and stepped "
                  f"{cmd['warm_steps']} times up to each of {cmd['instants']} instants; levels {cmd['levels']}.", "",
                  markdown_table([{"instants driven": cmd["ok"], "mean abs v_cmd diff [m/s]": cmd["mae_v_cmd"],
                              "mean abs steer diff [rad]": cmd["mae_steer"]}],
                            ["instants driven", "mean abs v_cmd diff [m/s]", "mean abs steer diff [rad]"]), ""]
    plots = summary.get("plots") or {}
    if plots:
        lines += ["## Plots", ""]
        for key, title in (("errors", "Error against horizon"), ("birdseye", "Bird's-eye view")):
            if key in plots:
                lines += [f"![{title}]({Path(plots[key]).name})", ""]
    return "\n".join(lines)
