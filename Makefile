# The two entry points of the README: `make demo` and `make test`. Both create ./.venv on first use.
#
# The venv is made from Debian's /usr/bin/python3 with --system-site-packages so that Debian's
# ROS 1 Python modules (rospy, rosbag, tf2_ros) import next to the venv's own numpy.

PYTHON ?= $(shell test -x /usr/bin/python3 && echo /usr/bin/python3 || command -v python3)
VENV   ?= .venv
BIN    := $(VENV)/bin
OUT    ?= results/sim

.PHONY: demo test lint install install-dev clean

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

test: lint
	$(BIN)/pytest -q

clean:
	rm -rf $(VENV) results build *.egg-info
