#!/usr/bin/env bash
# Print the ROS environment that the OptCar launchers use (a check that the prelude works).
set -euo pipefail
# shellcheck source=common.sh
source "$(dirname "$0")/common.sh"
echo "ROS_AUTOMATIC_DISCOVERY_RANGE=$ROS_AUTOMATIC_DISCOVERY_RANGE"
echo "ROS_DOMAIN_ID=$ROS_DOMAIN_ID"
echo "OPTCAR_ROOT=$OPTCAR_ROOT"
