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
