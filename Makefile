# The two entry points of the README: `make demo` and `make test`. Both create ./.venv on first use.
#
# The venv is made from Debian's /usr/bin/python3 with --system-site-packages so that Debian's
# ROS 1 Python modules (rospy, rosbag, tf2_ros) import next to the venv's own numpy.
#
# ROS 2 gets a venv of its own, ./.venv-ros2 (same Python, WITHOUT --system-site-packages):
# the ROS 2 Kilted wheels of lineslam[ros2] install message packages (sensor_msgs,
# rosgraph_msgs, ...) of the same names as Debian's ROS 1 ones, and either side breaks the other
# in one environment. `make test` runs the ROS 2 tests (tests/ros2, marker ros2) there and
# everything else in ./.venv.

PYTHON ?= $(shell test -x /usr/bin/python3 && echo /usr/bin/python3 || command -v python3)
VENV   ?= .venv
BIN    := $(VENV)/bin
OUT    ?= results/sim
VENV2  ?= .venv-ros2
BIN2   := $(VENV2)/bin
# pytest's temporary folder for the ROS 2 tests: their own, so no other pytest run can prune it
ROS2_TMP ?= $(CURDIR)/.pytest-ros2

.PHONY: demo test test-ros2 venv-ros2 lint install install-dev clean

$(BIN)/python:
	$(PYTHON) -m venv --system-site-packages $(VENV) || { \
	  echo "venv failed; installing python3-venv" >&2; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv && \
	  $(PYTHON) -m venv --system-site-packages $(VENV); }
	$(BIN)/python -m pip install -q --upgrade pip

install: $(BIN)/python
	$(BIN)/pip install -q -e .

install-dev: $(BIN)/python
	$(BIN)/pip install -q -e '.[dev,all]'

demo: install
	$(BIN)/lineslam run --out $(OUT)

lint: install-dev
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/mypy src/lineslam

$(BIN2)/python:
	$(PYTHON) -m venv $(VENV2)
	$(BIN2)/python -m pip install -q --upgrade pip

$(VENV2)/.installed: pyproject.toml | $(BIN2)/python
	$(BIN2)/pip install -q -e '.[dev,ros2]'
	touch $@

venv-ros2: $(VENV2)/.installed

test: lint
	$(BIN)/pytest -q -m "not ros2"
	$(MAKE) test-ros2

test-ros2: venv-ros2
	$(BIN2)/pytest -q -m ros2 tests/ros2 --basetemp=$(ROS2_TMP)

clean:
	rm -rf $(VENV) $(VENV2) $(ROS2_TMP) results build *.egg-info
