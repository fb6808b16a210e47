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

# paper results sit at the top of results/ and figures/; other profiles in a subfolder
RESULTS := $(if $(filter paper,$(PROFILE)),results,results/$(PROFILE))
FIGURES := $(if $(filter paper,$(PROFILE)),figures,figures/$(PROFILE))
MODELS := models/$(PROFILE)
NOTEBOOKS := $(sort $(wildcard notebooks/0*.ipynb))
TRAIN_MINUTES ?= $(if $(filter paper path,$(PROFILE)),28,1)
# the path-safe profile (the controller's problem) trains CoCo and the regression baseline only
TRAIN_KINDS ?= $(if $(filter path,$(PROFILE)),coco regression,all)
# Figure 3 test cells: 5 steps (the trained horizon), 6-12 obstacles
GEN_DIR := $(if $(filter paper,$(PROFILE)),data/gen,data/$(PROFILE)-gen)
GEN_N := $(if $(filter paper,$(PROFILE)),1000,40)
GEN_OBSTACLES := $(if $(filter paper,$(PROFILE)),6 7 8 9 10 11 12,6 8 12)
GEN_STEPS ?= 5
GEN_SHARD := $(if $(filter paper,$(PROFILE)),500,50)
# the other horizons of Figure 3: each its own data, network and cells (`make horizon STEPS=...`)
HORIZONS := $(if $(filter paper,$(PROFILE)),7 9 11,)
GEN_MODELS := $(foreach s,$(HORIZONS),models/steps$(s))

.PHONY: env lock test lint format checksums bench-micp bench-online-solve tune-widening data audit train evaluate generalization horizon gen-cells notebooks \
	figures strategies ci-artifacts clean-env closed-loop path-safe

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

# Unit tests, then the notebooks executed end to end on the ci profile (built first if absent).
test: lint
	$(PY) -m pytest -q tests
	$(MAKE) --no-print-directory ci-artifacts PROFILE=ci
	$(PY) -m pytest -q --nbval-lax -p no:cacheprovider notebooks

ci-artifacts: evaluate generalization closed-loop

bench-micp: env
	$(PY) -m coco_core.bench micp --n 200 --out results/bench_micp.csv

# How widen_to was chosen: the 11-step training set's own test split, 1,500 problems from
# index 1,100 on (the first ~1,040 share their start states with the Figure-3 cells, which are
# drawn with the same seed) -> results/widen_dev_steps11/widen<W>_summary.csv
tune-widening: env
	for w in 0 8 16 32; do \
		$(PY) -m coco_core.evaluate --data data/steps11 --models models/steps11 --methods coco --start 1100 --n 1500 \
			--extra-solves 0 --widen-to $$w --tag widen$$w --out results/widen_dev_steps11 || exit 1; \
	done

bench-online-solve: env
	$(PY) -m coco_core.bench online-solve --n 500 --out results/bench_online_solve.csv

data: env
	@echo "== data ($(PROFILE)): ci ~1 min, paper ~25-45 min on 2 cores; resumable, rerun to continue"
	$(PY) -m coco_core.data generate --profile $(PROFILE) --workers $(WORKERS)

strategies: data
	$(PY) -m coco_core.report strategies data/$(PROFILE) --out $(RESULTS)/strategies.json

train: data
	@echo "== train ($(PROFILE)): ci ~3 min; paper ~1 h (CoCo CNN capped at $(TRAIN_MINUTES) min); skipped when trained"
	for kind in $(TRAIN_KINDS); do \
		$(PY) -m coco_core.train --data data/$(PROFILE) --model $$kind --out $(MODELS) \
			--max-minutes $(TRAIN_MINUTES) --skip-existing || exit 1; \
	done

evaluate: train
	@echo "== evaluate ($(PROFILE)): every method on the test split; ci ~1 min, paper ~15 min"
	$(PY) -m coco_core.evaluate --data data/$(PROFILE) --models $(MODELS) --out $(RESULTS)

# Test cells for one horizon (GEN_STEPS): 1,000 feasible problems per obstacle count (paper).
gen-cells: env
	for n in $(GEN_OBSTACLES); do \
		$(PY) -m coco_core.data generate --profile gen --n $(GEN_N) --shard-size $(GEN_SHARD) --steps $(GEN_STEPS) --obstacles $$n \
			--out $(GEN_DIR)/steps$(GEN_STEPS)_obs$$n --workers $(WORKERS) --no-progress || exit 1; \
	done

# Figure 3: the 5-step cells, every other horizon (paper only; each step is skipped when its
# output is complete, so with the committed data and models this is the evaluation alone)
generalization: train
	@echo "== generalization ($(PROFILE)): 5-step cells, horizons '$(HORIZONS)', then every network on its cells"
	$(MAKE) --no-print-directory gen-cells GEN_STEPS=5
	for s in $(HORIZONS); do $(MAKE) --no-print-directory horizon PROFILE=paper STEPS=$$s || exit 1; done
	$(PY) -m coco_core.evaluate --generalization $(GEN_DIR) --model-dirs $(MODELS) $(GEN_MODELS) --out $(RESULTS)

# One more horizon: training data sized by throughput (33,000 problems: 12 min at 7 steps,
# 28 at 9, ~40 at 11 on 2 workers), a CoCo CNN capped at 15 minutes, its 6-12-obstacle cells.
STEPS ?= 7
HORIZON_N ?= 33000
HORIZON_MINUTES ?= 15
horizon: env
	$(PY) -m coco_core.data generate --profile paper --n $(HORIZON_N) --steps $(STEPS) \
		--out data/steps$(STEPS) --workers $(WORKERS) --no-progress
	$(PY) -m coco_core.train --data data/steps$(STEPS) --model coco --out models/steps$(STEPS) \
		--max-minutes $(HORIZON_MINUTES) --skip-existing
	$(MAKE) --no-print-directory gen-cells PROFILE=paper GEN_STEPS=$(STEPS)

notebooks: evaluate generalization
	@echo "== notebooks ($(PROFILE)): papermill, ~1 min"
	mkdir -p build/notebooks/$(PROFILE)
	for nb in $(NOTEBOOKS); do \
		$(VENV)/bin/papermill --cwd . -p profile $(PROFILE) $$nb build/notebooks/$(PROFILE)/$$(basename $$nb) || exit 1; \
	done

figures: notebooks
	@echo "figures in $(FIGURES)/, tables in $(RESULTS)/, executed notebooks in build/notebooks/$(PROFILE)/"

# sha256 sidecars (<file>.sha256) of the checkpoints under models/, checked at every load;
# save() writes them for new checkpoints, this target for files put there by other means.
checksums: env
	$(PY) -m coco_core.models checksum $(wildcard models/*/*.pt)

# The controller in closed loop (`python -m coco_core.closed_loop`): paper = 300 test scenes of
# data/path x 40 steps, every controller (~20 min); ci = 3 scenes x 6 steps with the committed
# path-safe data and models. Controllers already complete in results/closed_loop/ are skipped.
closed-loop: env
	$(PY) -m coco_core.closed_loop --profile $(if $(filter paper,$(PROFILE)),paper,ci)

# The path-safe problem end to end: data/path (~40 min, committed), models/path, its Figure-2 row
path-safe: env
	$(MAKE) --no-print-directory evaluate PROFILE=path

audit: env
	$(PY) -m coco_core.data audit data/$(PROFILE) --sample 200 --out $(RESULTS)/audit.json

clean-env:
	rm -rf $(VENV)
