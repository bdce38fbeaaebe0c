# One virtualenv (.venv) holds everything; every target sets it up first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install system test test-fast demo bench bench-sac bench-api bench-render lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# The CPU build of torch first and pinned: an unpinned torch pulls a CUDA build of several GB.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

# apt packages (PostgreSQL) where apt exists; see scripts/system-packages.sh
system:
	scripts/system-packages.sh

test: install system
	$(PY) -m pytest -q

test-fast: install
	$(PY) -m pytest -q -m "not slow"

demo: install system
	rm -rf runs/demo
	$(VENV)/bin/cbrlhf run --env Swimmer --algo cb-rlhf --oracle --preset demo --out runs/demo

bench: bench-sac bench-api bench-render

bench-sac: install
	$(PY) -m pip install -q -e '.[dev,bench]'
	$(PY) bench/sac_speed.py

# Rollout workers: render+encode frames/s, pool scaling from 1 to 2 workers
bench-render: install system
	$(PY) bench/rollout_render.py

# Labeling API under load: needs wrk (apt) and PostgreSQL
bench-api: install system
	command -v wrk >/dev/null || (apt-get install -y -qq wrk || sudo apt-get install -y -qq wrk)
	$(PY) bench/labels_api.py

lint: install
	$(VENV)/bin/ruff check cbrlhf_core services tests bench

clean:
	rm -rf $(VENV) .pytest_cache runs
