#!/usr/bin/env bash
# The stack on the car without `ros2 launch`, with optcar_ros/config/vehicle.yaml: odom_ingest,
# history_buffer and mppi_controller composed in one process, and pwm_output in a second one, so
# that its watchdog sets neutral whatever happens to the controller's process. pwm_output starts its
# own failsafe process, which writes neutral if pwm_output itself dies (docs/deployment.md, section 7).
# The teleop node (/joy -> /optcar/teleop/cmd) runs as a third process. The car starts disengaged
# (neutral pulses) until pwm_output's ~/engage service is called with the deadman held.
#
#   launch_scripts/vehicle.sh [--params FILE] [extra --ros-args ...]
#
# Ctrl-C (or SIGTERM) stops it; pwm_output writes neutral on the way out. The car may need DDS beyond
# loopback (a base station): export ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET (or OPTCAR_DISCOVERY_RANGE) for
# that; the prelude prints the domain and range a second shell needs (`ros2 topic echo`).
set -euo pipefail
# shellcheck source=common.sh
source "$(dirname "$0")/common.sh"
params="$OPTCAR_CONFIG_DIR/vehicle.yaml"
if [ "${1:-}" = "--params" ]; then params="$2"; shift 2; fi
[ -f "$params" ] || { echo "vehicle.sh: no parameters file $params" >&2; exit 2; }
optcar_check_params "$params" || exit 2
echo "vehicle.sh: $params; ROS_DOMAIN_ID $ROS_DOMAIN_ID, discovery $ROS_AUTOMATIC_DISCOVERY_RANGE" >&2
# Output goes to this terminal. If either process ends, the other is stopped too.
"$OPTCAR_PYTHON" -m optcar_ros.pwm_output --ros-args --params-file "$params" "$@" &
OPTCAR_PIDS[pwm]=$!
"$OPTCAR_PYTHON" -m optcar_ros.compose --nodes odom_ingest,history_buffer,mppi_controller \
  --ros-args --params-file "$params" "$@" &
OPTCAR_PIDS[stack]=$!
"$OPTCAR_PYTHON" -m optcar_ros.teleop --ros-args --params-file "$params" "$@" &
OPTCAR_PIDS[teleop]=$!
status=0
wait -n "${OPTCAR_PIDS[pwm]}" "${OPTCAR_PIDS[stack]}" "${OPTCAR_PIDS[teleop]}" || status=$?
exit "$status"
