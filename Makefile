# Two commands do everything on a fresh machine (Python >= 3.10, x86_64):
#   make demo   - set up .venv and run the end-to-end demo on a synthetic bench
#   make test   - set up .venv and run lint, type checks and the whole test suite
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

# DDS discovery stays on this machine; the tests and the demo pick their own ROS_DOMAIN_ID.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST

.PHONY: setup test lint demo bench colcon clean

$(STAMP): setup.py setup.cfg package.xml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[ros,plot,test,dev,fleet]'
	touch $(STAMP)

setup: $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check drift_observer test benchmarks
	$(VENV)/bin/mypy

test: lint
	$(PY) -m pytest
	bash test/colcon_check.sh

demo: $(STAMP)
	$(VENV)/bin/drift-observer demo

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

# Build and test the package the ROS way, in a throw-away colcon workspace.
colcon: $(STAMP)
	bash test/colcon_check.sh

clean:
	rm -rf $(VENV) build install log *.egg-info demo_out
