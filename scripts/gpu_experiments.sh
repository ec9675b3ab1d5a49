#!/bin/bash
# The experiments' training on a GPU machine lent for minutes at a time: one call of
# `optcar experiments train` under one deadline (default 540 s). The pretraining corpus is regenerated
# from its seed under /tmp on every machine; the work folder (checkpoints, train state, reports) is
# carried in from the last call and sent back as OUT/work-K.tar (with the logs under logs/), so every
# call continues the last one: `python scripts/device_files.py unpack WORK OUT/work-*.tar` here.
#   usage: OUT=DIR WORK=runs/experiments/gpu DEADLINE_S=540 [SCALE=gpu] [STAGES="..."] bash scripts/gpu_experiments.sh
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/gpu-experiments}
SCALE=${SCALE:-gpu}
WORK=${WORK:-runs/experiments/$SCALE}
DEADLINE_S=${DEADLINE_S:-540}
LOGS=$(mktemp -d)
mkdir -p "$OUT" "$WORK"
export PYTHONPATH=$PWD/optcar_core${PYTHONPATH:+:$PYTHONPATH}
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$LOGS/gpu.txt"
python -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)" | tee -a "$LOGS/gpu.txt"
# The collect stage writes rosbag2 bags with rosbags, which a lent machine may lack and cannot download:
# carry its wheels in WHEELS (made here with `pip download -d runs/wheels --only-binary=:all:
# --python-version 3.12 --platform manylinux_2_28_x86_64 rosbags==0.11.9`, numpy's wheel removed).
if ! python -c "import rosbags" 2>/dev/null; then
    python -m pip install -q --no-index --find-links "${WHEELS:-runs/wheels}" rosbags 2>&1 | tail -n 3
    python -c "import importlib.metadata as m, rosbags; print('rosbags', m.version('rosbags'), 'installed from the carried wheels')" | tee -a "$LOGS/gpu.txt"
fi
# A stage that overruns the deadline (sysid and synthetic data are not time-bounded) is stopped 40 s
# after it, so that the copy below always runs inside the machine's call limit.
timeout $(( DEADLINE_S + 40 )) python -m optcar_core.cli experiments train --scale "$SCALE" --work "$WORK" --corpus "/tmp/optcar-corpus-$SCALE" \
    --deadline "$DEADLINE_S" --device cuda ${STAGES:+--stages $STAGES} > "$LOGS/train.log" 2> "$LOGS/train.err"
echo "experiments train: rc=$?"; tail -n 20 "$LOGS/train.log"; tail -c 1500 "$LOGS/train.err" | tr '\r' '\n' | tail -n 8
# Table 1 once every model is trained (TABLE1=0 skips it), with what is left of the deadline.
left=$(( DEADLINE_S - SECONDS - 30 ))
if [ "${TABLE1:-1}" = 1 ] && [ "$left" -gt 60 ] && grep -q '"finished": true' "$WORK/experiments.json" 2>/dev/null; then
    timeout $(( left + 20 )) python -m optcar_core.cli experiments table1 --scale "$SCALE" --work "$WORK" --out "$WORK/table1" \
        --deadline "$left" --device cuda --json > "$LOGS/table1.json" 2> "$LOGS/table1.err"
    echo "experiments table1: rc=$?"; tail -c 600 "$LOGS/table1.json"; echo
fi
# What travels back: the pretraining checkpoints with their train state, and each finished recipe's
# model, report and plots. Bags, datasets and synthetic corpora are made again from their seeds.
STAGE=$(mktemp -d)
python - "$WORK" "$STAGE" <<'PY'
import shutil, sys
from pathlib import Path
work, out = Path(sys.argv[1]), Path(sys.argv[2])
keep = [p for p in (work / "pretrain").glob("*") if p.is_file()] if (work / "pretrain").is_dir() else []
for recipe in (work / "adapt").glob("*") if (work / "adapt").is_dir() else []:
    if (recipe / "report.md").is_file():
        keep += [p for p in recipe.rglob("*") if p.is_file() and p.suffix in (".pt", ".md", ".png", ".yaml", ".json")
                 and not p.name.endswith("train-state.pt") and "datasets" not in p.parts and "synth" not in p.parts]
keep += [p for p in (work / "experiments.json",) if p.is_file()]
keep += [p for p in (work / "table1").rglob("*") if p.is_file()] if (work / "table1").is_dir() else []
for p in keep:
    (out / p.relative_to(work)).parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(p, out / p.relative_to(work))
print(f"copied {len(keep)} files, {sum(p.stat().st_size for p in keep) / 2**20:.1f} MiB")
PY
cp -r "$LOGS" "$STAGE/logs"
python scripts/device_files.py pack "$STAGE" "$OUT/work"
