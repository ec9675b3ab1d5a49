"""``optcar bench``: benchmarks (``bench``; results go in docs/benchmarks.md), one sub-subcommand each.

    optcar bench dynamics | mppi | mppi-scaling | train | bag    this module (library: ``bench``)
    optcar bench soak                                          ``commands.bench_soak``
    optcar bench ddp-scaling                                   ``commands.bench_ddp_scaling``
"""

from __future__ import annotations

import argparse
from dataclasses import asdict
from typing import Any

import torch

from ..bench import CASES, bench_bag, bench_dynamics, bench_mppi, bench_mppi_scaling, bench_train, hardware
from ..control.mppi import SELECTIONS
from ..control.rollout_models import ATTENTION
from ..defaults import DT, HORIZON
from ..summary import emit, format_table
from ..train import COMPILE_MODES
from . import bench_ddp_scaling, bench_soak

__all__ = ["add_arguments", "run", "plot_mppi_scaling"]


def plot_mppi_scaling(rows: list[dict[str, Any]], path: str, *, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, sweep, x in ((axes[0], "samples", "samples"), (axes[1], "horizon", "horizon")):
        for model in sorted({r["model"] for r in rows}):
            pts = sorted((r[x], r["p50_ms"], r["p99_ms"]) for r in rows if r["model"] == model and r["sweep"] == sweep)
            if pts:
                xs, p50, p99 = zip(*pts)
                line, = ax.plot(xs, p50, "o-", label=f"{model} p50")
                ax.plot(xs, p99, "--", color=line.get_color(), alpha=0.6, label=f"{model} p99")
        ax.axhline(20.0, color="k", lw=0.8, ls=":", label="20 ms control period")
        ax.set_xscale("log" if sweep == "samples" else "linear")
        ax.set_yscale("log")
        ax.set_xlabel("samples K" if sweep == "samples" else "horizon N")
        ax.set_ylabel("MPPI step [ms]")
        ax.legend(fontsize=8)
    axes[0].set_title("latency vs samples")
    axes[1].set_title("latency vs horizon")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _add_speed_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the rollout model, the cost and MPPI's math at construction "
                             "(the bare forward figure stays eager)")
    parser.add_argument("--cuda-graph", action="store_true", help="capture the whole MPPI step in a CUDA graph")
    parser.add_argument("--bf16", action="store_true", help="run the FKD network under bf16 autocast (CUDA, or CPU)")
    parser.add_argument("--no-plan-rollout", dest="plan_rollout", action="store_false",
                        help="report the nominal sample's trajectory instead of rolling the updated plan out "
                             "again (MPPIConfig.plan_rollout = False): one rollout a step fewer")
    parser.add_argument("--no-kernel", dest="kernel", action="store_const", const=False, default=None,
                        help="DBM: integrate with torch operations, not the fused Triton kernel that CUDA uses "
                             "by default (control/dbm_kernel.py)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", required=True)
    sc = sub.add_parser("mppi-scaling", help="MPPI latency vs samples and horizon, with a plot")
    sc.add_argument("--models", nargs="+", default=["dbm", "optcar"], choices=["dbm", "optcar", "anycar", "nocontext"])
    sc.add_argument("--device", default="cpu")
    sc.add_argument("--samples", nargs="+", type=int, default=[128, 512, 2048, 8192])
    sc.add_argument("--horizons", nargs="+", type=int, default=[25, 50, 100])
    sc.add_argument("--base-samples", type=int, default=512, help="samples of the horizon sweep")
    sc.add_argument("--base-horizon", type=int, default=HORIZON, help="horizon of the samples sweep")
    sc.add_argument("--steps", type=int, default=20, help="timed steps per configuration")
    sc.add_argument("--plot", default=None, help="write the scaling plot (PNG) here")
    _add_speed_flags(sc)
    sc.add_argument("--json", action="store_true")
    mp = sub.add_parser("mppi", help="latency of a whole MPPI step and of the bare rollout-model forward")
    mp.add_argument("--model", default="dbm", choices=["dbm", "optcar", "anycar", "nocontext"])
    mp.add_argument("--checkpoint", default=None, help="FKD checkpoint (default: a randomly initialised model)")
    mp.add_argument("--device", default="cpu")
    mp.add_argument("--samples", type=int, default=600)
    mp.add_argument("--horizon", type=int, default=HORIZON)
    mp.add_argument("--steps", type=int, default=200, help="timed steps after warm-up (at least 200)")
    mp.add_argument("--profile", default=None, metavar="TXT",
                    help="profile 20 more steps with torch.profiler; write the op table here")
    mp.add_argument("--sample-chunk", type=int, default=None, metavar="K",
                    help="FKD: samples per network pass (default: 32 on the CPU, all of them on CUDA; 0: all)")
    mp.add_argument("--attention", default="auto", choices=list(ATTENTION),
                    help="FKD: the attention kernel (math: matmuls and a softmax that inductor can fuse; "
                         "default: torch's choice)")
    mp.add_argument("--selection", default=SELECTIONS[0], choices=SELECTIONS,
                    help="MPPI's new plan: the cost-weighted mean of the samples, or the lowest-cost sample")
    _add_speed_flags(mp)
    mp.add_argument("--json", action="store_true", help="print the summary as one JSON object (last stdout line)")
    bg = sub.add_parser("bag", help="bag -> corpus conversion speed (hours of odometry per minute)")
    bg.add_argument("--seconds", type=float, default=3600.0, help="length of the synthetic drive")
    bg.add_argument("--rate", type=float, default=200.0, help="odometry rate, Hz")
    bg.add_argument("--workdir", default="/tmp/optcar-bench-bag", help="scratch folder (removed afterwards)")
    bg.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    t = sub.add_parser("train", help="training windows/s: bare model vs the whole trainer step")
    t.add_argument("--arch", default="optcar", choices=["optcar", "anycar", "nocontext", "ikd"])
    t.add_argument("--batch", type=int, default=4096)
    t.add_argument("--steps", type=int, default=30, help="timed optimizer steps (after warm-up)")
    t.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    t.add_argument("--data", default=None, help="corpus for the whole-trainer figure (optcar generate)")
    t.add_argument("--compile", action="store_true", help="torch.compile the model")
    t.add_argument("--compile-mode", default="default", choices=COMPILE_MODES,
                   help="torch.compile mode, as `optcar pretrain --compile-mode`")
    t.add_argument("--profile", default=None, metavar="TXT",
                   help="also profile the bare step: the op table goes to TXT, a summary into the JSON")
    t.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p = sub.add_parser("dynamics", help="vehicle-steps/s of the batched DBM and terrain-plant step")
    p.add_argument("--model", nargs="+", default=sorted(CASES), choices=sorted(CASES))
    p.add_argument("--backend", nargs="+", default=["numpy", "torch"], choices=["numpy", "torch"])
    p.add_argument("--batch", nargs="+", type=int, default=[1, 600, 100_000])
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1)")
    p.add_argument("--min-seconds", type=float, default=0.5, help="length of one timing repeat")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    bench_soak.add_arguments(sub.add_parser("soak", help="the ROS stack in lockstep for N minutes: RSS and loop-time "
                                      "series per process, with a plot"))
    bench_ddp_scaling.add_arguments(sub.add_parser("ddp-scaling", help="data-parallel pretraining: windows/s, "
                                             "efficiency and loss curves vs process count, with a plot"))


