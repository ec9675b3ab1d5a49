#!/bin/bash
# Table 1 on a GPU machine, in parallel: one `optcar experiments table1` process per method and pair of
# test terrains (12 in all, one CPU thread each, all on the one GPU), each under one deadline (default
# 480 s). Every part is resumable (an episode is a row of its results.csv as soon as it ends); PARTS is
# carried in from the last call and sent back, with the merged results.csv, table1.md and plots of what
# is done so far (under table/), as OUT/table1-K.tar: `python scripts/device_files.py unpack DIR OUT/table1-*.tar`
# here gives DIR/parts (carry it in as PARTS next time) and DIR/table.
#   usage: OUT=DIR SCALE=gpu MODELS=work|shipped [WORK=runs/experiments/SCALE] [PARTS=DIR] DEADLINE_S=480
#          [METHODS="DBM,OptCar FT-RS"] bash scripts/gpu_table1.sh
# METHODS (comma-separated) picks some of the six; by default all.
set -u
cd "$(dirname "$0")/.."
SCALE=${SCALE:-gpu}
MODELS=${MODELS:-work}
WORK=${WORK:-runs/experiments/$SCALE}
PARTS=${PARTS:-runs/table1-parts/$SCALE-$MODELS}
OUT=${OUT:-runs/gpu-table1}
DEADLINE_S=${DEADLINE_S:-480}
STAGE=$(mktemp -d)
mkdir -p "$OUT" "$PARTS"
export PYTHONPATH=$PWD/optcar_core${PYTHONPATH:+:$PYTHONPATH}
t1="python -m optcar_core.cli experiments table1 --scale $SCALE --models $MODELS --work $WORK --device ${DEVICE:-cuda}"
IFS=',' read -r -a methods <<< "${METHODS:-DBM,IKD FT-R,AnyCar FT-R,OptCar Specialist,OptCar FT-R,OptCar FT-RS}"
pairs=("road wet_grass_slope" "vegetation_dirt cart_pulling")
for m in "${methods[@]}"; do
    for i in 0 1; do
        dir="$PARTS/${m// /_}-$i"
        # shellcheck disable=SC2086  # the terrains are two words on purpose
        OMP_NUM_THREADS=1 timeout $(( DEADLINE_S + 40 )) $t1 --out "$dir" --methods "$m" --terrains ${pairs[$i]} \
            --deadline "$DEADLINE_S" --json > "$dir.json" 2> "$dir.err" &
    done
done
wait
for f in "$PARTS"/*.json; do echo "$(basename "$f" .json): $(grep -o '"episodes_run": [0-9]*, "episodes_left": [0-9]*' "$f" | tail -n 1)"; done
# The merged table: every part's rows and repeat-0 paths in one folder, and its outputs from them
# (a call with no time left runs no episode).
python - "$PARTS" "$STAGE" <<'PY'
import csv, shutil, sys
from pathlib import Path
parts, out = Path(sys.argv[1]), Path(sys.argv[2])
shutil.copytree(parts, out / "parts", dirs_exist_ok=True)
table = out / "table"
(table / "traj").mkdir(parents=True, exist_ok=True)
rows, fields = [], None
for p in sorted(parts.glob("*/results.csv")):
    with open(p, newline="") as f:
        r = csv.DictReader(f)
        fields = fields or r.fieldnames
        rows += list(r)
    for t in (p.parent / "traj").glob("*.npy"):
        shutil.copy2(t, table / "traj" / t.name)
if fields:
    with open(table / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
print(f"merged {len(rows)} episodes into {table}")
PY
[ -f "$STAGE/table/results.csv" ] && $t1 --out "$STAGE/table" --deadline 0 --json > "$STAGE/table.json" 2> "$STAGE/table.err"
echo "table1 outputs: rc=$?"; tail -c 400 "$STAGE/table.json" 2>/dev/null; echo
python scripts/device_files.py pack "$STAGE" "$OUT/table1"
