#!/usr/bin/env bash
# Recorded driving into the stack, over DDS on this machine: what would the controller have commanded?
#
#   launch_scripts/replay.sh BAG [--out DIR] [--model CKPT|dbm] [--rate R] [--realtime] [--samples K] [--params FILE] [--timeout S]
#
# Starts the bag recorder (/optcar/cmd, /diagnostics, /mppi_controller/plan into DIR/bag, stamped with
# the bag's time), then the composed stack WITHOUT pwm_output (odom_ingest, history_buffer,
# mppi_controller with optcar_ros/config/sim.yaml: use_sim_time, and `trigger: history`, so each
# replayed state gets one command), then the bag player (BAG's /odom and /clock, in lockstep: each
# state goes out once the controller has answered the one before, and never faster than its original
# timing times R, so every state is commanded however slow the CPU; --realtime: at the original timing
# times R, whether the controller keeps up or not). Waits for the player to finish, stops everything
# (also on failure or Ctrl-C) and prints where the would-be commands are. Default DIR: BAG's
# directory/replay; default model as in sim_closed_loop.sh (optcar-ft-rs if shipped, else dbm).
# FILE: extra parameters (a later file wins).
set -euo pipefail
# shellcheck source=common.sh
source "$(dirname "$0")/common.sh"

usage() { sed -n '2,15p' "$0" >&2; exit 2; }
bag="" out="" model="" rate=1.0 samples="" extra="" timeout_s=1800 lockstep_topic=/optcar/cmd
while [ $# -gt 0 ]; do
  case "$1" in
    --out) out="$2"; shift 2 ;;
    --model) model="$2"; shift 2 ;;
    --rate) rate="$2"; shift 2 ;;
    --realtime) lockstep_topic=""; shift ;;
    --samples) samples="$2"; shift 2 ;;
    --params) extra="$2"; shift 2 ;;
    --timeout) timeout_s="$2"; shift 2 ;;
    -h|--help) usage ;;
    -*) echo "replay: unknown argument '$1'" >&2; usage ;;
    *) [ -z "$bag" ] || { echo "replay: one BAG only (got '$bag' and '$1')" >&2; usage; }; bag="$1"; shift ;;
  esac
done
[ -n "$bag" ] || { echo "replay: BAG is required" >&2; usage; }
[ -e "$bag" ] || { echo "replay: bag $bag does not exist" >&2; exit 2; }
[ -z "$extra" ] || [ -f "$extra" ] || { echo "replay: parameters file $extra does not exist" >&2; exit 2; }
bag="$(cd "$(dirname "$bag")" && pwd)/$(basename "$bag")"
[ -n "$out" ] || out="$(dirname "$bag")/replay"
if [ -e "$out/bag" ]; then echo "replay: $out/bag exists; choose a new --out" >&2; exit 2; fi
mkdir -p "$out"
out="$(cd "$out" && pwd)"
[ -n "$model" ] || model="$(optcar_default_model)"
as_float() { case "$1" in *.*|*[eE]*) echo "$1" ;; *) echo "$1.0" ;; esac; }  # ROS parameters are typed
rate=$(as_float "$rate")

{
  echo "mppi_controller:"
  echo "  ros__parameters:"
  echo "    model: \"$model\""
  echo "    trigger: history            # replay: one command per replayed state"
  echo "    output_timeout: 0.0         # replay: no output stage to watch"
  [ -n "$samples" ] && echo "    mppi: {samples: $samples}"
  echo "history_buffer:"
  echo "  ros__parameters:"
  echo "    command_topic: /optcar/cmd  # replay: no output stage, so the controller's own commands"
  true
} >"$out/params.yaml"
ros_args=(--ros-args --params-file "$OPTCAR_CONFIG_DIR/sim.yaml" --params-file "$out/params.yaml")
[ -z "$extra" ] || ros_args+=(--params-file "$extra")
optcar_check_params "$OPTCAR_CONFIG_DIR/sim.yaml" "$out/params.yaml" ${extra:+"$extra"} || exit 2

echo "replay: $bag at rate $rate${lockstep_topic:+ (lockstep on $lockstep_topic)}, model $model; ROS_DOMAIN_ID $ROS_DOMAIN_ID; logs in $OPTCAR_LOG_DIR" >&2
optcar_start recorder "$OPTCAR_PYTHON" -m optcar_ros.recorder --ros-args -p "output_dir:=$out/bag" \
  -p use_sim_time:=true -p "topics:=['/optcar/cmd', '/diagnostics', '/mppi_controller/plan']"
optcar_start stack "$OPTCAR_PYTHON" -m optcar_ros.compose --nodes odom_ingest,history_buffer,mppi_controller \
  "${ros_args[@]}"
# The player starts once /odom has a subscriber; by then the recorder must record the controller's
# commands, or the first would-be commands are missing from the bag.
optcar_wait_for_log recorder "recording /optcar/cmd " 60 stack recorder || exit 1
optcar_start player "$OPTCAR_PYTHON" -m optcar_ros.player --ros-args -p "bag:=$bag" -p "rate:=$rate" \
  -p "topics:=['/odom']" -p "wait_for:=['/odom']" -p start_delay:=1.0 \
  ${lockstep_topic:+-p "lockstep_topic:=$lockstep_topic"}

optcar_supervise player "$timeout_s" stack recorder || exit 1
sleep 1  # the last states' commands are still on their way to the recorder
optcar_stop stack
optcar_stop recorder
cp "$OPTCAR_LOG_DIR"/*.log "$out/" 2>/dev/null || true
grep -h "bag_player\|finished, published" "$out/player.log" | tail -n 1 >&2 || true
grep -h "bag_recorder: wrote" "$out/recorder.log" >&2 || true
echo "replay: the would-be commands (/optcar/cmd, /diagnostics, /mppi_controller/plan) are in $out/bag"
