#!/usr/bin/env bash
# The stack on the car without `ros2 launch`: odom_ingest, history_buffer, mppi_controller and
# pwm_output composed in one process with optcar_ros/config/vehicle.yaml.
#
#   launch_scripts/vehicle.sh [--params FILE] [extra --ros-args ...]
#
# Ctrl-C (or SIGTERM) stops it; pwm_output writes neutral on the way out. The car may need DDS beyond
# loopback (a base station): set OPTCAR_DISCOVERY_RANGE=SUBNET deliberately for that.
set -euo pipefail
# shellcheck source=common.sh
source "$(dirname "$0")/common.sh"
params="$OPTCAR_CONFIG_DIR/vehicle.yaml"
if [ "${1:-}" = "--params" ]; then params="$2"; shift 2; fi
[ -f "$params" ] || { echo "vehicle.sh: no parameters file $params" >&2; exit 2; }
echo "vehicle.sh: $params; ROS_DOMAIN_ID $ROS_DOMAIN_ID, discovery $ROS_AUTOMATIC_DISCOVERY_RANGE" >&2
"$OPTCAR_PYTHON" -m optcar_ros.compose --ros-args --params-file "$params" "$@" &  # output to this terminal
OPTCAR_PIDS[stack]=$!
status=0
wait "${OPTCAR_PIDS[stack]}" || status=$?
unset "OPTCAR_PIDS[stack]"
exit "$status"
