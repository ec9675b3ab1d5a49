#!/bin/bash
# The GPU benchmarks of docs/benchmarks.md in one batch, under one deadline (default 590 s): DBM-MPPI and
# OptCar-MPPI latency at 600 x 50 (compiled, one CUDA graph, with profiles), a corpus and the training
# throughput at batch 4096, the CUDA-only tests, then the OptCar step with math-path attention (A/B).
# Every result is packed into OUT/bench-K.tar (default OUT runs/gpu) as it comes, so a run cut short
# still leaves what it finished: a lent machine returns only a few files, none deep
# (`python scripts/device_files.py unpack runs/gpu RETURNED/bench-*.tar` here).
#   usage: OUT=DIR DEADLINE_S=590 [STEPS="dbm fkd generate train tests fkd_math fkd_shipped scaling"] bash scripts/gpu_benchmarks.sh
# STEPS picks and orders them (train needs generate before it).
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/gpu}
DEADLINE_S=${DEADLINE_S:-590}
RES=$(mktemp -d)
mkdir -p "$OUT"
export PYTHONPATH=$PWD/optcar_core${PYTHONPATH:+:$PYTHONPATH}
start=$(date +%s)
elapsed() { echo $(( $(date +%s) - start )); }
budget() { local left=$(( DEADLINE_S - $(elapsed) )); [ "$left" -lt "$1" ] && echo "$left" || echo "$1"; }
step() {  # step NAME CAP_S COMMAND...: run with at most CAP_S seconds (less when the deadline is nearer)
    local name=$1 cap; cap=$(budget "$2"); shift 2
    if [ "$cap" -le 5 ]; then echo "$name: skipped, the deadline has passed"; return; fi
    timeout "$cap" "$@" > "$RES/$name.json" 2> "$RES/$name.err"
    echo "$name: rc=$? at $(elapsed) s"
    tail -n 1 "$RES/$name.json" | cut -c1-600
    send
}
send() { python scripts/device_files.py pack "$RES" "$OUT/bench" > /dev/null; }
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$RES/gpu.txt"
python -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__)" | tee -a "$RES/gpu.txt"
mppi="python -m optcar_core.cli bench mppi --device cuda --samples 600 --horizon 50 --steps 300 --no-plan-rollout --compile --cuda-graph --json"
run_dbm() { step dbm 160 $mppi --model dbm --profile "$RES/dbm.txt"; }
run_fkd() { step fkd 170 $mppi --model optcar --bf16 --profile "$RES/fkd.txt"; }
# The shipped OptCar FT-RS: trained weights must time as the random ones of the same size do (run_fkd).
run_fkd_shipped() { step fkd_shipped 200 $mppi --model optcar --bf16 --checkpoint optcar_core/optcar_core/checkpoints/optcar-ft-rs.pt; }
run_scaling() { step scaling 240 python -m optcar_core.cli bench mppi-scaling --device cuda --cuda-graph --no-plan-rollout --steps 40 --plot "$RES/mppi_scaling_cuda.png" --json; }
run_fkd_math() { step fkd_math 170 $mppi --model optcar --bf16 --attention math --profile "$RES/fkd_math.txt"; }
run_generate() { step generate 60 python -m optcar_core.cli generate --out /tmp/optcar-corpus --vehicles 4096 --seconds 12 --device cuda --seed 0 --json; }
run_train() { step train 150 python -m optcar_core.cli bench train --batch 4096 --steps 40 --data /tmp/optcar-corpus --compile --profile "$RES/train.txt" --json; }
run_tests() {
    local cap; cap=$(budget 150)
    if [ "$cap" -le 5 ]; then echo "tests: skipped, the deadline has passed"; return; fi
    timeout "$cap" python -m pytest -q -x -p no:cacheprovider tests/core/control -k "cuda or graph or bf16 or per_step or kernel" > "$RES/cuda_tests.txt" 2>&1
    echo "cuda tests: rc=$? at $(elapsed) s"; tail -n 3 "$RES/cuda_tests.txt"
    send
}
all="dbm fkd generate train tests fkd_math fkd_shipped scaling"
for name in ${STEPS:-$all}; do
    if declare -F "run_$name" > /dev/null; then "run_$name"; else echo "STEPS: no benchmark '$name' ($all)" >&2; fi
done
