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

help: ## List the targets a newcomer would type
	@grep -hE '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-10s %s\n", $$1, $$2}'

setup: $(STAMP) ## Create .venv with pip and install forcewatch (editable) with the pinned versions

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[dev]'
	touch $@

test: $(STAMP) ## Run the test suite
	$(BIN)/python -m pytest -q -n $(JOBS) --timeout 600 tests

lint: $(STAMP) ## Run ruff and mypy
	$(BIN)/ruff check .
	$(BIN)/mypy

# Each area appends its benchmark script with `BENCH_SCRIPTS += tests/bench/bench_x.py`.
BENCH_SCRIPTS :=

bench: $(STAMP) ## Run the benchmarks in tests/bench/ and print their figures
	@set -e; for script in $(BENCH_SCRIPTS); do echo "== $$script"; $(BIN)/python $$script; done

clean: ## Remove build outputs (keeps .venv)
	rm -rf build .pytest_cache .mypy_cache .ruff_cache

# --- dataset (pipeline): simulated episodes -> window dataset ---------------------------------
.PHONY: dataset dataset-kuka
DATASET_SIM := build/datasets/sim/info.json

$(DATASET_SIM): $(STAMP) build/episodes/train/manifest.json datasets/sim.yaml
	$(FW) dataset datasets/sim.yaml --out build/datasets/sim --jobs $(JOBS)

dataset: $(DATASET_SIM) ## Build the simulated window dataset build/datasets/sim from build/episodes/train

dataset-kuka: $(STAMP) ## Build build/datasets/kuka_iiwa from the real KUKA CSV in ../shared/realdata
	$(FW) dataset datasets/kuka_iiwa.yaml --out build/datasets/kuka_iiwa --jobs $(JOBS)

BENCH_SCRIPTS += tests/bench/bench_dataset.py

# --- synthetic logs and the simulator MCAP writer (tests/synthetic, sim_collect/mcap_writer) ---
BENCH_SCRIPTS += tests/bench/bench_mcap_writer.py

# --- via-point movement primitive and wiping pattern (sim_collect/vmp, sim_collect/wiping_pattern) ---
BENCH_SCRIPTS += tests/bench/bench_vmp.py
