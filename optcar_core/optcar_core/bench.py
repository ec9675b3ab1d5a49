"""Benchmarks behind ``optcar bench``: throughput of the batched dynamics step.

A figure is "vehicle-steps per second": the batch size times the number of ``step`` calls per
second, each call advancing every vehicle in the batch by one control period (dt = 0.02 s).
Each configuration is timed in repeats of at least ``min_seconds``; the best repeat counts (the
least disturbed by other work on a shared machine). Results belong in docs/benchmarks.md together
with the command and the hardware, which ``hardware()`` describes.
"""

from __future__ import annotations

import os
import platform
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import torch

from .defaults import DT, HORIZON
from .dynamics import dbm, plant
from .dynamics.terrain import load_terrain
from .summary import Summary, progress

__all__ = ["DynamicsResult", "hardware", "time_step", "bench_dynamics", "bench_train", "bench_mppi", "bench_bag"]


@dataclass(frozen=True)
class DynamicsResult:
    model: str
    backend: str
    dtype: str
    batch: int
    calls: int
    us_per_call: float
    vehicle_steps_per_s: float


def hardware() -> dict[str, object]:
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info: dict[str, object] = {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                               "python": platform.python_version(), "numpy": np.__version__,
                               "torch": torch.__version__}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def time_step(fn: Callable[[], object], *, min_seconds: float, repeats: int,
              sync: Callable[[], None]) -> tuple[int, float]:
    """Best seconds per call of ``fn`` over ``repeats`` repeats of at least ``min_seconds`` each."""
    for _ in range(3):
        fn()
    sync()
    best = float("inf")
    total_calls = 0
    for _ in range(repeats):
        calls, start = 0, time.perf_counter()
        while True:
            fn()
            calls += 1
            if calls % 4 == 0:
                sync()
                elapsed = time.perf_counter() - start
                if elapsed >= min_seconds:
                    break
        total_calls += calls
        best = min(best, elapsed / calls)
    return total_calls, best


def _random_motion(batch: int):
    """Vehicles spread over the operating range: moving at 0.5-6 m/s, random commands."""
    rng = np.random.default_rng(0)
    motion = dict(px=rng.normal(0, 5, batch), py=rng.normal(0, 5, batch), yaw=rng.uniform(-3, 3, batch),
                  v_long=rng.uniform(0.5, 6, batch), v_lat=rng.normal(0, 0.3, batch),
                  yaw_rate=rng.normal(0, 0.5, batch))
    u = np.stack([rng.uniform(-2, 8, batch), rng.uniform(-0.41, 0.41, batch)], -1)
    return motion, u


def _as_backend(a: np.ndarray, backend: str, dtype: str, device: str):
    if backend == "torch":
        return torch.as_tensor(a, dtype=getattr(torch, dtype), device=device)
    return a.astype(dtype)


def _dbm_case(batch: int, backend: str, dtype: str, device: str):
    motion, u = _random_motion(batch)
    x = np.stack([*motion.values(), motion["v_long"]], -1)
    x, u = _as_backend(x, backend, dtype, device), _as_backend(u, backend, dtype, device)
    params = dbm.load_params("target").as_arrays(x)
    state = {"x": x}

    def fn():
        state["x"] = dbm.step(state["x"], u, params, DT)

    return fn


def _plant_case(batch: int, backend: str, dtype: str, device: str, terrain: str = "road"):
    motion, u = _random_motion(batch)
    vehicle = plant.PlantParams()
    x = plant.initial_state(vehicle, (batch,), **motion)
    x, u = _as_backend(x, backend, dtype, device), _as_backend(u, backend, dtype, device)
    world = load_terrain(terrain)
    state = {"x": x}

    def fn():
        state["x"] = plant.step(state["x"], u, vehicle, world, DT)

    return fn


CASES: dict[str, Callable] = {"dbm": _dbm_case, "plant": _plant_case}


