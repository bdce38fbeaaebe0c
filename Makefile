# One virtualenv (.venv) holds everything; every target sets it up first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install test test-fast demo bench lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# The CPU build of torch first and pinned: an unpinned torch pulls a CUDA build of several GB.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

test: install
	$(PY) -m pytest -q

test-fast: install
	$(PY) -m pytest -q -m "not slow"

demo: install
	rm -rf runs/demo
	$(VENV)/bin/cbrlhf train --env Swimmer --algo cb-rlhf --preset demo --out runs/demo

bench: install
	$(PY) -m pip install -q -e '.[dev,bench]'
	$(PY) bench/sac_speed.py

lint: install
	$(VENV)/bin/ruff check cbrlhf_core services tests bench

clean:
	rm -rf $(VENV) .pytest_cache runs
