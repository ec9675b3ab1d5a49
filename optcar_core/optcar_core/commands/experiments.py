"""``optcar experiments``: the paper's experiments at a named scale (``experiments``): train, table1, context, ship."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from ..experiments import TRAIN_STAGES, context, load_scale, ship, table1, train_stages
from ..summary import emit, format_table

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="experiments_command", required=True)
    t = sub.add_parser("train", help="pretrain, collect and fine-tune every model of the table (resumable)")
    t.add_argument("--scale", required=True, help="paper, gpu, cpu, ci, or a scale YAML")
    t.add_argument("--work", required=True, type=Path, help="checkpoints, bags and reports (run again to resume)")
    t.add_argument("--corpus", type=Path, default=None, help="pretraining corpus folder (default WORK/corpus)")
    t.add_argument("--stages", nargs="+", default=list(TRAIN_STAGES), help=f"some of: {' '.join(TRAIN_STAGES)}")
    t.add_argument("--deadline", type=float, default=None, help="seconds for this call; run again to continue")
    t.add_argument("--device", default="auto")
    t.add_argument("--quiet", action="store_true")
    t.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    b = sub.add_parser("table1", help="the paper's Table 1 on the terrain plant (resumable)")
    b.add_argument("--scale", required=True)
    b.add_argument("--out", required=True, type=Path, help="results.csv, table1.md and plots (run again to continue)")
    b.add_argument("--work", type=Path, default=None, help="the experiments work folder (with --models work)")
    b.add_argument("--models", choices=("work", "shipped"), default="work",
                   help="the work folder's models, or the package's shipped checkpoints")
    b.add_argument("--deadline", type=float, default=None, help="seconds for this call; run again to continue")
    b.add_argument("--methods", nargs="+", default=None, help="some of the six methods (default all), e.g. DBM "
                   "'OptCar FT-RS'")
    b.add_argument("--terrains", nargs="+", default=None, help="some of the scale's test terrains (default all)")
    b.add_argument("--device", default="auto")
    b.add_argument("--json", action="store_true")
    c = sub.add_parser("context", help="what the context token encodes: c_t in closed loop, PCA and LDA (appendix E)")
    c.add_argument("--scale", required=True)
    c.add_argument("--model", required=True, help="an optcar checkpoint or shipped name (optcar-ft-rs)")
    c.add_argument("--out", required=True, type=Path)
    c.add_argument("--device", default="auto")
    c.add_argument("--json", action="store_true")
    s = sub.add_parser("ship", help="copy the finished models into the package, each with its model card")
    s.add_argument("--scale", required=True, help="the scale the work folder was trained at")
    s.add_argument("--work", required=True, type=Path)
    s.add_argument("--into", type=Path, default=None, help="default: the package's checkpoints folder")
    s.add_argument("--json", action="store_true")




def run(args: argparse.Namespace) -> int:
    scale = load_scale(args.scale)
    if getattr(args, "terrains", None):
        scale = dataclasses.replace(scale, table1=dataclasses.replace(scale.table1, terrains=tuple(args.terrains)))
    if args.experiments_command == "context":
        summary = context(scale, model=args.model, out=args.out, device=args.device, quiet=args.json)
        emit(summary, as_json=args.json,
             text=f"{summary['points']} contexts; PCA variance {summary['pca_explained_variance']}; LDA terrain "
                  f"accuracy {summary['terrain_accuracy']:.3f} (chance {summary['chance']:.3f}); {summary['plot']}")
        return 0
    if args.experiments_command == "table1":
        summary = table1(scale, work=args.work, out=args.out, models=args.models, device=args.device,
                         deadline=args.deadline, quiet=args.json,
                         methods=tuple(args.methods) if args.methods else None)
        text = (Path(summary["table"]).read_text() + f"\n{summary['episodes_run']} episodes run, "
                f"{summary['episodes_left']} left; results in {summary['results']}")
        emit(summary, as_json=args.json, text=text)
        return 0
    if args.experiments_command == "ship":
        summary = ship(args.work, scale, into=args.into)
        rows = [{"model": k, "bytes": v["bytes"], "sha256": v["sha256"][:12]} for k, v in summary["shipped"].items()]
        emit(summary, as_json=args.json, text=format_table(rows, ["model", "bytes", "sha256"]))
        return 0
    summary = train_stages(scale, work=args.work, corpus=args.corpus, stages=tuple(args.stages),
                           deadline=args.deadline, device=args.device, quiet=args.quiet or args.json)
    rows = [{"stage": k, "status": v["status"], "seconds": round(v.get("seconds", 0.0), 1)}
            for k, v in summary["stages"].items()]
    emit(summary, as_json=args.json, text=format_table(rows, ["stage", "status", "seconds"]))
    return 0