def bench_dynamics(*, models, backends, batches, dtype="float32", device="cpu", min_seconds=0.5,
                   repeats=3) -> list[DynamicsResult]:
    results = []
    configs = [(m, b, n) for m in models for b in backends for n in batches]
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for model, backend, batch in progress(configs, desc="bench dynamics", unit="config"):
        fn = CASES[model](batch, backend, dtype, device)
        calls, seconds = time_step(fn, min_seconds=min_seconds, repeats=repeats,
                                   sync=sync if backend == "torch" else (lambda: None))
        results.append(DynamicsResult(model, backend if backend == "numpy" else f"torch-{device}", dtype, batch,
                                      calls, seconds * 1e6, batch / seconds))
    return results


def _synthetic_windows(batch: int, history: int, horizon: int, device: torch.device):
    """Random windows with valid unit quaternions and their true targets (no data loading)."""
    from .data.windows import Window, window_targets

    g = torch.Generator(device="cpu").manual_seed(0)
    states = torch.randn(batch, history + horizon + 1, 13, generator=g)
    states[..., 3:7] = torch.nn.functional.normalize(states[..., 3:7], dim=-1)
    actions = torch.randn(batch, history + horizon, 2, generator=g)
    states, actions = states.to(device), actions.to(device)
    current, future = states[:, history], states[:, history + 1:]
    dp, dq = window_targets(current, future)
    idx = torch.zeros(batch, dtype=torch.int64, device=device)
    return Window(states[:, :history], actions[:, :history], current, actions[:, history:], future, dp, dq, idx, idx)


def bench_train(*, arch: str, batch: int, steps: int, device: str, data: str | None, compile_model: bool,
                bf16: bool = True, compile_mode: str = "default", profile: str | None = None) -> dict[str, object]:
    """Training windows/s at ``batch``: the bare model step on synthetic tensors, and the whole
    trainer step (windows cut from the corpus at ``data``, GPU-resident when it fits) in the same run.
    ``profile``: write the op table of ``PROFILE_STEPS`` bare steps there."""
    from .data.store import open_corpus
    from .data.windows import ResidentCorpus, ResidentWindowSampler, WindowIndex, WindowSampler
    from .models.fkd import FKDConfig, build_model, parameter_count
    from .train import TrainConfig, window_loss

    dev = torch.device(device)
    cfg = TrainConfig(model=FKDConfig(arch=arch), batch_size=batch)
    model = build_model(cfg.model).to(dev).train()
    net = torch.compile(model, mode=compile_mode) if compile_model else model
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-2, fused=dev.type == "cuda")
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16 and dev.type == "cuda")
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)

    def train_step(w) -> None:
        with autocast:
            loss = window_loss(net, arch, w, cfg)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()

    def timed(batches) -> float:
        warm = 3 if not compile_model else 5
        start: float | None = None
        for k, w in enumerate(batches):
            if k == warm:
                sync()
                start = time.perf_counter()
            train_step(w)
            if k == warm + steps - 1:
                break
        sync()
        assert start is not None  # batches held more than the warm-up
        return steps * batch / (time.perf_counter() - start)

    synthetic = _synthetic_windows(batch, cfg.model.history, cfg.model.horizon, dev)
    result: Summary = {"benchmark": "train", "arch": arch, "batch": batch, "steps": steps,
                       "device": str(dev), "compile": compile_mode if compile_model else False,
                       "bf16": bf16 and dev.type == "cuda",
                       "parameters": parameter_count(model), "hardware": hardware()}
    result["bare_windows_per_s"] = timed(iter(lambda: synthetic, None))
    if profile is not None:
        result["profile"] = _profile_steps(lambda: train_step(synthetic), dev, profile)
    if data is not None:
        corpus = open_corpus(data)
        index = WindowIndex(corpus, history=cfg.model.history, horizon=cfg.model.horizon)
        resident = ResidentCorpus.fits(corpus, dev) if dev.type == "cuda" else False
        sampler: WindowSampler
        if resident:
            sampler = ResidentWindowSampler(ResidentCorpus(corpus, dev), index, batch_size=batch, drop_last=True)
        else:
            sampler = WindowSampler(corpus, index, batch_size=batch, drop_last=True, device=dev, prefetch=2)
        needed = steps + 5
        if len(sampler) < needed:
            raise ValueError(f"{data}: {len(sampler)} batches of {batch} windows, the benchmark needs {needed}")
        result["data_path"] = "resident" if resident else "memory-mapped"
        result["trainer_windows_per_s"] = timed(iter(sampler))
        result["trainer_over_bare"] = result["trainer_windows_per_s"] / result["bare_windows_per_s"]
    return result


