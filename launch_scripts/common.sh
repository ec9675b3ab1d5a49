# Common prelude of every OptCar launch script: source it, don't run it.
#
# - DDS discovery: OPTCAR_DISCOVERY_RANGE if set, else an exported ROS_AUTOMATIC_DISCOVERY_RANGE,
#   else LOCALHOST (nothing leaves the machine unless someone chose it). The domain ID: an exported
#   ROS_DOMAIN_ID (0-101), else one picked for this run, so that parallel runs do not cross.
#   Both are printed on stderr with the line that puts a second shell (`ros2 topic echo`) on the
#   same graph. `make` and the tests export LOCALHOST and a domain of their own.
# - finds the repository, its virtual environment and the colcon install of ros_ws.

if [ -n "${OPTCAR_DISCOVERY_RANGE:-}" ]; then
  ROS_AUTOMATIC_DISCOVERY_RANGE="$OPTCAR_DISCOVERY_RANGE"; optcar_range_from="OPTCAR_DISCOVERY_RANGE"
elif [ -n "${ROS_AUTOMATIC_DISCOVERY_RANGE:-}" ]; then
  optcar_range_from="exported"
else
  ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST; optcar_range_from="default"
fi
case "$ROS_AUTOMATIC_DISCOVERY_RANGE" in
  LOCALHOST|SUBNET|SYSTEM_DEFAULT|OFF) ;;
  *) echo "optcar: ROS_AUTOMATIC_DISCOVERY_RANGE ($optcar_range_from) must be LOCALHOST, SUBNET, SYSTEM_DEFAULT or OFF, got '$ROS_AUTOMATIC_DISCOVERY_RANGE'" >&2; return 2 ;;
esac
export ROS_AUTOMATIC_DISCOVERY_RANGE
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
  ROS_DOMAIN_ID=$(( ($$ % 100) + 1 )); optcar_domain_from="picked for this run"
else
  optcar_domain_from="exported"
fi
export ROS_DOMAIN_ID
case "$ROS_DOMAIN_ID" in
  ''|*[!0-9]*) echo "optcar: ROS_DOMAIN_ID must be an integer in 0-101, got '$ROS_DOMAIN_ID'" >&2; return 2 ;;
esac
if [ "$ROS_DOMAIN_ID" -gt 101 ]; then
  echo "optcar: ROS_DOMAIN_ID must be in 0-101, got $ROS_DOMAIN_ID" >&2
  return 2
fi
echo "optcar: ROS_DOMAIN_ID=$ROS_DOMAIN_ID ($optcar_domain_from), ROS_AUTOMATIC_DISCOVERY_RANGE=$ROS_AUTOMATIC_DISCOVERY_RANGE ($optcar_range_from); a second shell joins with: export ROS_DOMAIN_ID=$ROS_DOMAIN_ID ROS_AUTOMATIC_DISCOVERY_RANGE=$ROS_AUTOMATIC_DISCOVERY_RANGE" >&2
unset optcar_range_from optcar_domain_from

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

# The controller's default model (optcar_core.models.shipped): OptCar FT-RS when the package ships
# it, else DBM-MPPI. One place for the choice; the launchers and the node config ask here.
optcar_default_model() {
  "$OPTCAR_PYTHON" -c 'from optcar_core.models.shipped import default_model; print(default_model())'
}

# The figure-8 amplitude for a terrain (optcar_core.defaults.figure8_amplitude): one place for the rule.
optcar_figure8_amplitude() { "$OPTCAR_PYTHON" -m optcar_core.defaults amplitude "$1"; }

# optcar_check_params FILE...   the parameters files, in --params-file order, before anything starts:
#   an unknown node section or an override that rcl would drop is an error (exit 2), one line each
optcar_check_params() { "$OPTCAR_PYTHON" -m optcar_ros.params_files "$@"; }

