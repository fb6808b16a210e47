# coco: every step of the artifact is a file target, so make skips what is current.
# `make test` and `make figures` need nothing installed beforehand: both build .venv from
# environment.lock first. `make figures` is the paper (the committed data and models);
# PROFILE=ci is the toy-scale smoke run that `make test` (and so CI) uses.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
PROFILE ?= paper
WORKERS ?= 2
export OMP_NUM_THREADS ?= 1
export MKL_NUM_THREADS ?= 1

# ---- Output layout: defined once, in coco_core/layout.py (report.artifact_paths reads it too).
# DATA MODELS RESULTS FIGURES GEN (test cells) NOTEBOOKS (executed) HTML; H_* are the patterns
# of the horizon profiles steps<S> (data/steps%, models/steps%).
$(foreach a,$(shell $(PYTHON) coco_core/layout.py $(PROFILE)) $(shell $(PYTHON) coco_core/layout.py 'steps%' H_),$(eval $(a)))
ifeq ($(RESULTS),)
$(error could not read the layout from coco_core/layout.py: need $(PYTHON) on PATH)
endif

# ---- Sizes per profile.
IS_PAPER := $(filter paper,$(PROFILE))
IS_PATH := $(filter path,$(PROFILE))
TRAIN_MINUTES ?= $(if $(IS_PAPER)$(IS_PATH),28,1)
# the path-safe profile (the controller's problem: data/path, models/path) trains CoCo and the
# regression baseline only
KINDS := $(if $(IS_PATH),coco regression,coco fixed regression knn global)
# Figure 3 test cells: 6-12 obstacles (paper), 1,000 feasible problems each
GEN_N := $(if $(IS_PAPER),1000,40)
GEN_OBSTACLES := $(if $(IS_PAPER),6 7 8 9 10 11 12,6 8 12)
GEN_SHARD := $(if $(IS_PAPER),500,50)
GEN_STEPS ?= 5
# the ci profile's scenes are the first of the paper's (the same seed, sampler and SCIP
# settings), and its test cells the first of the committed cells': their rows are taken from
# the committed data instead of being solved again (the same labels on every machine); the
# solving itself is tested by the unit tests
IS_CI := $(filter ci,$(PROFILE))
ROWS_FROM := $(if $(IS_CI),--rows-from data/paper)
GEN_ROWS_FROM = $(if $(IS_CI),$(if $(wildcard data/gen/steps$(1)/manifest.json),--rows-from data/gen/steps$(1)))
# the other horizons of Figure 3: each its own data, network and cells (`make horizon STEPS=...`)
HORIZONS := $(if $(IS_PAPER),7 9 11,)
STEPS ?= 7
HORIZON_N ?= 33000
HORIZON_MINUTES ?= 15
NB_NAMES := 00_coco_on_one_problem 01_dataset 02_training 03_figure2 04_figure3 05_closed_loop 06_cartpole \
	07_grasping 08_coverage 09_bring_your_own

# ---- File targets. A dataset is current when its manifest says complete (an interrupted
# run is resumed); everything else when it is newer than its inputs.
incomplete = $(if $(shell grep -qs '"complete": true' $(1)/manifest.json && echo y),,FORCE)
gen_cells = $(foreach n,$(GEN_OBSTACLES),$(GEN)/steps$(1)_obs$(n)/manifest.json)
STAMP := $(VENV)/.stamp
DATA_DONE := $(DATA)/manifest.json
MODEL_FILES := $(KINDS:%=$(MODELS)/%.metrics.json)
FIG2 := $(RESULTS)/fig2_summary.csv $(RESULTS)/fig2_per_problem.parquet $(RESULTS)/fig2_meta.json
FIG3 := $(RESULTS)/fig3_generalization.csv $(RESULTS)/fig3_per_problem.parquet
CELLS := $(call gen_cells,5) $(foreach s,$(HORIZONS),$(call gen_cells,$(s)))
HORIZON_DATA := $(HORIZONS:%=$(H_DATA)/manifest.json)
HORIZON_MODELS := $(HORIZONS:%=$(H_MODELS)/coco.metrics.json)
NB_STAMPS := $(NB_NAMES:%=build/stamps/$(PROFILE)/%.done)
HTML_PAGES := $(NB_NAMES:%=$(HTML)/%.html)

.PHONY: env lock test lint format checksums bench-micp bench-online-solve bench-pinned bench-pinned-candidates bench-online agree-online bench-ab bench-engines bench-repair tune-widening gurobi gurobi-tune fig2-gurobi \
	data audit \
	train evaluate generalization horizon gen-cells notebooks walkthrough check-reproduction reproduce-from-scratch figures strategies ci-artifacts \
	html check-html nbval test-unit test-notebooks test-html clean-env closed-loop closed-loop-scenarios profile coverage cartpole cartpole-data cartpole-models cartpole-tune cartpole-tail grasping \
	cvxpy-bench cvxpy-roundtrip cvxpy-pwa FORCE
# every file target is kept (none is an intermediate make may delete)
.SECONDARY:
.SECONDEXPANSION:
FORCE:

