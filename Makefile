# forcewatch: collect -> dataset -> train -> export -> calibrate -> demo, plus setup/test/lint.
# Stage outputs are file targets under build/, so finished stages are skipped.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
FW := $(BIN)/forcewatch
JOBS ?= $(shell nproc 2>/dev/null || echo 2)

.DEFAULT_GOAL := help
.PHONY: help setup test lint bench clean

# `make help` lists these first, in pipeline order, then any other documented target.
HELP_ORDER := all test setup collect dataset train export calibrate evaluate demo adapt plot-sim dataset-kuka bench lint clean help

help: ## List the targets a newcomer would type
	@grep -hE '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' -v order="$(HELP_ORDER)" \
	  'BEGIN { n = split(order, o, " "); for (i = 1; i <= n; i++) rank[o[i]] = i } \
	   { r = ($$1 in rank) ? rank[$$1] : 100; printf "%03d  make %-13s %s\n", r, $$1, $$2 }' \
	  | sort | cut -c6-

setup: $(STAMP) ## Create .venv with pip and install forcewatch (editable) with the pinned versions

# Where torch's CPU build (2.13.0+cpu, pinned in constraints.txt) comes from when no local wheel
# has it, e.g. `make setup TORCH_INDEX=https://download.pytorch.org/whl/cpu`; empty: pip's own.
TORCH_INDEX ?=
PIP_INSTALL := $(BIN)/python -m pip install --quiet --disable-pip-version-check -c constraints.txt \
	$(if $(TORCH_INDEX),--extra-index-url $(TORCH_INDEX))

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP_INSTALL) -e '.[dev,ray]' || { echo "make setup: pip failed; if torch==2.13.0+cpu was not found, \
	give the PyTorch CPU index: make setup TORCH_INDEX=https://download.pytorch.org/whl/cpu" >&2; exit 1; }
	$(BIN)/python -c "import sys, torch; sys.exit(torch.version.cuda and \
	f'make setup: torch {torch.__version__} is a CUDA build; constraints.txt pins the CPU build')"
	touch $@

test: $(STAMP) ## Run the test suite
	$(BIN)/python -m pytest -q -n $(JOBS) --dist loadgroup --timeout 600 tests

lint: $(STAMP) ## Run ruff (lint and format check) and mypy
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

bench: $(STAMP) ## Run the benchmarks in tests/bench/ and print their figures (forcewatch bench)
	$(FW) bench

clean: ## Remove build outputs (keeps .venv)
	rm -rf build .pytest_cache .mypy_cache .ruff_cache