def bench_bag(*, seconds: float, rate_hz: float, workdir: str) -> dict[str, object]:
    """Bag -> corpus conversion speed: write ``seconds`` of odometry at ``rate_hz`` (with 0.5 ms
    stamp jitter, a circle at 3 m/s) and commands at 50 Hz into an MCAP bag, then time
    ``bags_to_dataset`` on it. The figure is hours of odometry converted per minute."""
    import shutil
    from pathlib import Path as FilePath

    from .bags import BagWriter, command_msg, odometry_msg
    from .data.from_bag import bags_to_dataset

    root = FilePath(workdir)
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    n = int(seconds * rate_hz)
    rng = np.random.default_rng(0)
    stamps = 1000.0 + np.arange(n) / rate_hz + rng.uniform(-5e-4, 5e-4, n)
    every = max(1, int(round(rate_hz * DT)))  # commands at the control rate
    start = time.perf_counter()
    with BagWriter(root / "bag") as writer:
        for i in progress(range(n), desc="write bag", unit="msg"):
            t = float(stamps[i])
            yaw = 0.2 * t
            state = (3.0 * t, 0.0, 0.0, 0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2), 3.0 * np.cos(yaw),
                     -3.0 * np.sin(yaw), 0.0, 0.0, 0.0, 0.2)
            writer.add("/odom", "nav_msgs/msg/Odometry", int(t * 1e9), odometry_msg(t, state))
            if i % every == 0:
                writer.add("/optcar/cmd", "sensor_msgs/msg/JointState", int(t * 1e9), command_msg(t, 3.0, 0.1))
    written = time.perf_counter() - start
    start = time.perf_counter()
    summary = bags_to_dataset([root / "bag"], root / "corpus", terrain="road", show_progress=False)
    convert = time.perf_counter() - start
    shutil.rmtree(root)
    return {"benchmark": "bag", "odometry_seconds": seconds, "rate_hz": rate_hz, "write_s": written,
            "convert_s": convert, "hours_per_minute": seconds / 3600.0 / (convert / 60.0),
            "trajectories": summary.get("trajectories"), "windows": summary.get("windows"), "hardware": hardware()}


def _percentiles(samples_ms: list[float]) -> tuple[float, float]:
    a = np.asarray(samples_ms)
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def _bare_transformer(config: Any, device: torch.device, dtype: torch.dtype) -> Callable[[torch.Tensor], torch.Tensor]:
    """The issue's yardstick: a plain causal transformer of the decoder's size (``decoder_layers`` blocks of
    width ``d_model``, ``heads`` heads, feed-forward ``ff``), eager, without the FKD's embeddings, FiLM,
    head or integration."""
    layer = torch.nn.TransformerEncoderLayer(config.d_model, config.heads, config.ff, dropout=0.0, batch_first=True,
                                             norm_first=True)
    net = torch.nn.TransformerEncoder(layer, config.decoder_layers, enable_nested_tensor=False).to(device, dtype).eval()
    mask = torch.nn.Transformer.generate_square_subsequent_mask(config.horizon, device=device, dtype=dtype)

    def forward(tokens: torch.Tensor) -> torch.Tensor:
        n = tokens.shape[1]
        return net(tokens, mask=mask[:n, :n], is_causal=True)
    return forward


