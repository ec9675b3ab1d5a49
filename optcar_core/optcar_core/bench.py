"""Benchmarks behind ``optcar bench``: throughput of the batched dynamics step.

A figure is "vehicle-steps per second": the batch size times the number of ``step`` calls per
second, each call advancing every vehicle in the batch by one control period (dt = 0.02 s).
Each configuration is timed in repeats of at least ``min_seconds``; the best repeat counts (the
least disturbed by other work on a shared machine). Results belong in docs/benchmarks.md together
with the command and the hardware, which ``hardware()`` describes.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
import torch

from .dynamics import dbm, plant
from .dynamics.terrain import load_terrain
from .summary import emit, format_table, progress

__all__ = ["DynamicsResult", "hardware", "time_step", "bench_dynamics", "add_arguments", "run"]

DT = 0.02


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


def time_step(fn: Callable[[], object], *, min_seconds: float, repeats: int, sync: Callable[[], None]) -> tuple[int, float]:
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", required=True)
    p = sub.add_parser("dynamics", help="vehicle-steps/s of the batched DBM and terrain-plant step")
    p.add_argument("--model", nargs="+", default=sorted(CASES), choices=sorted(CASES))
    p.add_argument("--backend", nargs="+", default=["numpy", "torch"], choices=["numpy", "torch"])
    p.add_argument("--batch", nargs="+", type=int, default=[1, 600, 100_000])
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1)")
    p.add_argument("--min-seconds", type=float, default=0.5, help="length of one timing repeat")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> int:
    if any(n < 1 for n in args.batch):
        raise SystemExit("optcar bench dynamics: --batch sizes must be positive")
    results = bench_dynamics(models=args.model, backends=args.backend, batches=args.batch, dtype=args.dtype,
                             device=args.device, min_seconds=args.min_seconds, repeats=args.repeats)
    rows = [asdict(r) for r in results]
    summary = {"benchmark": "dynamics", "dt": DT, "hardware": hardware(), "results": rows}
    text = format_table(rows, ["model", "backend", "dtype", "batch", "us_per_call", "vehicle_steps_per_s"])
    hw = hardware()
    emit(summary, as_json=args.json, text=f"{text}\n\n{hw['cpu']} ({hw['cores']} cores, torch {hw['torch']})")
    return 0