# --- 1. collect (sim_collect/): simulated episodes, plot-sim ----------------------------------
.PHONY: collect plot-sim
EPISODES_TRAIN := build/episodes/train/manifest.json
EPISODES_EVAL := build/episodes/eval/manifest.json
EPISODES_CAL := build/episodes/calibration/manifest.json
EPISODES_TEST := build/episodes/test/manifest.json
# The simulator core and the runtime contract its controller follows (Detection, gain law).
SIM_SOURCES := $(filter-out %/mcap_writer.py,$(wildcard sim_collect/*.py)) \
	export/runtime/detection.py export/runtime/gain_law.py
COLLECT_DURATION ?= 12
# 160 train episodes of 12 s = 32 min of 100 Hz data, 20 of each train scenario: with 48
# (9.6 min) single moving and step episodes of the calibration suite scored far outside the
# rest and set the threshold (see the issue-9 note).
TRAIN_EPISODES ?= 160
EVAL_EPISODES ?= 24
# Calibration: 22 cycles of the 11 scenarios = 154 normal episodes (30.8 min, all seven normal
# scenarios) + 88 event episodes. Test (forcewatch evaluate): 15 of every scenario on other seeds
# = 105 normal episodes (21 min) + 60 events. Both about 2 min of simulation on 2 cores.
CAL_EPISODES ?= 242
TEST_EPISODES ?= 165
TEST_SEED ?= 0

$(EPISODES_TRAIN): $(STAMP) $(SIM_SOURCES)
	$(FW) collect --suite train --episodes $(TRAIN_EPISODES) --seed 0 --duration $(COLLECT_DURATION) --jobs $(JOBS) --out build/episodes/train

$(EPISODES_EVAL): $(STAMP) $(SIM_SOURCES)
	$(FW) collect --suite eval --episodes $(EVAL_EPISODES) --seed 0 --duration $(COLLECT_DURATION) --jobs $(JOBS) --out build/episodes/eval

$(EPISODES_CAL): $(STAMP) $(SIM_SOURCES)
	$(FW) collect --suite calibration --episodes $(CAL_EPISODES) --seed 0 --duration $(COLLECT_DURATION) --jobs $(JOBS) --out build/episodes/calibration

$(EPISODES_TEST): $(STAMP) $(SIM_SOURCES)
	$(FW) collect --suite test --episodes $(TEST_EPISODES) --seed $(TEST_SEED) --duration $(COLLECT_DURATION) --jobs $(JOBS) --out build/episodes/test

collect: $(EPISODES_TRAIN) $(EPISODES_EVAL) $(EPISODES_CAL) $(EPISODES_TEST) ## Simulate the train, eval, calibration and test suites into build/episodes/ (MCAP + manifest)

build/reports/sim/episodes.png: $(EPISODES_EVAL)
	$(FW) plot build/episodes/eval/flat_s1000003.mcap build/episodes/eval/collision_s1000004.mcap build/episodes/eval/dragging_s1000006.mcap --out $@

# Closed loop with the model-free force-limit detector: the mode machine at work (no bundle needed).
build/reports/sim/closed_loop.png: $(STAMP) $(SIM_SOURCES)
	$(FW) collect --suite events --episodes 4 --seed 7 --duration 10 --detector limit --jobs $(JOBS) --out build/reports/sim/closed_loop
	$(FW) plot build/reports/sim/closed_loop/collision_s2000010.mcap build/reports/sim/closed_loop/dragging_s2000012.mcap --out $@

plot-sim: build/reports/sim/episodes.png build/reports/sim/closed_loop.png ## Plot normal and disturbed episodes, stiff and closed loop (force vs target, stiffness, mode)


# --- 2. dataset (pipeline/): episodes -> window dataset -----------------------------------------
.PHONY: dataset dataset-kuka
DATASET_SIM := build/datasets/sim/info.json
DATASET_KUKA := build/datasets/kuka_iiwa/info.json
PIPELINE_SOURCES := $(wildcard pipeline/*.py pipeline/readers/*.py)

$(DATASET_SIM): $(STAMP) $(EPISODES_TRAIN) datasets/sim.yaml $(PIPELINE_SOURCES)
	$(FW) dataset datasets/sim.yaml --out build/datasets/sim --jobs $(JOBS)

dataset: $(DATASET_SIM) ## Build the simulated window dataset build/datasets/sim from build/episodes/train

$(DATASET_KUKA): $(STAMP) datasets/kuka_iiwa.yaml $(PIPELINE_SOURCES)
	$(FW) dataset datasets/kuka_iiwa.yaml --out build/datasets/kuka_iiwa --jobs $(JOBS)

dataset-kuka: $(DATASET_KUKA) ## Build build/datasets/kuka_iiwa from the real KUKA CSV in ../shared/realdata


# --- 3. train (training/): Bi-GRU mixture density model on the simulated dataset --------------
.PHONY: train
TRAIN_CONFIG := training/configs/default.yaml
TRAIN_SOURCES := $(wildcard training/*.py) forcewatch/commands/train.py

build/models/sim/mixture.json: $(STAMP) build/datasets/sim/info.json $(TRAIN_CONFIG) $(TRAIN_SOURCES)
	$(FW) train --config $(TRAIN_CONFIG) --data build/datasets/sim --out build/models/sim

train: build/models/sim/mixture.json ## Train the first Bi-GRU MDN member on build/datasets/sim -> build/models/sim


# --- 4. export, calibrate, evaluate (export/): bundle, threshold, unseen-episode figures --------
.PHONY: export calibrate evaluate
MIXTURE_SIM := build/models/sim/mixture.json
BUNDLE_SIM := build/bundles/sim/bundle.json
CALIBRATION_SIM := build/bundles/sim/calibration.json
DEMO_SIM := build/reports/demo/summary.json
EVALUATE_SIM := build/reports/evaluate/sim.json
# Decoded 1 kHz episodes kept between calibrate/evaluate runs on the same files.
FEED_CACHE := build/.cache/feed
EVALUATE_SIM2 := build/reports/evaluate/sim2.json
EXPORT_SOURCES := $(wildcard export/*.py export/builder/*.py export/runtime/*.py)
CALIBRATION_SOURCES := $(wildcard export/calibration/*.py export/runtime/*.py)

# The bundle scores the newest SCORE_STEPS steps of each window and calibrates a force-rate
# reflex beside the learned threshold (ablation in the issue-9 note).
SCORE_STEPS ?= 1
# margin 0.6 on the learned threshold: with 0.25, step episodes of other seeds still alarmed.
# cap 1.25 x threshold (was 2): A drains below the threshold about 1 s sooner after a disturbance
# ends, which the closed loop needs to be back in NORMAL within 1/beta + 1 s (issue-10 note).
# --contact-loss: the model-free contact-loss rule (export/runtime/contact_loss.py), OR'ed like the reflex;
# margin 0.1 chosen on the tuning seeds 4 050 037- (0.25 caught 4 of 6 contact losses there).
# --contact-loss-drop gated on height_over_path: the fast trigger on a table that falls away, not
# on coming off the step's threshold (gate measured on 4 100 037-, figures in the issue-9 note).
# --reset-on-clear: A restarts at 0 when the flag clears (no flicker while A decays through the
# threshold; outside-event alarms 9 -> 1 on the test suite, figures in the issue-9/10 note).
# --reflex-cone: the reflex's friction cone, a lateral force no friction explains (dragging
# median 406 -> 357 ms on the unseen suite 4 900 037-, no new false alarms; closed loop on the
# unseen seeds 9 400 000-199 unchanged, 1.66 ADAPTIVE entries per event; issue-9 note).
# --reflex-cone-cop: the cone's centre-of-pressure part, |m_xy| / F_z beyond the normals' level
# (dragging median 344 -> 195 ms on the unseen suite 5 100 037-, no new false alarms; closed loop
# on the unseen seeds 9 500 000-199: 1.71 -> 1.73 entries per event, dragging 1.07 -> 1.20).
CALIBRATE_FLAGS ?= --reflex --margin 0.6 --cap-factor 1.25 --contact-loss --contact-loss-margin 0.1 \
	--contact-loss-drop --contact-loss-gate height_over_path --reset-on-clear --reflex-cone \
	--reflex-cone-cop

$(BUNDLE_SIM): $(STAMP) $(MIXTURE_SIM) $(EXPORT_SOURCES)
	$(FW) export $(MIXTURE_SIM) --out build/bundles/sim --data build/datasets/sim --score-steps $(SCORE_STEPS)

$(CALIBRATION_SIM): $(BUNDLE_SIM) $(EPISODES_CAL) $(CALIBRATION_SOURCES)
	$(FW) calibrate build/bundles/sim --normal build/episodes/calibration --events build/episodes/calibration --reports build/reports/calibration --cache $(FEED_CACHE) $(CALIBRATE_FLAGS)

$(EVALUATE_SIM): $(CALIBRATION_SIM) $(EPISODES_TEST)
	$(FW) evaluate build/bundles/sim build/episodes/test --json $@ --jobs $(JOBS) --cache $(FEED_CACHE)

# --- 5. demo (sim_collect/closed_loop/): the bundle in the closed loop -------------------------
.PHONY: demo
CLOSED_LOOP_SOURCES := $(wildcard sim_collect/closed_loop/*.py)
# Two closed-loop episodes of each event kind and of flat wiping (plots in build/reports/demo).
DEMO_FLAGS ?= --episodes 10 --duration 12 --jobs $(JOBS)

$(DEMO_SIM): $(CALIBRATION_SIM) $(SIM_SOURCES) $(CLOSED_LOOP_SOURCES)
	$(FW) demo build/bundles/sim --out build/reports/demo $(DEMO_FLAGS)

export: $(BUNDLE_SIM) ## Export build/models/sim/mixture.json as a detector bundle build/bundles/sim

calibrate: $(CALIBRATION_SIM) ## Calibrate the bundle's threshold on build/episodes/calibration (plots in build/reports/calibration)

evaluate: $(EVALUATE_SIM) ## Judge the bundle on the unseen build/episodes/test beside the baselines (build/reports/evaluate/sim.json)

demo: $(DEMO_SIM) ## Closed-loop episodes with events using the bundle (plots in build/reports/demo)




# --- 6. adapt (sim_collect/closed_loop/, forcewatch adapt): the incremental mixture ---------------
# Bundle 1 in closed loop -> stuck episodes -> dataset sim_stuck -> member 2 added to a copy of
# the mixture (member 1 byte-identical, checked) -> bundle 2 calibrated on the same eval episodes
# -> both bundles in closed loop on the same fresh seeds -> side-by-side summary.
.PHONY: adapt
# Every event kind on every surface (each disturbance ends) and a changed task parameter
# (friction change: harvested when the controller goes compliant without a disturbance).
ADAPT_SCENARIOS ?= collision,blocking,dragging,contact_loss,friction_change
ADAPT_EPISODES ?= 20
ADAPT_DURATION ?= 14
ADAPT_EVENT_START ?= 3
ADAPT_SEED ?= 100
ADAPT_EVAL_SEED ?= 200
ADAPT_DEMO = --scenarios $(ADAPT_SCENARIOS) --episodes $(ADAPT_EPISODES) --duration $(ADAPT_DURATION) --event-start $(ADAPT_EVENT_START) --jobs $(JOBS)
ADAPT_SHARE := build/reports/adapt/share.json
# The paper's Fig. 7: long `sequence` episodes (4-6 disturbances in a row) with both bundles.
SEQUENCE_FLAGS ?= --scenarios sequence --episodes 2 --duration 90 --seed 300 --jobs $(JOBS)
SEQUENCE_SIM := build/reports/sequence/sim/summary.json
SEQUENCE_SIM2 := build/reports/sequence/sim2/summary.json
CLOSED_LOOP := build/episodes/closed_loop/manifest.json
DATASET_STUCK := build/datasets/sim_stuck/info.json
MIXTURE_SIM2 := build/models/sim2/mixture.json
BUNDLE_SIM2 := build/bundles/sim2/bundle.json
CALIBRATION_SIM2 := build/bundles/sim2/calibration.json
ADAPT_EVAL1 := build/reports/adapt/eval_sim/summary.json
ADAPT_EVAL2 := build/reports/adapt/eval_sim2/summary.json
ADAPT_REPORT := build/reports/adapt/comparison.json

$(CLOSED_LOOP): $(CALIBRATION_SIM)
	$(FW) demo build/bundles/sim --out build/reports/adapt/record --record build/episodes/closed_loop $(ADAPT_DEMO) --seed $(ADAPT_SEED) --no-plots

$(DATASET_STUCK): $(CLOSED_LOOP) datasets/sim_stuck.yaml
	$(FW) dataset datasets/sim_stuck.yaml --out build/datasets/sim_stuck --jobs $(JOBS)

$(MIXTURE_SIM2): $(MIXTURE_SIM) $(DATASET_STUCK) $(TRAIN_CONFIG)
	rm -rf build/models/.sim2.partial
	cp -r build/models/sim build/models/.sim2.partial
	$(FW) train --config $(TRAIN_CONFIG) --data build/datasets/sim_stuck --add-to build/models/.sim2.partial/mixture.json
	$(FW) adapt check $(MIXTURE_SIM) build/models/.sim2.partial/mixture.json
	rm -rf build/models/sim2 && mv build/models/.sim2.partial build/models/sim2

$(BUNDLE_SIM2): $(MIXTURE_SIM2) $(EXPORT_SOURCES)
	$(FW) export $(MIXTURE_SIM2) --out build/bundles/sim2 --data build/datasets/sim --score-steps $(SCORE_STEPS)

$(CALIBRATION_SIM2): $(BUNDLE_SIM2) $(EPISODES_CAL)
	$(FW) calibrate build/bundles/sim2 --normal build/episodes/calibration --events build/episodes/calibration --reports build/reports/adapt/calibration --cache $(FEED_CACHE) $(CALIBRATE_FLAGS)

$(EVALUATE_SIM2): $(CALIBRATION_SIM2) $(EPISODES_TEST)
	$(FW) evaluate build/bundles/sim2 build/episodes/test --json $@ --jobs $(JOBS) --cache $(FEED_CACHE)

$(ADAPT_EVAL1): $(CALIBRATION_SIM)
	$(FW) demo build/bundles/sim --out build/reports/adapt/eval_sim $(ADAPT_DEMO) --seed $(ADAPT_EVAL_SEED)

$(ADAPT_EVAL2): $(CALIBRATION_SIM2)
	$(FW) demo build/bundles/sim2 --out build/reports/adapt/eval_sim2 $(ADAPT_DEMO) --seed $(ADAPT_EVAL_SEED)

$(ADAPT_REPORT): $(CLOSED_LOOP) $(ADAPT_EVAL2) $(ADAPT_EVAL1)
	$(FW) adapt compare $(CLOSED_LOOP) build/bundles/sim build/reports/adapt/eval_sim build/bundles/sim2 build/reports/adapt/eval_sim2 --out $@

# Likelihood share of each member on member 2's own windows and on member 1's validation data.
$(ADAPT_SHARE): $(CALIBRATION_SIM2) $(DATASET_STUCK)
	$(FW) adapt share --out $@ build/bundles/sim2 build/datasets/sim_stuck:train build/datasets/sim_stuck:val build/datasets/sim:val

$(SEQUENCE_SIM): $(CALIBRATION_SIM)
	$(FW) demo build/bundles/sim --out build/reports/sequence/sim $(SEQUENCE_FLAGS)

$(SEQUENCE_SIM2): $(CALIBRATION_SIM2)
	$(FW) demo build/bundles/sim2 --out build/reports/sequence/sim2 $(SEQUENCE_FLAGS)

adapt: $(ADAPT_REPORT) $(ADAPT_SHARE) ## Stuck closed-loop episodes of bundle 1 train member 2 -> bundle sim2; compare 1 vs 2 members
	@$(FW) adapt show $(ADAPT_REPORT) --share $(ADAPT_SHARE)

# --- all: every stage, then the summary -------------------------------------------------------
# Measured: `make adapt` after `make demo` took 149 s on 2 cores (268 s with other jobs running);
# `make all` (about 200 s before) stays far below 20 min, so it includes the loop.
.PHONY: all
all: $(EVALUATE_SIM) $(DEMO_SIM) $(ADAPT_REPORT) $(ADAPT_SHARE) $(EVALUATE_SIM2) $(SEQUENCE_SIM) $(SEQUENCE_SIM2) ## collect -> dataset -> train -> export -> calibrate -> evaluate -> demo -> adapt, then print a summary
	@$(FW) report build/bundles/sim build/reports/demo --calibration-plots build/reports/calibration \
	  --evaluate $(EVALUATE_SIM) --evaluate $(EVALUATE_SIM2) --adapt $(ADAPT_REPORT) --share $(ADAPT_SHARE) \
	  --sequence $(SEQUENCE_SIM) --sequence $(SEQUENCE_SIM2)
