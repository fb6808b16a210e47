# coco: every step of the artifact is a target. `make test` and `make figures` need nothing
# installed beforehand: both build .venv from environment.lock first.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
PROFILE ?= ci
WORKERS ?= 2
export OMP_NUM_THREADS ?= 1
export MKL_NUM_THREADS ?= 1

.PHONY: env lock test lint format bench-micp bench-online-solve data audit clean-env

# The venv is rebuilt only when the lock changes; the stamp makes `make env` idempotent.
$(VENV)/.stamp: environment.lock pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) on PATH"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --require-hashes --no-deps -r environment.lock
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $@

env: $(VENV)/.stamp

# Re-resolve the lock from requirements.in (needs pip-tools; not part of the normal flow).
lock:
	$(PY) -m pip install --quiet pip-tools
	$(VENV)/bin/pip-compile --generate-hashes --no-emit-index-url --no-emit-find-links \
		--strip-extras --allow-unsafe -o environment.lock requirements.in

lint: env
	$(VENV)/bin/ruff check coco_core tests
	$(VENV)/bin/ruff format --check coco_core tests

format: env
	$(VENV)/bin/ruff format coco_core tests
	$(VENV)/bin/ruff check --fix coco_core tests

test: lint
	$(PY) -m pytest -q tests

bench-micp: env
	$(PY) -m coco_core.bench micp --n 200 --out results/bench_micp.csv

bench-online-solve: env
	$(PY) -m coco_core.bench online-solve --n 500 --out results/bench_online_solve.csv

data: env
	$(PY) -m coco_core.data generate --profile $(PROFILE) --workers $(WORKERS)

audit: env
	$(PY) -m coco_core.data audit data/$(PROFILE) --sample 200

clean-env:
	rm -rf $(VENV)
