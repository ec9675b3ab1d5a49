#!/bin/bash
# Sources ROS and the OptCar workspace, then runs the command (default: the vehicle launch file).
set -e
# shellcheck disable=SC1091
source "/opt/ros/${ROS_DISTRO:-jazzy}/setup.bash"
# shellcheck disable=SC1091
source /opt/optcar/ws/install/setup.bash
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
  echo "optcar: ROS_DOMAIN_ID is not set; set it per car (docker run -e ROS_DOMAIN_ID=N)" >&2
  exit 2
fi
exec "$@"