# --- process management: every process a launcher starts is stopped when it exits --------------
# optcar_start NAME CMD...   start CMD in the background, its output in $OPTCAR_LOG_DIR/NAME.log
# optcar_stop NAME           SIGINT, then SIGTERM, then SIGKILL, a few seconds apart
# The EXIT/INT/TERM trap stops whatever is still running, also on failure or Ctrl-C.
OPTCAR_LOG_DIR="${OPTCAR_LOG_DIR:-$(mktemp -d -t optcar-logs.XXXXXX)}"
export OPTCAR_LOG_DIR
declare -gA OPTCAR_PIDS=()

optcar_start() {
  local name="$1"; shift
  "$@" >"$OPTCAR_LOG_DIR/$name.log" 2>&1 &
  OPTCAR_PIDS[$name]=$!
}

optcar_alive() { kill -0 "${OPTCAR_PIDS[$1]}" 2>/dev/null; }

optcar_stop() {
  local name="$1" pid="${OPTCAR_PIDS[$1]:-}" sig waited
  [ -n "$pid" ] || return 0
  for sig in INT TERM KILL; do
    kill -0 "$pid" 2>/dev/null || break
    kill -s "$sig" "$pid" 2>/dev/null || true
    for waited in 1 2 3 4 5 6 7 8 9 10; do
      kill -0 "$pid" 2>/dev/null || break
      sleep 0.5
    done
  done
  wait "$pid" 2>/dev/null || true
  unset "OPTCAR_PIDS[$name]"
}

optcar_stop_all() {
  local name
  for name in "${!OPTCAR_PIDS[@]}"; do optcar_stop "$name"; done
}

# optcar_wait_for_log NAME PATTERN SECONDS WATCHED...
#   until NAME's log holds PATTERN; fails (status 1, with the log tail) if a WATCHED process stops
#   first or SECONDS pass
optcar_wait_for_log() {
  local name="$1" pattern="$2" seconds="$3" watched ticks=0; shift 3
  until grep -q -- "$pattern" "$OPTCAR_LOG_DIR/$name.log" 2>/dev/null; do
    for watched in "$@"; do
      if ! optcar_alive "$watched"; then
        echo "optcar: the $watched process stopped while waiting for '$pattern' in $name's log" >&2
        optcar_log_tail "$watched"; return 1
      fi
    done
    if [ "$ticks" -ge $((seconds * 20)) ]; then
      echo "optcar: no '$pattern' in $name's log within $seconds s" >&2; optcar_log_tail "$name"; return 1
    fi
    sleep 0.05; ticks=$((ticks + 1))
  done
}

# optcar_supervise MAIN SECONDS WATCHED...
#   until the MAIN process exits (returning its status); fails (status 1, with the log tail) if a
#   WATCHED process stops first or SECONDS pass
optcar_supervise() {
  local main="$1" seconds="$2" watched start=$SECONDS status=0 line shown=""; shift 2
  while optcar_alive "$main"; do
    # the main process's newest "progress:" log line (mock_vehicle logs one every 2.5 s simulated)
    line=$(tail -n 100 "$OPTCAR_LOG_DIR/$main.log" 2>/dev/null | grep -a -o "progress: .*" | tail -n 1)
    if [ -n "$line" ] && [ "$line" != "$shown" ]; then echo "optcar: $main $line" >&2; shown="$line"; fi
    for watched in "$@"; do
      if ! optcar_alive "$watched"; then
        echo "optcar: the $watched process stopped before $main completed" >&2
        optcar_log_tail "$watched"; return 1
      fi
    done
    if [ $((SECONDS - start)) -gt "$seconds" ]; then
      echo "optcar: $main did not complete within $seconds s" >&2; optcar_log_tail "$main"; return 1
    fi
    sleep 0.2
  done
  wait "${OPTCAR_PIDS[$main]}" || status=$?
  unset "OPTCAR_PIDS[$main]"
  [ "$status" -eq 0 ] || { echo "optcar: $main failed (status $status)" >&2; optcar_log_tail "$main"; }
  return "$status"
}

optcar_log_tail() { echo "--- $1 (last lines of $OPTCAR_LOG_DIR/$1.log)" >&2; tail -n 25 "$OPTCAR_LOG_DIR/$1.log" >&2 || true; }

trap 'optcar_stop_all' EXIT
trap 'optcar_stop_all; exit 130' INT
trap 'optcar_stop_all; exit 143' TERM
