# Two commands do everything on a fresh machine (Python 3.10-3.12, x86_64):
#   make demo   - set up .venv from the lock file and run the end-to-end demo on a synthetic bench
#   make test   - set up .venv from the lock file and run lint, type checks and the whole suite
# Every package both install, tools included, is pinned with its hashes in requirements/dev.lock
# (`make lock` regenerates it from setup.py and requirements/tools.in; docs/install.md).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
LOCK   := requirements/dev.lock
LATEST := .venv-latest

# DDS discovery stays on this machine; the tests and the demo pick their own ROS_DOMAIN_ID.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST

.PHONY: setup test lint demo bench colcon lock test-latest clean

# Installs only what the lock names (pip's hash-checking mode refuses anything else), then the
# package itself, editable, without build isolation (its build backend is the locked setuptools).
$(STAMP): $(LOCK) setup.py setup.cfg package.xml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --require-hashes -r $(LOCK)
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -m pip check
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

# The newest releases the ranges of setup.py allow, pinned again with their hashes.
lock: $(STAMP)
	$(VENV)/bin/uv pip compile setup.py requirements/tools.in --all-extras --universal \
	    --python-version 3.10 --generate-hashes --no-header --upgrade -o $(LOCK)

# Informational, not in CI: the newest releases (not the lock) in a venv of their own, so the
# next break shows here before a user sees it (docs/install.md says what to do when it fails).
test-latest:
	rm -rf $(LATEST)
	$(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install --quiet --upgrade pip setuptools wheel
	$(LATEST)/bin/python -m pip install --quiet --upgrade -e '.[ros,plot,mdf,fleet,test,dev]'
	$(LATEST)/bin/python -m pip list --format=freeze > $(LATEST)/versions.txt
	$(LATEST)/bin/ruff check drift_observer test benchmarks
	$(LATEST)/bin/mypy
	$(LATEST)/bin/python -m pytest
	VENV=$(LATEST) bash test/colcon_check.sh

# Every figure the docs show, made again by the package's own commands on its built-in
# synthetic benches (no recording of a real bench): docs/demo.png is the demo's plot (its
# offline part, no DDS), docs/fleet.png the fleet of docs/fleet.md. Commit what it writes.
FIGURES := build/docs-figures

.PHONY: docs-figures
docs-figures: $(STAMP)
	rm -rf $(FIGURES) && mkdir -p $(FIGURES)
	$(VENV)/bin/drift-observer demo --offline-only --no-map --out $(FIGURES)/demo
	cp $(FIGURES)/demo/demo.png docs/demo.png
	$(VENV)/bin/drift-observer synth $(FIGURES)/dept --scenario soi-steps --fleet 24 \
	    --benches 3 --duration 300
	$(VENV)/bin/drift-observer fleet $(FIGURES)/dept $(FIGURES)/dept_out --identify
	cp $(FIGURES)/dept_out/fleet.png docs/fleet.png

clean:
	rm -rf $(VENV) $(LATEST) build install log *.egg-info demo_out