def run(args: argparse.Namespace) -> int:
    if args.bench == "soak":
        return bench_soak.run(args)
    if args.bench == "ddp-scaling":
        return bench_ddp_scaling.run(args)
    if args.bench == "mppi-scaling":
        if args.steps < 1 or min(args.samples) < 2 or min(args.horizons) < 1:
            raise ValueError("optcar bench mppi-scaling: --steps >= 1, --samples >= 2 and --horizons >= 1")
        rows = bench_mppi_scaling(models=args.models, device=args.device, samples=args.samples,
                                  horizons=args.horizons, base_samples=args.base_samples,
                                  base_horizon=args.base_horizon, steps=args.steps, compile_model=args.compile,
                                  cuda_graph=args.cuda_graph, bf16=args.bf16, plan_rollout=args.plan_rollout,
                                  kernel=args.kernel)
        hw = hardware()
        if args.plot:
            plot_mppi_scaling(rows, args.plot, title=f"MPPI step latency on {hw.get('gpu', hw['cpu'])} ({args.device})")
        emit({"benchmark": "mppi-scaling", "device": args.device, "rows": rows, "plot": args.plot, "hardware": hw},
             as_json=args.json,
             text=format_table(rows, ["model", "sweep", "samples", "horizon", "p50_ms", "p99_ms",
                                      "model_forward_p50_ms"]))
        return 0
    if args.bench == "mppi":
        if args.steps < 200:
            raise ValueError("optcar bench mppi: --steps must be at least 200")
        if args.samples < 2 or args.horizon < 1:
            raise ValueError("optcar bench mppi: --samples must be >= 2 and --horizon >= 1")
        result = bench_mppi(model=args.model, device=args.device, samples=args.samples, horizon=args.horizon,
                            steps=args.steps, checkpoint=args.checkpoint, compile_model=args.compile,
                            cuda_graph=args.cuda_graph, bf16=args.bf16, profile=args.profile,
                            plan_rollout=args.plan_rollout, kernel=args.kernel, sample_chunk=args.sample_chunk,
                            attention=args.attention, selection=args.selection)
        text = "\n".join(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}"
                         for k, v in result.items() if k != "hardware")
        emit(result, as_json=args.json, text=text)
        return 0
    if args.bench == "bag":
        if not (args.seconds > 0 and args.rate > 0):
            raise ValueError("optcar bench bag: --seconds and --rate must be positive")
        result = bench_bag(seconds=args.seconds, rate_hz=args.rate, workdir=args.workdir)
        emit(result, as_json=args.json, text="\n".join(f"{k}: {v}" for k, v in result.items() if k != "hardware"))
        return 0
    if args.bench == "train":
        if args.batch < 1 or args.steps < 1:
            raise ValueError("optcar bench train: --batch and --steps must be positive")
        result = bench_train(arch=args.arch, batch=args.batch, steps=args.steps, device=args.device,
                             data=args.data, compile_model=args.compile, compile_mode=args.compile_mode,
                             profile=args.profile)
        text = "\n".join(f"{k}: {v:,.0f}" if isinstance(v, float) and v > 100 else f"{k}: {v}"
                         for k, v in result.items() if k != "hardware")
        emit(result, as_json=args.json, text=text)
        return 0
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
