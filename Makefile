# One virtualenv (.venv) holds everything; every target sets it up first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install system test test-fast compose-test demo bench bench-sac bench-api bench-render bench-hypergrad bench-table1 bench-table1-medium bench-table1-medium-dual-ascent bench-sac-learning bench-learning bench-lower-level bench-lower-level-tune bench-bilevel lint clean

RUN_STAMP := $(VENV)/.installed-run

# What running needs (the demo): torch and the package's own dependencies
$(RUN_STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# The CPU build of torch first and pinned: an unpinned torch pulls a CUDA build of several GB.
	scripts/pip-install.sh $(PY) torch==2.13.0
	scripts/pip-install.sh $(PY) -e .
	touch $(RUN_STAMP)

# ... and what testing adds (pytest, playwright, schemathesis, ruff)
$(STAMP): $(RUN_STAMP)
	scripts/pip-install.sh $(PY) -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

# apt packages (PostgreSQL) where apt exists; see scripts/system-packages.sh
system:
	scripts/system-packages.sh

test: install system
	$(PY) -m pytest -q

test-fast: install
	$(PY) -m pytest -q -m "not slow"

# The container test alone: the image built with the Dockerfile and docker-compose.yml run in
# containers (needs root to start dockerd; ~6 min on 2 cores from cold, ~3 min cached)
compose-test: install system
	$(PY) -m pytest -q -m docker

# the demo needs only the Python packages for running and the rendering libraries
demo: $(RUN_STAMP)
	scripts/system-packages.sh render
	rm -rf runs/demo
	$(VENV)/bin/cbrlhf run --env Swimmer --algo cb-rlhf --oracle --preset demo --out runs/demo --clip-size 128

# Every benchmark; the learning one (Table 1, 17-40 min on 2 cores) with TABLE1=1.
# Each prints its headline figure as name=value on its last line.
bench: bench-sac bench-api bench-render bench-hypergrad
ifeq ($(TABLE1),1)
bench: bench-table1
endif

bench-sac: install
	scripts/pip-install.sh $(PY) -e '.[dev,bench]'
	$(PY) bench/sac_speed.py

# Rollout workers: render+encode frames/s, pool scaling from 1 to 2 workers
bench-render: install system
	$(PY) bench/rollout_render.py

# Labeling API under load: needs wrk (apt) and PostgreSQL
bench-api: install system
	command -v wrk >/dev/null || (apt-get install -y -qq wrk || sudo apt-get install -y -qq wrk)
	$(PY) bench/labels_api.py

# One hypergradient step against labelled pairs and network size; its share of an iteration
bench-hypergrad: install
	$(PY) bench/hypergrad.py

# Learning parity of our SAC with Stable-Baselines3's (HalfCheetah, Hopper, 3 seeds each,
# ~15 min on 2 cores at 20k steps; resumes an interrupted run)
bench-sac-learning: install
	scripts/pip-install.sh $(PY) -e '.[dev,bench]'
	$(PY) bench/sac_learning.py

# Every algorithm and the upper bounds on the medium preset, HalfCheetah and Swimmer, 3 seeds
# (~1.5 h on 2 cores; resumes); writes docs/results/learning-medium.md
bench-learning: install
	$(PY) bench/learning.py

# The lower level's levers on sac-lag at the medium preset, tuning seeds 100-102 (hours on 2
# cores; resumes); writes docs/results/lower-level-tuning.md
bench-lower-level-tune: install
	$(PY) bench/lower_level.py --tune

# The reported seeds: dual ascent against the default chosen on the tuning seeds, and the
# learned-cost methods on it; writes docs/results/lower-level.md (resumes when interrupted)
bench-lower-level: install
	$(PY) bench/lower_level.py

# What the bi-level terms add (after bench-lower-level): the bound on the path through lambda*
# on tuning seeds, then (once its choice is the default) CB-RLHF against upper.bilevel=false,
# Safe RLHF and PARL on seeds 0-4, then the rollout estimator on Ray; writes
# docs/results/bilevel-ablation.md (resumes)
bench-bilevel: install
	$(PY) bench/bilevel.py

# Table 1 on configs/table1-small.yaml: runs the sweep, writes docs/results/table1.md
bench-table1: install
	$(PY) bench/table1.py

# Table 1 at the medium budget on the default lower level: configs/table1-medium.yaml, 120 runs
# (the bi-level ablation row with the five algorithms)
# (hours on 2 cores; run it again after an interruption and it resumes; the runs that
# bench-lower-level and bench-bilevel made with the same settings are reused), report in
# docs/results/table1-medium-early-termination.md
bench-table1-medium: install
	$(PY) bench/table1.py --config configs/table1-medium.yaml \
		--out bench/results/table1-medium-early-termination \
		--doc docs/results/table1-medium-early-termination.md \
		--against configs/table1-medium-dual-ascent.yaml bench/results/table1-medium

# The same grid on Algorithm 1's dual ascent, the lower level before (docs/results/table1-medium.md)
bench-table1-medium-dual-ascent: install
	$(PY) bench/table1.py --config configs/table1-medium-dual-ascent.yaml \
		--out bench/results/table1-medium --doc docs/results/table1-medium.md

lint: install
	$(VENV)/bin/ruff check cbrlhf_core services tests bench

clean:
	rm -rf $(VENV) .pytest_cache runs
