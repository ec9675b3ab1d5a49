#!/usr/bin/env bash
# The whole stack against the mock vehicle, in lockstep simulated time, over DDS on this machine.
#
#   launch_scripts/sim_closed_loop.sh --terrain road --speed 4 --seconds 15 --out DIR [--model CKPT|dbm]
#       [--sysid FILE|PRESET|plant:TERRAIN] [--selection weighted|best] [--samples K] [--timeout S]
#       [--record TOPIC,TOPIC,...] [--origin X,Y] [--yaw RAD]
#
# Starts the bag recorder (every topic, into DIR/bag, MCAP), the composed stack (odom_ingest,
# history_buffer, mppi_controller, pwm_output) and the mock vehicle with optcar_ros/config/sim.yaml,
# waits for the run to complete, stops everything, and writes DIR/summary.json (tte, vte, steps,
# loop_p50_ms, loop_p99_ms, deadline_misses, ...) and DIR/birdseye.png from the recorded bag.
# Exits 0 once the run has completed. Default controller: the shipped OptCar FT-RS checkpoint
# (optcar-ft-rs, optcar_core/checkpoints/) when the package ships it, otherwise DBM-MPPI.
# --sysid: the DBM parameters of model dbm and of an IKD checkpoint's planner: optcar sysid's
# params.yaml (what a real team has), a vehicle preset, or plant:TERRAIN, the plant's own
# linearisation (an oracle; the default for now: plant:<--terrain>). --selection: MPPI's new plan,
# the cost-weighted mean of the samples (default) or the lowest-cost sample. --seconds 0 drives until
# the launcher is stopped (SIGINT/SIGTERM; the bag is closed, but no summary is written). --record: only
# these topics go into the bag (default: every topic but the rollout markers). --origin and --yaw lay
# the figure-8 elsewhere in the odom frame (reference.origin, reference.yaw): the mock car starts on it,
# and the summary measures against it.
set -euo pipefail
# shellcheck source=common.sh
source "$(dirname "$0")/common.sh"

terrain=road speed=4 seconds=15 out="" model="" samples="" timeout_s=1800 sysid="" selection=weighted record="" origin=0,0 yaw=0
usage() { sed -n '2,23p' "$0" >&2; exit 2; }
while [ $# -gt 0 ]; do
  case "$1" in
    --terrain) terrain="$2"; shift 2 ;;
    --speed) speed="$2"; shift 2 ;;
    --seconds) seconds="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --model) model="$2"; shift 2 ;;
    --samples) samples="$2"; shift 2 ;;
    --sysid) sysid="$2"; shift 2 ;;
    --selection) selection="$2"; shift 2 ;;
    --timeout) timeout_s="$2"; shift 2 ;;
    --record) record="$2"; shift 2 ;;
    --origin) origin="$2"; shift 2 ;;
    --yaw) yaw="$2"; shift 2 ;;
    -h|--help) usage ;;
    *) echo "sim_closed_loop: unknown argument '$1'" >&2; usage ;;
  esac
done
[ -n "$out" ] || { echo "sim_closed_loop: --out DIR is required" >&2; exit 2; }
case "$selection" in
  weighted|best) ;;
  *) echo "sim_closed_loop: --selection must be weighted or best, got '$selection'" >&2; exit 2 ;;