# ---- Environment: rebuilt only when the lock changes. No bytecode is compiled at install time
# (--no-compile): Python compiles the modules it imports when it first imports them, a fraction of
# the packages' files.
$(STAMP): environment.lock pyproject.toml $(wildcard coco_core/native/*.c)
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) on PATH"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --no-compile --disable-pip-version-check --require-hashes --no-deps -r environment.lock
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -m coco_core.native
	touch $@

env: $(STAMP)

# Re-resolve the lock from requirements.in (needs pip-tools; not part of the normal flow).
lock:
	$(PY) -m pip install --quiet pip-tools
	$(VENV)/bin/pip-compile --generate-hashes --no-emit-index-url --no-emit-find-links \
		--strip-extras --allow-unsafe -o environment.lock requirements.in

# ---- Checks.
lint: env
	$(PY) -m ruff check coco_core bench tools tests
	$(PY) -m ruff format --check coco_core bench tools tests

format: env
	$(PY) -m ruff format coco_core bench tools tests
	$(PY) -m ruff check --fix coco_core bench tools tests

# Ruff; then TEST_JOBS jobs at a time (default: the CPUs this process may use), each one's output
# printed when it ends: the unit tests; the ci-profile data, models and results the notebooks read
# (built first if absent) and every notebook executed once, by nbval, on the ci profile
# (`make nbval PROFILE=ci`); the HTML pages of the committed paper notebooks checked in a headless
# Chromium (skipped without one). The unit tests share the machine with the notebooks' work
# (faster than one after the other; the times are in the CHANGELOG); the test that drives the
# committed controller on the clock gives it 50 ms a step for that.
TEST_JOBS ?= $(shell nproc 2>/dev/null || echo 2)
test: lint
	$(MAKE) --no-print-directory -j$(TEST_JOBS) --output-sync=target test-unit test-notebooks test-html

test-unit: | $(STAMP)
	$(PY) -m pytest -q tests

test-notebooks: | $(STAMP)
	$(MAKE) --no-print-directory nbval PROFILE=ci

test-html: | $(STAMP)
	$(MAKE) --no-print-directory check-html PROFILE=paper

ci-artifacts: evaluate generalization closed-loop coverage

# ---- Data.
data: $(DATA_DONE)
$(DATA_DONE): $$(call incomplete,$(DATA)) | $(STAMP)
	@echo "== data ($(PROFILE)): ci seconds (rows from data/paper), paper ~25-45 min on 2 cores; resumable, rerun to continue"
	$(PY) -m coco_core generate --system free_flyer --profile $(PROFILE) --out $(DATA) --workers $(WORKERS) \
		$(ROWS_FROM)

strategies: $(RESULTS)/strategies.json
$(RESULTS)/strategies.json: $(DATA_DONE) | $(STAMP)
	$(PY) -m coco_core.systems.free_flyer.figures strategies $(DATA) --out $@

audit: $(RESULTS)/audit.json
$(RESULTS)/audit.json: $(DATA_DONE) | $(STAMP)
	$(PY) -m coco_core.systems.free_flyer.data audit $(DATA) --sample 200 --out $@

# Test cells <GEN>/steps<S>_obs<N>: GEN_N feasible problems per obstacle count.
$(GEN)/steps%/manifest.json: $$(call incomplete,$$(@D)) | $(STAMP)
	s=$*; $(PY) -m coco_core generate --system free_flyer --profile gen --n $(GEN_N) --shard-size $(GEN_SHARD) \
		--steps $${s%%_obs*} --obstacles $${s##*_obs} --out $(@D) --workers $(WORKERS) --no-progress \
		$(call GEN_ROWS_FROM,$*)

gen-cells: $(call gen_cells,$(GEN_STEPS))

# ---- Training. Each kind is skipped by `coco_core train` itself when its checkpoint was trained
# on this dataset with these arguments; KNN stores its training set, so it is not committed and
# is refit in seconds (its committed metrics stay as they are when the refit reproduces them).
train: $(MODEL_FILES) $(if $(IS_PATH),,$(MODELS)/knn.pt)
$(MODEL_FILES) &: $(DATA_DONE) | $(STAMP)
	@echo "== train ($(PROFILE)): ci ~3 min; paper ~1 h, path ~35 min (CoCo CNN capped at $(TRAIN_MINUTES) min)"
	$(PY) -m coco_core train --system free_flyer --data $(DATA) --model $(if $(IS_PATH),coco,all) --out $(MODELS) \
		--max-minutes $(TRAIN_MINUTES) --skip-existing
	$(if $(IS_PATH),$(PY) -m coco_core train --system free_flyer --data $(DATA) --model regression --out $(MODELS) \
		--max-minutes $(TRAIN_MINUTES) --skip-existing)
$(MODELS)/knn.pt: | $(MODEL_FILES)
	$(PY) -m coco_core train --system free_flyer --data $(DATA) --model knn --out $(MODELS) \
		--max-minutes $(TRAIN_MINUTES) --skip-existing

# ---- Figure 2: every method on the test split (re-measures every timing when it runs).
evaluate: $(FIG2)
$(FIG2) &: $(MODEL_FILES) $(DATA_DONE) | $(STAMP)
	@echo "== evaluate ($(PROFILE)): every method on the test split; ci ~1 min, paper ~6 min"
	$(if $(IS_PATH),,$(MAKE) --no-print-directory $(MODELS)/knn.pt)
	$(PY) -m coco_core evaluate --system free_flyer --data $(DATA) --models $(MODELS) --out $(RESULTS)

# ---- Figure 3: the 5-step cells and every other horizon (paper only), every network on its
# cells. With the committed data and models, only what is missing or older than its inputs runs.
# GEN_REPAIR=1 (the paper profile's default, as committed; GEN_REPAIR= leaves it out) adds a
# further row per cell: the CNN with relax-and-branch repair (the other rows are computed as
# without it)
GEN_REPAIR ?= $(if $(IS_PAPER),1,)
generalization: $(FIG3)
$(FIG3) &: $(CELLS) $(HORIZON_DATA) $(HORIZON_MODELS) $(MODELS)/coco.metrics.json $(MODELS)/fixed.metrics.json | $(STAMP)
	@echo "== generalization ($(PROFILE)): horizons 5 $(HORIZONS), every network on its cells"
	$(PY) -m coco_core evaluate --system free_flyer --generalization $(GEN) --out $(RESULTS) \
		--model-dirs $(MODELS) $(foreach s,$(HORIZONS),$(subst %,$(s),$(H_MODELS))) $(if $(GEN_REPAIR),--repair,)

# One more horizon: training data sized by throughput (33,000 problems: 12 min at 7 steps,
# 28 at 9, ~40 at 11 on 2 workers), a CoCo CNN capped at 15 minutes, its 6-12-obstacle cells.
horizon: $(subst %,$(STEPS),$(H_DATA))/manifest.json $(subst %,$(STEPS),$(H_MODELS))/coco.metrics.json \
	$(call gen_cells,$(STEPS))
$(H_DATA)/manifest.json: $$(call incomplete,$$(@D)) | $(STAMP)
	$(PY) -m coco_core generate --system free_flyer --profile paper --n $(HORIZON_N) --steps $* --out $(@D) \
		--workers $(WORKERS) --no-progress
$(H_MODELS)/coco.metrics.json: $(H_DATA)/manifest.json | $(STAMP)
	$(PY) -m coco_core train --system free_flyer --data $(<D) --model coco --out $(@D) \
		--max-minutes $(HORIZON_MINUTES) --skip-existing

# How widen_to was chosen: the 11-step training set's own test split, 1,500 problems from
# index 1,100 on (the first ~1,040 share their start states with the Figure-3 cells, which are
# drawn with the same seed) -> results/widen_dev_steps11/widen<W>_summary.csv
tune-widening: env
	for w in 0 8 16 32; do \
		$(PY) -m coco_core evaluate --system free_flyer --data data/steps11 --models models/steps11 --methods coco --start 1100 --n 1500 \
			--extra-solves 0 --widen-to $$w --tag widen$$w --out results/widen_dev_steps11 || exit 1; \
	done

bench-micp: env
	$(PY) -m bench.free_flyer micp --n 200 --out results/bench_micp.csv

bench-online-solve: env
	$(PY) -m bench.free_flyer online-solve --n 500 --out results/bench_online_solve.csv

# The pinned solve: condensed against the conic Clarabel form, on the same 1,000 candidates.
bench-pinned: env
	$(PY) -m bench.free_flyer pinned --n 1000 --out results/bench_pinned.csv

# Other solvers for the condensed pinned problem (Clarabel defaults, QOCO, a qocogen-generated
# solver compiled here) beside the current Clarabel path, on the same 1,000 candidates.
bench-pinned-candidates: env
	$(PY) -m bench.free_flyer pinned-candidates --n 1000 --out results/bench_pinned_candidates.csv

# CoCo (hot loop; cold caches, 16 MiB written before each solve; through `python -m coco_core
# solve`), tuned Gurobi (optional: `make gurobi`; skipped with the reason when absent) and tuned
# SCIP, uncapped, one thread, on the same 1,000 Figure-2 test problems in one run, with the
# ratios of medians and p99s; resumes from results/bench_online_per_problem.csv (delete it for
# a fresh run).
bench-online: env
	$(PY) -m bench.free_flyer online --n 1000 --out results/bench_online.csv

# ---- Optional: Gurobi, never in environment.lock (CI and `make test` do not need it; its
# tests skip without it). The pip package's size-limited licence holds the Figure-2 MICP
# (5 steps, 8 boxes) as one compact model (coco_core/systems/free_flyer/gurobi.py). Without
# gurobipy, gurobi-tune and fig2-gurobi print why and do nothing.
GUROBI_CHECK = $(PY) -m coco_core.systems.free_flyer.gurobi check
gurobi: env
	$(PY) -m pip install --quiet gurobipy==$$($(PY) -c \
		'from coco_core.systems.free_flyer.gurobi import GUROBI_VERSION; print(GUROBI_VERSION)')
	$(GUROBI_CHECK)
# Gurobi's parameters, compared on 300 training problems (not the test problems the rows report)
gurobi-tune: env
	if $(GUROBI_CHECK); then \
		$(PY) -m bench.free_flyer gurobi-tune --n 300 --out results/gurobi_tuning.csv; fi
# Figure 2's table with the Gurobi rows (10 ms cap, and uncapped) beside CoCo (CNN), one run on
# the 10,000 test problems -> results/fig2_gurobi_summary.csv (results/fig2_summary.csv stays)
fig2-gurobi: env
	if $(GUROBI_CHECK); then \
		$(PY) -m coco_core evaluate --system free_flyer --data data/paper --models models/paper \
			--methods coco gurobi --extra-solves 0 --tag fig2_gurobi --out $(RESULTS); fi

# CoCo's answers (no time budget) on the first 1,000 Figure-2 test problems against the
# reference answers of the online path before the issue-16 cuts: same statuses, costs within
# 1e-9 relative (fails otherwise); then against the answers of e44fcbe (before the one-stack
# refactor, issue 25), n_solves and n_screened included. `bench-ab REF=<rev>`: the online
# path's stages, this tree against git revision REF in one process, in thread CPU time.
agree-online: env
	$(PY) -m bench.free_flyer agree --n 1000 --against results/online_answers_ref.csv \
		--out build/online_answers.csv
	$(PY) -m bench.free_flyer agree --n 1000 --against results/online_answers_e44fcbe.csv --counts \
		--out build/online_answers_e44fcbe.csv
# CoCo (CNN) against CoCo (CNN + repair) on the Figure-3 cells (5x8, 7x8, 7x12, 9x8, 9x12, 11x8,
# 11x10, 11x12), 400 problems each, alternating per problem, 10 ms budget; CLOCK=cpu runs the
# budget on thread CPU time (a shared machine's proxy for an idle one) -> build/bench_repair_<CLOCK>.csv
CLOCK ?= wall
bench-repair: env
	$(PY) -m bench.free_flyer repair --n 400 --clock $(CLOCK) --out build/bench_repair_$(CLOCK).csv
REF ?= main
bench-ab: env
	$(PY) -m bench.free_flyer ab --ref $(REF) --n 500 --out build/bench_ab.csv

# The CNN's two forward-pass engines, the default numpy one and the opt-in fused one
# (coco_core/native/net.c), on the same 1,000 Figure-2 test problems in one run, alternating
# block by block: each engine's hot loop, then each engine's cold pass (16 MiB written before
# each solve); median and p99 per engine and their ratios. Then the fused engine's answers
# (no time budget) against the default engine's on the same problems: how many statuses and
# costs differ (they may, by design: the comparison is printed and this target does not fail
# on it).
bench-engines: env
	$(PY) -m bench.free_flyer engines --n 1000 --out build/bench_engines.csv
	$(PY) -m bench.free_flyer agree --n 1000 --out build/online_answers_numpy.csv
	-$(PY) -m bench.free_flyer agree --n 1000 --engine fused --against build/online_answers_numpy.csv \
		--out build/online_answers_fused.csv

# CoCo's answer split into stages (load, render, network, solves, verify), median and p99, on
# 1,000 Figure-2 test problems, block by block as bench-online: 50 in the hot loop, then each
# again with cold caches (16 MiB written just before it); once as the Makefile runs it
# (OMP_NUM_THREADS=1) and once with the variable unset, which the library's own thread limit
# must make no slower.
profile: env
	$(PY) -m bench.free_flyer profile --n 1000 --out results/profile_online.csv
	env -u OMP_NUM_THREADS -u MKL_NUM_THREADS $(PY) -m bench.free_flyer profile --n 1000 \
		--out results/profile_online_no_omp.csv

# ---- Notebooks: papermill into build/notebooks/<profile>/, then cleaned of run timestamps
# into NOTEBOOKS (the paper's are executed in place under notebooks/ and committed).
# 00 reads the committed paper data and CNN on every profile, and its stage times
nb_inputs_00 := $(RESULTS)/walkthrough.json coco_core/systems/free_flyer/walkthrough.py
nb_inputs_01 := $(DATA_DONE)
nb_inputs_02 := $(MODEL_FILES)
nb_inputs_03 := $(FIG2)
nb_inputs_04 := $(FIG3)
nb_inputs_05 := $(RESULTS)/closed_loop.csv
nb_inputs_08 := $(RESULTS)/coverage/summary.csv
nb_inputs_09 := $(wildcard results/cvxpy/roundtrip.csv results/cvxpy/pwa.csv)  # read only; trains itself
nb_inputs_06 = $(if $(IS_PAPER),$(CP_SUMMARY),)  # ci: the committed cart-pole results, read only
nb_inputs_07 = $(if $(IS_PAPER),results/grasping/summary.csv,)  # ci: the committed grasping results
# what the notebooks named in $(1) read (their nb_inputs_<number>)
nb_inputs_of = $(foreach n,$(1),$(nb_inputs_$(firstword $(subst _, ,$(n)))))
notebooks: $(NB_STAMPS)
build/stamps/$(PROFILE)/%.done: notebooks/%.ipynb coco_core/report.py coco_core/systems/free_flyer/figures.py \
		$$(call nb_inputs_of,$$*) | $(STAMP)
	@mkdir -p $(@D) build/notebooks/$(PROFILE) $(NOTEBOOKS)
	$(PY) -m papermill --no-progress-bar --cwd . $(if $(IS_PAPER),,-p profile $(PROFILE)) $< build/notebooks/$(PROFILE)/$*.ipynb
	$(PY) -m coco_core.report clean-notebook build/notebooks/$(PROFILE)/$*.ipynb --out $(NOTEBOOKS)/$*.ipynb
	touch $@

ifeq ($(IS_PAPER),)
$(NOTEBOOKS)/%.ipynb: build/stamps/$(PROFILE)/%.done ;
endif

# The notebooks under nbval on PROFILE, each executed once: copies in build/nbval/<profile>/
# with papermill's parameter cell injected and no outputs (not executed), run by nbval with
# COCO_NOTEBOOK_PROFILE set, which makes any other profile an error. Two groups, so that the
# notebooks reading none of the profile's models run while those are trained (make -j).
NBVAL_DIR = build/nbval/$(PROFILE)
NBVAL_GROUPS := trained other
NBVAL_trained := 01_dataset 02_training 03_figure2 04_figure3
NBVAL_other := 00_coco_on_one_problem 05_closed_loop 06_cartpole 07_grasping 08_coverage 09_bring_your_own
ifneq ($(sort $(foreach g,$(NBVAL_GROUPS),$(NBVAL_$(g)))),$(sort $(NB_NAMES)))
$(error the nbval groups (NBVAL_<group>) must hold exactly the notebooks of NB_NAMES)
endif
.PHONY: $(NBVAL_GROUPS:%=nbval-%)
nbval: $(NBVAL_GROUPS:%=nbval-%)
$(NB_NAMES:%=$(NBVAL_DIR)/%.ipynb) &: $(NB_NAMES:%=notebooks/%.ipynb) coco_core/report.py \
		coco_core/systems/free_flyer/figures.py | $(STAMP)
	$(PY) -m coco_core.report prepare-notebooks $(NB_NAMES:%=notebooks/%.ipynb) --profile $(PROFILE) \
		--out $(NBVAL_DIR)
$(NBVAL_GROUPS:%=nbval-%): nbval-%: $$(addprefix $(NBVAL_DIR)/,$$(addsuffix .ipynb,$$(NBVAL_$$*))) \
		$$(call nb_inputs_of,$$(NBVAL_$$*)) | $(STAMP)
	COCO_NOTEBOOK_PROFILE=$(PROFILE) $(PY) -m pytest -q --nbval-lax -p no:cacheprovider \
		$(addprefix $(NBVAL_DIR)/,$(addsuffix .ipynb,$(NBVAL_$*)))

# ---- Reproduction on this machine. check-reproduction: REPRO_SAMPLE rows of every committed
# dataset re-drawn from their seeds and re-solved with SCIP as generated, compared with the
# committed labels -> results/reproduction/<cpu>.json (exit 1 on a status difference, a cost
# beyond SCIP's gap + 1e-5, a strategy difference that is no tie, a problem that re-draws
# differently).
REPRO_SAMPLE ?= 20
check-reproduction: | $(STAMP)
	$(PY) -m coco_core.systems.free_flyer.reproduce check --sample $(REPRO_SAMPLE) --seed 0 --out-dir results/reproduction
# reproduce-from-scratch: data, every predictor, Figure 2 and the 5-step Figure-3 cells
# regenerated into build/from-scratch/<SCALE>/ (the committed files are only read), then
# results/reproduction/from_scratch.csv: each headline number committed beside regenerated, and
# each stage's seconds. SCALE=ci (default): a smoke run of ~10 min; SCALE=paper: the paper's sizes
# (~1.5 h on 2 cores: data ~26 min, training ~50 min, evaluation ~6 min, cells ~10 min). Resumable
# by stage (build/from-scratch/<SCALE>/stages.json); STAGES="data,training,figure 2" runs only those;
# FS_KINDS=coco trains only the CNN (stage "training (coco)"; Figure 2 then has SCIP's and its rows).
# At paper scale every regenerated row is then compared with data/paper (compare-data ->
# results/reproduction/from_scratch_data.json: problems, statuses, moved costs, both labels pinned
# where a cost moved beyond SCIP's gap + 1e-5).
SCALE ?= ci
reproduce-from-scratch: | $(STAMP)
	$(PY) -m coco_core.systems.free_flyer.reproduce from-scratch --scale $(SCALE) --workers $(WORKERS) \
		$(if $(STAGES),--stages "$(STAGES)",) $(if $(FS_KINDS),--kinds "$(FS_KINDS)",) \
		--out results/reproduction/from_scratch.csv
	$(if $(filter paper,$(SCALE)),$(PY) -m coco_core.systems.free_flyer.reproduce compare-data \
		--committed data/paper --regenerated build/from-scratch/paper/data \
		--out results/reproduction/from_scratch_data.json,@true)

# One Figure-2 test problem through every stage (notebook 00): which problem, and the median
# time of each stage of CoCo's answer and of SCIP's (a few seconds; ci: fewer repeats).
walkthrough: $(RESULTS)/walkthrough.json
$(RESULTS)/walkthrough.json: data/paper/manifest.json models/paper/coco.metrics.json \
		coco_core/systems/free_flyer/walkthrough.py | $(STAMP)
	$(PY) -m coco_core.systems.free_flyer.walkthrough --data data/paper --model models/paper/coco.pt \
		--repeats $(if $(IS_PAPER),200,20) --out $@

figures: notebooks
	@echo "figures in $(FIGURES)/, tables in $(RESULTS)/, executed notebooks in $(NOTEBOOKS)/"

# ---- HTML for readers: the executed notebooks (for the paper: the committed ones, nothing is
# run) -> build/html/; check-html opens each page in a headless Chromium.
# One nbconvert process for every page that is missing or older than its own notebook (~2 s
# of start-up each saved); the pages are then touched, so none is older than any notebook.
# The template coco_core/templates/coco is nbconvert's lab page with each figure's alternative
# text on its <img> (the lab template drops it).
NBCONVERT_HTML := $(PY) -m nbconvert --to html --log-level WARN \
	--TemplateExporter.extra_template_basedirs=coco_core/templates --template coco
html: $(HTML_PAGES)
$(HTML_PAGES) &: $(NB_NAMES:%=$(NOTEBOOKS)/%.ipynb) $(wildcard coco_core/templates/coco/*) | $(STAMP)
	@stale="$$(for n in $(NB_NAMES); do [ $(HTML)/$$n.html -nt $(NOTEBOOKS)/$$n.ipynb ] \
		&& [ $(HTML)/$$n.html -nt coco_core/templates/coco/index.html.j2 ] || echo $(NOTEBOOKS)/$$n.ipynb; done)"; \
	if [ -n "$$stale" ]; then \
		echo $(NBCONVERT_HTML) --output-dir $(HTML) $$stale; \
		$(NBCONVERT_HTML) --output-dir $(HTML) $$stale || exit 1; \
	fi; touch $(HTML_PAGES)

check-html: html
	$(PY) -m tools.htmlcheck --notebooks $(NOTEBOOKS) --screenshots $(HTML)/screenshots $(HTML_PAGES)

# ---- The controller in closed loop (python -m coco_core.systems.free_flyer.closed_loop): paper = 300 test scenes
# of data/path x 40 steps for every controller (~25 min on 2 cores); ci = 3 scenes x 6 steps.
# Both use the committed path-safe data and the committed models; a controller whose per-step
# file is complete is skipped, so an interrupted run resumes.
LOOP_INPUTS := data/path/manifest.json models/path/coco.metrics.json models/path/regression.metrics.json \
	models/paper/coco.metrics.json
closed-loop: $(RESULTS)/closed_loop.csv
$(RESULTS)/closed_loop.csv: $(LOOP_INPUTS) | $(STAMP)
	$(PY) -m coco_core.systems.free_flyer.closed_loop --profile $(if $(IS_PAPER),paper,ci) --out $(RESULTS)

# ---- The controller beyond the benchmark (issue 27; python -m coco_core.systems.free_flyer.closed_loop_scenarios):
# exact, goal_change, process_noise, measurement_noise, popup, boxes12, CoCo beside SCIP-MPC under
# the same seeded draws. SCENES episodes x 40 steps per scenario (the issue's targets: 300); each
# episode is appended to results/closed_loop_scenarios/<scenario>/<controller>.jsonl as it ends,
# so an interrupted run resumes.
SCENES ?= 24
SCENARIO_SEED ?= 27
closed-loop-scenarios: | $(STAMP)
	$(PY) -m coco_core.systems.free_flyer.closed_loop_scenarios --scenes $(SCENES) --steps 40 \
		--seed $(SCENARIO_SEED) --out $(RESULTS)

# ---- Coverage (issue 13; python -m coco_core.systems.free_flyer.dagger, coco_core.systems.free_flyer.coverage). Coverage data:
# profiles cover / path-cover (box sets from the reference's older generators: overlapping
# boxes, boxes past the table edge); their train splits are added to the paper's, their test
# splits are the overlap-heavy test sets. The paper-formulation CNN is retrained on paper +
# cover (28 min); the path-safe one on path + path-cover (14 min), then two DAgger rounds, each
# rolling the last model out on 300 training scenes x 40 steps, labelling the visited states
# with SCIP and fine-tuning 7 min on everything so far: 28 min in all, the old budget.
DAGGER_SCENES := --data data/path --data data/path-cover
COVER_MODELS := models/path-cover/r0/coco.metrics.json models/path-cover/r1/coco.metrics.json \
	models/path-cover/r2/coco.metrics.json models/paper-cover/coco.metrics.json
data/cover/manifest.json data/path-cover/manifest.json: data/%/manifest.json: $$(call incomplete,data/$$*) | $(STAMP)
	$(PY) -m coco_core generate --system free_flyer --profile $* --out data/$* --workers $(WORKERS)
models/paper-cover/coco.metrics.json: data/paper/manifest.json data/cover/manifest.json | $(STAMP)
	$(PY) -m coco_core train --system free_flyer --data data/paper --extra data/cover --model coco --out $(@D) \
		--max-minutes 28 --skip-existing
models/path-cover/r0/coco.metrics.json: data/path/manifest.json data/path-cover/manifest.json | $(STAMP)
	$(PY) -m coco_core train --system free_flyer --data data/path --extra data/path-cover --model coco --out $(@D) \
		--max-minutes 14 --skip-existing
data/dagger/path-r1/manifest.json: models/path-cover/r0/coco.metrics.json
	$(PY) -m coco_core.systems.free_flyer.dagger rollout --model models/path-cover/r0/coco.pt $(DAGGER_SCENES) --round 1 \
		--out $(@D) --workers $(WORKERS)
data/dagger/path-r2/manifest.json: models/path-cover/r1/coco.metrics.json
	$(PY) -m coco_core.systems.free_flyer.dagger rollout --model models/path-cover/r1/coco.pt $(DAGGER_SCENES) --round 2 \
		--out $(@D) --workers $(WORKERS)
models/path-cover/r1/coco.metrics.json: data/dagger/path-r1/manifest.json
	$(PY) -m coco_core train --system free_flyer --data data/path --extra data/path-cover --extra data/dagger/path-r1 \
		--init models/path-cover/r0/coco.pt --lr 3e-4 --model coco --out $(@D) --max-minutes 7 --skip-existing
models/path-cover/r2/coco.metrics.json: data/dagger/path-r2/manifest.json
	$(PY) -m coco_core train --system free_flyer --data data/path --extra data/path-cover --extra data/dagger/path-r1 \
		--extra data/dagger/path-r2 --init models/path-cover/r1/coco.pt --lr 3e-4 --model coco --out $(@D) \
		--max-minutes 7 --skip-existing
# ---- The goal-aware path-safe CNN, Controller.load()'s default (issue 27): profile path-goal
# (goals drawn over the free table, seed 27: 40,000 train / 2,000 test; ~30 min of SCIP on 2
# cores), the CNN with the goal as input (40 epochs), then two DAgger rounds as for path-cover:
# the last model rolled out on 300 training scenes (path-goal and path-cover) x 40 steps, the
# visited states labelled by SCIP, a fine-tune on everything so far (path-goal, path,
# path-cover and the DAgger rounds of both models; 6 then 4 epochs, lr 3e-4). The committed r1 was
# cut by its clock after 2.8 of the 6 epochs on the loaded shared machine (its metrics say so);
# a rerun trains all 6, so its weights differ.
GOAL_EXTRA := --extra data/path --extra data/path-cover --extra data/dagger/path-r1 --extra data/dagger/path-r2
GOAL_SCENES := --data data/path-goal --data data/path-cover
.PHONY: goal-model
goal-model: models/path-goal/r2/coco.metrics.json
data/path-goal/manifest.json: $$(call incomplete,data/path-goal) | $(STAMP)
	$(PY) -m coco_core generate --system free_flyer --profile path-goal --out data/path-goal --workers $(WORKERS)
models/path-goal/coco.metrics.json: data/path-goal/manifest.json | $(STAMP)
	$(PY) -m coco_core train --system free_flyer --data data/path-goal --model coco --out $(@D) --goal-input \
		--max-minutes 60 --skip-existing
data/dagger/goal-r1/manifest.json: models/path-goal/coco.metrics.json
	$(PY) -m coco_core.systems.free_flyer.dagger rollout --model models/path-goal/coco.pt $(GOAL_SCENES) --round 1 \
		--out $(@D) --workers $(WORKERS)
models/path-goal/r1/coco.metrics.json: data/dagger/goal-r1/manifest.json
	$(PY) -m coco_core train --system free_flyer --data data/path-goal $(GOAL_EXTRA) --extra data/dagger/goal-r1 \
		--init models/path-goal/coco.pt --lr 3e-4 --model coco --goal-input --epochs 6 --max-minutes 60 \
		--out $(@D) --skip-existing
data/dagger/goal-r2/manifest.json: models/path-goal/r1/coco.metrics.json
	$(PY) -m coco_core.systems.free_flyer.dagger rollout --model models/path-goal/r1/coco.pt $(GOAL_SCENES) --round 2 \
		--out $(@D) --workers $(WORKERS)
models/path-goal/r2/coco.metrics.json: data/dagger/goal-r2/manifest.json
	$(PY) -m coco_core train --system free_flyer --data data/path-goal $(GOAL_EXTRA) --extra data/dagger/goal-r1 \
		--extra data/dagger/goal-r2 --init models/path-goal/r1/coco.pt --lr 3e-4 --model coco --goal-input \
		--epochs 4 --max-minutes 60 --out $(@D) --skip-existing
coverage: $(RESULTS)/coverage/summary.csv
ifeq ($(IS_PAPER),)
# ci: the committed models on the first 20 problems of each test split, 2 episodes x 4 steps
$(RESULTS)/coverage/summary.csv: data/cover/manifest.json data/path-cover/manifest.json | $(STAMP)
	$(PY) -m coco_core.systems.free_flyer.coverage --out $(@D) --n 20 --scenes 2 --steps 4 \
		--models paper paper-cover path path-cover-r2
else
$(RESULTS)/coverage/summary.csv: $(COVER_MODELS) | $(STAMP)
	$(PY) -m coco_core.systems.free_flyer.coverage --out $(@D)
endif
# ---- The cart-pole with soft walls on the problem interface (coco_core/systems/cartpole,
# coco_core/generic). `make cartpole` = data (resumable, continues the committed splits up to
# their targets), the four predictors and CoCo+, the strategy counts and the evaluation table in
# results/cartpole/. SCIP needs ~0.1 s per feasible problem and ~3/4 of uniform draws are
# infeasible: 20,000 + 10,000 take ~1 h on WORKERS=2. The training target: where the
# Good-Turing unseen mass of strategies is small (results/cartpole/strategies.csv).
CP_DATA := data/cartpole
CP_MODELS := models/cartpole
CP_RESULTS := results/cartpole
# the unseen-strategy fit m(N) ~ 66/N (results/cartpole/strategies.json) gives ~0.3 % at 20,000
CP_TRAIN_N ?= 20000
CP_TEST_N ?= 10000
CP_MINUTES ?= 10
CP_KINDS := coco groups regression knn
CP_SUMMARY := $(CP_RESULTS)/summary.csv
CP_GEN = $(PY) -m coco_core generate --system cartpole --out $(CP_DATA) --shard-size 250 \
	--workers $(WORKERS)
cartpole-data: | $(STAMP)
	$(CP_GEN) --split train --n $(CP_TRAIN_N) --seed 1
	$(CP_GEN) --split test --n $(CP_TEST_N) --seed 2
cartpole-models: $(CP_KINDS:%=$(CP_MODELS)/%.npz) $(CP_MODELS)/coco_plus.npz
$(CP_MODELS)/%.npz: $(CP_DATA)/manifest.json | $(STAMP)
	$(PY) -m coco_core train --system cartpole --data $(CP_DATA) --kind $* --out $@ \
		--minutes $(CP_MINUTES) $(if $(filter groups,$*),--groups step)
# CoCo+ (the CLI's default): the classifier's top 10, then the per-step decomposition's top 30;
# the cheapest of the first 3 solved unless one verifies with probability >= 0.95 (both chosen
# by `make cartpole-tune` on the development split); after 3 failed solves, the rounding of the
# relaxation. The file
# is replaced only when its bytes change (a fresh clone's checkout order leaves it older than
# groups.npz, and an unchanged chain must not send the evaluation round again).
$(CP_MODELS)/coco_plus.npz: $(CP_MODELS)/coco.npz $(CP_MODELS)/groups.npz | $(STAMP)
	$(PY) -m coco_core train --system cartpole --kind chain --parts $(CP_MODELS)/coco.npz:10 \
		$(CP_MODELS)/groups.npz:30 --best-of 3 --stop-confidence 0.95 --round-relaxation \
		--round-after 3 --out build/coco_plus.npz
	cmp -s build/coco_plus.npz $@ || { cp build/coco_plus.npz $@ && $(PY) -m coco_core.learn.checkpoint checksum $@; }
$(CP_RESULTS)/strategies.csv: $(CP_DATA)/manifest.json | $(STAMP)
	$(PY) -m coco_core.generic.strategies --data $(CP_DATA) --out $@
$(CP_SUMMARY): $(CP_KINDS:%=$(CP_MODELS)/%.npz) $(CP_MODELS)/coco_plus.npz $(CP_RESULTS)/strategies.csv | $(STAMP)
	$(PY) -m coco_core evaluate --system cartpole --data $(CP_DATA) --models $(CP_MODELS) --out $(CP_RESULTS) \
		--scip-caps-ms 28.7 --n-scip 500
cartpole: cartpole-data
	$(MAKE) --no-print-directory $(CP_SUMMARY)
# CoCo+ with the pinned problem on the full standard form and condensed to the cart forces
# (the cart-pole's own pinned solver), both with the reach screen, alternating per problem, on
# the test split and on fresh draws (seed 11), answers compared with an unbounded budget ->
# results/cartpole/tail.csv (the tail: median, p99, share within 10 ms).
cartpole-tail: | $(STAMP)
	$(PY) -m bench.cartpole_tail --fresh-seed 11 --n-fresh 4000 --out $(CP_RESULTS)/tail.csv
# CoCo+'s two choices (--best-of, --stop-confidence above) are made here, on a development
# split of its own seed (2,000 problems, seed 3; ~5 min), never on the test split.
CP_DEV := data/cartpole-dev
cartpole-tune: | $(STAMP)
	$(PY) -m coco_core generate --system cartpole --out $(CP_DEV) --shard-size 250 \
		--workers $(WORKERS) --split dev --n 2000 --seed 3
	$(PY) -m coco_core.generic.tune --data $(CP_DEV) --split dev --chain $(CP_MODELS)/coco_plus.npz \
		--out $(CP_RESULTS)/tuning.csv

# ---- Task-oriented grasping (coco_core/systems/grasping): the reach table of all 27,405
# four-contact sets (~2-5 min), both w distributions' splits, the CoCo classifier and the
# regression MLP (~2 min each), SCIP capped (GRASP_N_SCIP_CAPPED problems, GRASP_SCIP_CAP s)
# and uncapped (GRASP_N_SCIP randn, GRASP_N_SCIP_RAND rand; ~1-100 s each, one CSV row per
# problem: rerun to continue or extend), then every method on the 1,000-problem test splits -> results/grasping/. Stages already done
# are skipped; the evaluation re-measures every timing.
GRASP_N_SCIP ?= 30
GRASP_N_SCIP_RAND ?= 10
GRASP_N_SCIP_CAPPED ?= 200
GRASP_SCIP_CAP ?= 0.1
grasping: | $(STAMP)
	$(PY) -m coco_core generate --system grasping
	$(PY) -m coco_core train --system grasping
	$(PY) -m coco_core evaluate --system grasping --n-scip $(GRASP_N_SCIP) --n-scip-rand $(GRASP_N_SCIP_RAND) \
		--n-scip-capped $(GRASP_N_SCIP_CAPPED) --scip-cap $(GRASP_SCIP_CAP)
results/grasping/summary.csv:
	$(MAKE) --no-print-directory grasping

# ---- The cvxpy front door (coco_core/cvx): the cart-pole restated in cvxpy against the
# hand-written system (SCIP on 200 draws at a 1e-6 gap; both trained on the same 8,000 draws of
# the training stream, the cvxpy one labelled again by SCIP through CoCo.train (~30 min on one
# core); both timed on 1,000 test problems in one run), and the PWA hybrid MPC (3,000 training
# draws, 1,000 held out, SCIP timed on 300) -> results/cvxpy/. Labels and models live under
# build/ (resumable); a rerun re-measures the timings.
cvxpy-bench: cvxpy-roundtrip cvxpy-pwa
cvxpy-roundtrip: | $(STAMP)
	$(PY) -m bench.cartpole_roundtrip --out results/cvxpy --workers $(WORKERS)
cvxpy-pwa: | $(STAMP)
	$(PY) -m bench.pwa --out results/cvxpy --workers $(WORKERS)

# sha256 sidecars (<file>.sha256) of the checkpoints under models/, checked at every load;
# save() writes them for new checkpoints, this target for files put there by other means.
checksums: env
	$(PY) -m coco_core.learn.checkpoint checksum $(wildcard models/*/*.pt models/*/*/*.pt models/*/*.npz)

clean-env:
	rm -rf $(VENV)
