# eve_gym: the two README commands. Both run `make setup` first (idempotent).
VENV ?= .venv
PY := $(VENV)/bin/python
PYTEST_ARGS ?=
## pytest-xdist processes for `make test` (auto: one per core); TEST_WORKERS=0 runs in this process.
TEST_WORKERS ?= auto

.PHONY: setup demo test test-fast lint format-check bench
setup:
	bash scripts/setup.sh

## The main job: a steered vs unsteered evaluation on the embedded defaults (prints the table).
demo: setup
	$(PY) -m eve_gym.cli.eval --preset demo

## The whole test suite (sim, vlm and slow markers included), on every core (pytest-xdist).
test: setup
	$(PY) -m pytest -n $(TEST_WORKERS) $(PYTEST_ARGS)

## The fast subset: no simulator, no slow tests (seconds, for the edit-test loop).
test-fast: setup
	$(PY) -m pytest -m "not sim and not slow" $(PYTEST_ARGS)

lint: setup
	$(VENV)/bin/ruff check eve_gym tests benchmarks scripts

## ruff format --check on the files already formatted (.ci/formatted.txt; the rest follows file by file).
format-check: setup
	$(VENV)/bin/ruff format --check $$(grep -v '^#' .ci/formatted.txt)

bench: setup
	$(PY) benchmarks/run_all.py