esac
[ -n "$sysid" ] || sysid="plant:$terrain"
# What the DBM parameters source is (stack.builder.dbm_source), checked now: a bad file or an unknown
# preset stops here, not inside the stack. A file is recorded with its absolute path; the command delay
# identified with it (if it names one) replaces sim.yaml's delay_steps, as in optcar eval closed-loop.
read -r sysid_delay sysid_kind < <("$OPTCAR_PYTHON" -c 'import sys
from optcar_core.stack.builder import dbm_source, identified_delay
try:
    delay = identified_delay(sys.argv[1], label="--sysid")
except ValueError as exc:
    sys.exit(f"sim_closed_loop: {exc}")
print("none" if delay is None else delay, dbm_source(sys.argv[1]))' "$sysid") && [ -n "$sysid_kind" ] || exit 2
if [ "$sysid_kind" = file ]; then sysid="$(cd "$(dirname "$sysid")" && pwd)/$(basename "$sysid")"; fi
if [ -e "$out/bag" ]; then echo "sim_closed_loop: $out/bag exists; choose a new --out" >&2; exit 2; fi
mkdir -p "$out"
out="$(cd "$out" && pwd)"
[ -n "$model" ] || model="$(optcar_default_model)"
amplitude=$(optcar_figure8_amplitude "$terrain") || exit 2
as_float() { case "$1" in *.*|*[eE]*) echo "$1" ;; *) echo "$1.0" ;; esac; }  # ROS parameters are typed
speed=$(as_float "$speed"); seconds=$(as_float "$seconds"); yaw=$(as_float "$yaw")
case "$origin" in
  *,*) origin_x=$(as_float "${origin%%,*}"); origin_y=$(as_float "${origin#*,}") ;;
  *) echo "sim_closed_loop: --origin must be X,Y in metres, got '$origin'" >&2; exit 2 ;;
esac

# The run's own parameters, on top of sim.yaml (a later --params-file wins).
{
  echo "mppi_controller:"
  echo "  ros__parameters:"
  echo "    model: \"$model\""
  echo "    sysid: \"$sysid\""
  if [ "$sysid_delay" != none ]; then echo "    delay_steps: -1             # the identified $sysid_delay steps"; fi
  echo "    cost: {v_ref: $speed}"
  echo "    reference: {kind: figure8, amplitude: $amplitude, origin: [$origin_x, $origin_y], yaw: $yaw}"
  echo "    mppi: {${samples:+samples: $samples, }selection: $selection}"
  echo "mock_vehicle:"
  echo "  ros__parameters:"
  echo "    terrain: \"$terrain\""
  echo "    seconds: $seconds"
  echo "    amplitude: $amplitude"
  echo "    origin: [$origin_x, $origin_y]"
  echo "    yaw: $yaw"
  echo "    odom_subscribers: 2        # odom_ingest and the recorder"
} >"$out/params.yaml"

ros_args=(--ros-args --params-file "$OPTCAR_CONFIG_DIR/sim.yaml" --params-file "$out/params.yaml")
echo "sim_closed_loop: terrain $terrain, $speed m/s, $seconds s, model $model, MPPI selection $selection; ROS_DOMAIN_ID $ROS_DOMAIN_ID; logs in $OPTCAR_LOG_DIR" >&2
delay_note=""; [ "$sysid_delay" = none ] || delay_note=", its identified command delay of $sysid_delay steps"
echo "sim_closed_loop: DBM parameters (sysid) $sysid: $sysid_kind$delay_note" >&2
record_args=()
if [ -n "$record" ]; then record_args=(-p "topics:=['${record//,/\',\'}']"); fi
optcar_start recorder "$OPTCAR_PYTHON" -m optcar_ros.recorder --ros-args -p "output_dir:=$out/bag" -p use_sim_time:=true \
  "${record_args[@]}"
optcar_start stack "$OPTCAR_PYTHON" -m optcar_ros.compose "${ros_args[@]}"
# The mock vehicle starts the clock soon after it sees the stack; by then the recorder must record the
# stack's topics, or the first commands are missing from the bag (its discovery can lag by seconds).
optcar_wait_for_log recorder "recording /optcar/cmd " 60 stack recorder || exit 1
optcar_start mock "$OPTCAR_PYTHON" -m optcar_ros.mock_vehicle "${ros_args[@]}"

optcar_supervise mock "$timeout_s" stack recorder || exit 1
optcar_stop stack
optcar_stop recorder
cp "$OPTCAR_LOG_DIR"/*.log "$out/" 2>/dev/null || true

"$OPTCAR_PYTHON" -m optcar_core.eval.sim_report --bag "$out/bag" --v-ref "$speed" --amplitude "$amplitude" \
  --origin "$origin_x" "$origin_y" --yaw "$yaw" --out "$out" --json >"$out/summary.json"
"$OPTCAR_PYTHON" -c 'import json, sys; s = json.load(open(sys.argv[1])); print("\n".join(f"{k}: {v}" for k, v in s.items()))' "$out/summary.json"
