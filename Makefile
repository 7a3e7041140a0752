# hnf: set-up, the main job on an embedded shape, tests and benchmarks.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
RUNS   ?= runs

.PHONY: setup demo test lint bench bench-fields clean

## setup: create .venv with the CPU build of torch 2.13.0 and hnf (editable) + test tools
setup:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev]'

## demo: the main job on the built-in torus (no download, no shared file)
demo:
	mkdir -p $(RUNS)
	$(BIN)/hnf train --shape torus -o $(RUNS)/torus.ckpt --force

## test: the whole test suite (what CI runs)
test:
	$(BIN)/python -m pytest -q

lint:
	$(BIN)/ruff check hnf_cli tests benchmarks examples

## bench: speed measurements (results under benchmarks/results/)
bench: bench-fields

bench-fields:
	$(BIN)/python benchmarks/bench_fields.py

clean:
	rm -rf $(RUNS) benchmarks/results .pytest_cache
