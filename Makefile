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

test: lint chromium
	$(PY) -m pytest

bench: setup
	$(PY) bench/sim.py
	$(PY) bench/detector.py
	$(PY) bench/localization.py
	$(PY) bench/planning.py
	$(PY) bench/calibration.py
	$(PY) bench/console.py

clean:
	rm -rf $(VENV) .mypy_cache .pytest_cache .ruff_cache