PROFILE_STEPS = 20


def _profile_steps(step: Callable[[], object], device: torch.device, path: str) -> dict[str, object]:
    """``PROFILE_STEPS`` steps under torch.profiler: the op table at ``path`` and a per-step summary."""
    from torch.profiler import ProfilerActivity, profile

    cuda = device.type == "cuda"
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=activities) as prof:
        for _ in range(PROFILE_STEPS):
            step()
        if cuda:
            torch.cuda.synchronize(device)
    events = prof.key_averages()
    key = "self_device_time_total" if cuda else "self_cpu_time_total"
    with open(path, "w") as f:
        f.write(events.table(sort_by=key, row_limit=60))
    if cuda:  # device kernels only: what a CUDA graph replays
        kernels = [e for e in prof.events() if getattr(e, "device_type", None) == torch.autograd.DeviceType.CUDA]
        per_step = len(kernels) / PROFILE_STEPS
        ordered = sorted(kernels, key=lambda e: e.time_range.start)
        last = ordered[len(ordered) - round(per_step):]
        with open(f"{path}.kernels.txt", "w") as f:  # the last step's kernels in order, to see what to fuse
            f.writelines(f"{e.time_range.start - last[0].time_range.start:9.1f} us  "
                         f"{e.time_range.elapsed_us():7.1f} us  {e.name}\n" for e in last)
    else:
        per_step = sum(e.count for e in events) / PROFILE_STEPS
    top = sorted(events, key=lambda e: getattr(e, key), reverse=True)[:10]
    return {"path": path, "steps": PROFILE_STEPS, ("kernels_per_step" if cuda else "ops_per_step"): per_step,
            "top": [{"name": e.key, "calls_per_step": e.count / PROFILE_STEPS,
                     "ms_per_step": getattr(e, key) / 1e3 / PROFILE_STEPS} for e in top]}


