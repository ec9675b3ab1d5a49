# OptCar: `make setup`, `make test`, `make demo`, `make bench`.
#
# DDS stays on this machine: every ROS process started from here (tests, launch scripts, the demo,
# CI) inherits LOCALHOST discovery and a domain ID of its own, so parallel runs do not cross and
# Fast DDS never multicasts discovery out of the network interface. This is the one place the
# variables are set for make targets; launch_scripts/common.sh does the same for the shell launchers.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
ifeq ($(origin ROS_DOMAIN_ID),undefined)
ROS_DOMAIN_ID := $(shell python3 -c 'import os; print(os.getpid() % 100 + 1)')
endif
export ROS_DOMAIN_ID

PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
SETUP_STAMP := $(VENV)/.optcar-setup.stamp
COLCON_STAMP := ros_ws/install/.optcar-colcon.stamp
PYTEST_ARGS ?=
# Worker processes of `make test` (pytest-xdist), whole files each; 1 runs the suite in this process.
TEST_WORKERS ?= 2
PYTEST_WORKERS := $(if $(filter 1,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)
# The suite starts hundreds of Python processes (nodes, launchers, CLI runs): they import the project's
# modules from bytecode written once, even where the environment asks for none (PYTHONDONTWRITEBYTECODE).
test test-fast: export PYTHONDONTWRITEBYTECODE :=

ROS_SOURCES := $(shell find optcar_ros -type f \( -name '*.py' -o -name '*.yaml' -o -name '*.xml' -o -name '*.cfg' \) -not -path '*/__pycache__/*' -not -path '*.egg-info*') \
               optcar_core/setup.py optcar_core/package.xml

.PHONY: setup lint test test-fast demo bench clean

setup: $(SETUP_STAMP) $(COLCON_STAMP)

$(SETUP_STAMP): Makefile requirements.txt optcar_core/setup.py optcar_ros/setup.py
	@test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install --quiet --disable-pip-version-check -r requirements.txt
	$(VPY) -m pip install --quiet --disable-pip-version-check --no-deps --config-settings editable_mode=compat -e optcar_core -e optcar_ros
	@touch $@

$(COLCON_STAMP): $(SETUP_STAMP) $(ROS_SOURCES)
	cd ros_ws && ../$(VENV)/bin/colcon --log-base log build --event-handlers console_direct- >/dev/null
	@touch $@

# ruff (ruff.toml: lint and import order, the whole repository) and mypy (mypy.ini: the two packages).
lint: setup
	$(VPY) -m ruff check .
	$(VPY) -m mypy

test: setup
	$(VPY) -m pytest $(PYTEST_WORKERS) $(PYTEST_ARGS)

# The edit loop: everything but the tests marked slow (the stack over DDS, long pipelines).
test-fast: setup
	$(VPY) -m pytest -m "not slow" $(PYTEST_WORKERS) $(PYTEST_ARGS)

DEMO_OUT ?= runs/demo

# The ROS closed loop of the README: the whole stack against the mock vehicle, in lockstep sim time.
demo: setup
	rm -rf $(DEMO_OUT)
	bash launch_scripts/sim_closed_loop.sh --terrain road --speed 4 --seconds 15 --out $(DEMO_OUT)

bench: setup
	$(VPY) -m optcar_core.cli bench dynamics

clean:
	rm -rf ros_ws/build ros_ws/install ros_ws/log .pytest_cache .hypothesis
