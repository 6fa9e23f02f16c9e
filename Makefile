# Two entry points, each sets everything up first:
#   make console   set up and start the operator console on the simulated robot
#   make test      set up and run lint, format check, type check and every test (browser test included)
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PORT ?= 8000

.PHONY: setup console test lint bench clean chromium

setup: $(STAMP)

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch is pinned here (a CPU build lies on this machine's disk); pyproject keeps a loose range.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

console: setup
	$(VENV)/bin/detect2grasp serve --backend sim --scenario base --port $(PORT)

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

# The browser test drives Debian's chromium (never `playwright install`); install it when missing (as root).
chromium:
	@command -v chromium >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq chromium >/dev/null; }

# The tests but the browser ones in two processes (pytest-xdist): they wait on the simulator, and one process kept
# one of the two cores busy. Then the browser tests, alone: beside other tests, Chromium drawing WebGL in software on
# two cores misses the tests' timeouts. Each run fails when it ran no test.
test: lint chromium
	$(PY) -m pytest -m "not browser" -n 2 --dist worksteal
	$(PY) -m pytest -m browser

bench: setup chromium
	$(PY) bench/sim.py
	$(PY) bench/detector.py
	$(PY) bench/localization.py
	$(PY) bench/planning.py
	$(PY) bench/calibration.py
	$(PY) bench/stop.py
	$(PY) bench/scene.py
	$(PY) bench/console.py

clean:
	rm -rf $(VENV) .mypy_cache .pytest_cache .ruff_cache