def bench_mppi(*, model: str, device: str, samples: int, horizon: int, steps: int = 200,
               checkpoint: str | None = None, warmup: int = 10, compile_model: bool = False,
               cuda_graph: bool = False, bf16: bool = False, profile: str | None = None,
               plan_rollout: bool = True, kernel: bool | None = None,
               sample_chunk: int | None = None, attention: str = "auto",
               selection: str = "weighted") -> dict[str, object]:
    """Latency of whole MPPI steps (sampling, rollout, cost, update, reading the action back) and,
    interleaved with them (one of each per round), of the yardsticks: the bare rollout-model forward
    for the same K x N batch (eager, fp32; and replayed from a CUDA graph when ``cuda_graph``) and,
    for the FKD models, the issue's bare transformer. ``step_over_bare_transformer_paired_p50`` is
    the median of the per-round ratios.

    ``compile_model`` compiles the rollout model, the cost and MPPI's own math; ``cuda_graph``
    captures the whole step (CUDA); ``bf16`` runs an FKD network under bf16 autocast (CUDA, or a CPU
    with bf16 matrix units such as AMX).  ``profile`` (a path) runs ``PROFILE_STEPS`` more steps under
    ``torch.profiler`` after the timing and writes its op table there; the summary gets the ops
    (device kernels on CUDA) per step and the ten that take the most time. ``kernel`` is
    ``DBMDynamics``' choice of the fused Triton rollout (None: wherever it runs, i.e. on CUDA).
    ``sample_chunk`` is ``FKDDynamics``' samples per network pass (None: its per-device default), and
    ``attention`` its attention kernel (the eager yardstick keeps torch's choice). ``selection`` is
    ``MPPIConfig.selection`` (the weighted mean of the samples, or the lowest-cost sample).

    The controller comes from ``stack.builder.build_controller``, as the ``mppi_controller`` node's does
    (the DBM with the target preset's parameters, or the FKD model), so the step timed is the runtime's
    step: its reset plan, its command stage. ``compile_model`` compiles its cost as well
    (``ControllerSpec.compile_cost``), which the runtime leaves eager.
    """
    from .control.cost import TrackingCostConfig
    from .control.mppi import MPPIConfig
    from .control.rollout_models import DBMDynamics, Dynamics, FKDDynamics, History
    from .models.fkd import FKDConfig, build_model
    from .reference import ROAD_AMPLITUDE, ReferencePath
    from .stack.builder import ControllerSpec, build_controller, resolve_device

    dev, dtype = resolve_device(device, label="optcar bench mppi: --device"), torch.float32
    began = time.perf_counter()
    if cuda_graph and dev.type != "cuda":
        raise ValueError("optcar bench mppi: --cuda-graph needs a CUDA device")
    if bf16 and model == "dbm":
        raise ValueError("optcar bench mppi: --bf16 is for the FKD models; the DBM runs in float32")
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    path = ReferencePath.figure8(amplitude=ROAD_AMPLITUDE)
    start = path.start_pose()
    state = torch.tensor(dbm.to_state13(np.array([start.x, start.y, start.yaw, 3.0, 0.0, 0.0, 3.0])), dtype=dtype,
                         device=dev)
    net = None
    if model == "dbm":
        source = "target DBM"
    elif checkpoint:
        source = checkpoint
    else:
        torch.manual_seed(0)
        net = build_model(FKDConfig(arch=model, horizon=max(horizon, HORIZON)))
        source = "randomly initialised"
    # The controller as the mppi_controller node builds it (stack.builder), with the cost compiled too.
    spec = ControllerSpec(model=checkpoint or model, arch=None if model == "dbm" else model, sysid="target",
                          device=str(dev), compile=compile_model, compile_cost=compile_model, bf16=bf16, kernel=kernel,
                          sample_chunk=sample_chunk, attention=attention,
                          mppi=MPPIConfig(samples=samples, horizon=horizon, compile=compile_model,
                                          cuda_graph=cuda_graph, plan_rollout=plan_rollout, selection=selection),
                          cost=TrackingCostConfig(v_ref=4.0))
    controller = build_controller(spec, path, network=net)
    dynamics = controller.dynamics
    forward_model: Dynamics
    if model == "dbm":
        assert controller.dbm is not None  # a DBM controller has its parameters
        forward_model = DBMDynamics(controller.dbm, device=dev, dtype=dtype, kernel=kernel)
        m = controller.history
    else:
        net = controller.network
        assert net is not None  # a model controller has its network
        # the eager fp32 forward in one pass, for the ratio
        forward_model = FKDDynamics(net, device=dev, dtype=dtype, sample_chunk=0)
        m = net.config.history
    history = History(state.expand(m, -1).clone(),
                      torch.tensor([[3.0, 0.0]], dtype=dtype, device=dev).expand(m, -1).clone())
    built_s = time.perf_counter() - began
    print(f"bench mppi: {model} built (compiled: {compile_model}) in {built_s:.1f} s", file=sys.stderr, flush=True)
    if cuda_graph:
        controller.mppi.capture(state, history)
    setup_s = time.perf_counter() - began
    print(f"bench mppi: {model} ready in {setup_s:.1f} s", file=sys.stderr, flush=True)

    context: Any = forward_model.prepare(history, state)  # the model's own context kind (Dynamics.prepare)
    actions = torch.zeros((samples, horizon, 2), dtype=dtype, device=dev) + torch.tensor([3.0, 0.05], dtype=dtype,
                                                                                           device=dev)
    # The yardsticks: the eager fp32 rollout forward, that forward replayed from a CUDA graph, and the
    # issue's bare transformer (FKD models). Timed interleaved with the steps, one call of each per
    # round, so that a step and its yardsticks see the same machine: on a shared CPU a standalone
    # forward reads anywhere from 20 to 40 ms from one minute to the next.
    yardsticks: dict[str, Callable[[], object]] = {"forward": lambda: forward_model.rollout(state, actions, context)}
    with torch.no_grad():
        if cuda_graph:
            side = torch.cuda.Stream(dev)
            side.wait_stream(torch.cuda.current_stream(dev))
            with torch.cuda.stream(side):
                for _ in range(3):
                    forward_model.rollout(state, actions, context)
            torch.cuda.current_stream(dev).wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph):
                forward_model.rollout(state, actions, context)
            yardsticks["graph"] = graph.replay
        if model != "dbm":
            assert net is not None  # as above
            bare = _bare_transformer(net.config, dev, dtype)
            tokens = torch.randn(samples, horizon, net.config.d_model, device=dev, dtype=dtype)
            yardsticks["bare"] = lambda: bare(tokens)

    def timed(fn: Callable[[], object]) -> float:
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        return (time.perf_counter() - t0) * 1e3

    times: dict[str, list[float]] = {name: [] for name in ("step", *yardsticks)}
    for k in range(warmup + steps):
        lap = {"step": timed(lambda: controller.step(state, history).command.cpu())}
        with torch.no_grad():
            lap |= {name: timed(fn) for name, fn in yardsticks.items()}
        if k >= warmup:
            for name, ms in lap.items():
                times[name].append(ms)

    profiled = _profile_steps(lambda: controller.step(state, history).command.cpu(), dev, profile) if profile else None
    step_ms, forward_ms, graph_ms, bare_ms = times["step"], times["forward"], times.get("graph"), times.get("bare")
    p50, p99 = _percentiles(step_ms)
    f50, f99 = _percentiles(forward_ms)
    result: dict[str, object] = {
        "benchmark": "mppi", "model": model, "weights": source, "device": str(dev), "compile": compile_model,
        "cuda_graph": cuda_graph, "bf16": bf16, "plan_rollout": plan_rollout, "selection": selection,
        "dbm_kernel": bool(getattr(dynamics, "kernel", False)), "sample_chunk": getattr(dynamics, "sample_chunk", None),
        "attention": getattr(dynamics, "attention", None),
        "samples": samples, "horizon": horizon, "steps": steps,
        "p50_ms": p50, "p99_ms": p99, "model_forward_p50_ms": f50, "model_forward_p99_ms": f99,
        "build_s": built_s, "setup_s": setup_s,
        "step_over_forward_p50": p50 / f50}
    if profiled is not None:
        result["profile"] = profiled
    if bare_ms is not None:
        b50, _ = _percentiles(bare_ms)
        result |= {"bare_transformer_p50_ms": b50, "step_over_bare_transformer_p50": p50 / b50,
                   "step_over_bare_transformer_paired_p50": float(np.median(np.divide(step_ms, bare_ms)))}
    if graph_ms is not None:
        g50, g99 = _percentiles(graph_ms)
        result |= {"model_forward_graph_p50_ms": g50, "model_forward_graph_p99_ms": g99}
    result["hardware"] = hardware()
    return result


def bench_mppi_scaling(*, models: list[str], device: str, samples: list[int], horizons: list[int],
                       base_samples: int, base_horizon: int, steps: int, **options: Any) -> list[Summary]:
    """MPPI step latency over a samples sweep (at ``base_horizon``) and a horizon sweep (at ``base_samples``)."""
    grid = [(m, k, base_horizon, "samples") for m in models for k in samples] + \
           [(m, base_samples, n, "horizon") for m in models for n in horizons]
    rows: list[Summary] = []
    for model, k, n, sweep in progress(grid, desc="mppi scaling", unit="config"):
        r = bench_mppi(model=model, device=device, samples=k, horizon=n, steps=steps, warmup=3, **options)
        rows.append({"model": model, "sweep": sweep, "samples": k, "horizon": n, "p50_ms": r["p50_ms"],
                     "p99_ms": r["p99_ms"], "model_forward_p50_ms": r["model_forward_p50_ms"]})
    return rows
