# Common prelude of every OptCar launch script: source it, don't run it.
#
# - keeps DDS discovery on this machine (LOCALHOST) and gives the run a domain ID of its own
#   (0-101) unless the caller chose one, so that parallel runs do not cross;
# - finds the repository, its virtual environment and the colcon install of ros_ws.
# On the vehicle, where the car may need to talk to a base station, set the deliberate opt-out
# OPTCAR_DISCOVERY_RANGE=SUBNET (or SYSTEM_DEFAULT); an inherited ROS_AUTOMATIC_DISCOVERY_RANGE is
# overridden so that nothing leaves the machine by accident.

export ROS_AUTOMATIC_DISCOVERY_RANGE="${OPTCAR_DISCOVERY_RANGE:-LOCALHOST}"
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
  ROS_DOMAIN_ID=$(( ($$ % 100) + 1 ))
fi
export ROS_DOMAIN_ID
case "$ROS_DOMAIN_ID" in
  ''|*[!0-9]*) echo "optcar: ROS_DOMAIN_ID must be an integer in 0-101, got '$ROS_DOMAIN_ID'" >&2; return 2 ;;
esac
if [ "$ROS_DOMAIN_ID" -gt 101 ]; then
  echo "optcar: ROS_DOMAIN_ID must be in 0-101, got $ROS_DOMAIN_ID" >&2
  return 2
fi

OPTCAR_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export OPTCAR_ROOT
OPTCAR_PYTHON="${OPTCAR_PYTHON:-$OPTCAR_ROOT/.venv/bin/python}"
if [ ! -x "$OPTCAR_PYTHON" ]; then
  echo "optcar: no virtual environment at $OPTCAR_ROOT/.venv; run 'make setup' first" >&2
  return 2
fi
export OPTCAR_PYTHON
OPTCAR_CONFIG_DIR="$OPTCAR_ROOT/optcar_ros/config"
export OPTCAR_CONFIG_DIR
