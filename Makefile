# eve_gym: the two README commands. Both run `make setup` first (idempotent).
VENV ?= .venv
PY := $(VENV)/bin/python
PYTEST_ARGS ?=
## pytest-xdist processes for `make test`: one per core, plus one (on 2 cores the suite left ~10% of the CPU idle
## while its tests waited on subprocesses, servers and hangs; a fresh clone of 6da18e3 ran its pytest in 928.6 s
## with 3 workers, 1041.9 s with 2); TEST_WORKERS=auto: one per core; TEST_WORKERS=0 runs in this process.
TEST_WORKERS ?= $(shell echo $$(( $$(nproc) + 1 )))

.PHONY: setup setup-gpu gpu-check demo test test-fast lint format-check bench
setup:
	bash scripts/setup.sh

## A CUDA machine: `make setup`, then a CUDA build of the same torch in its place (docs/scaling.md).
## Not run on the project's CPU machines; pick the index of your CUDA version with TORCH_CUDA_INDEX.
TORCH_CUDA_INDEX ?= https://download.pytorch.org/whl/cu126
setup-gpu: setup
	$(PY) -m pip install --force-reinstall --no-deps --index-url $(TORCH_CUDA_INDEX) "torch==$$($(PY) -c 'import torch; print(torch.__version__.split("+")[0])')"
	$(PY) -c "import torch; assert torch.cuda.is_available(), 'torch sees no CUDA device'; print('[setup-gpu] ok:', torch.__version__, torch.cuda.get_device_name(0))"

## On a CUDA machine: steered vs nominal replan time at B = 1, 16, 64 on ManiSkill's GPU backend (< 8 min).
gpu-check:
	bash scripts/gpu_check.sh outputs/gpu_check.json

## The main job: a steered vs unsteered evaluation on the embedded defaults (prints the table).
demo: setup
	$(PY) -m eve_gym.cli.eval --preset demo

## The whole test suite (sim, vlm and slow markers included), on every core (pytest-xdist). --dist loadgroup: the
## tests marked with one `xdist_group` (those that share a module's expensive run, and the Ray tests: one local
## cluster at a time) go to one worker; the rest are spread as with --dist load.
test: setup
	$(PY) -m pytest -n $(TEST_WORKERS) --dist loadgroup $(PYTEST_ARGS)

## The fast subset: no simulator (doctests that build envs are marked sim in conftest.py), no slow tests.
test-fast: setup
	$(PY) -m pytest -m "not sim and not slow" $(PYTEST_ARGS)

## ruff, then the import graph (.importlinter: eve_gym's layers, no circle, no upward import; lint-imports reads
## the tree in the current directory).
lint: setup
	$(VENV)/bin/ruff check eve_gym tests benchmarks scripts research
	$(VENV)/bin/lint-imports --config .importlinter --no-cache

## ruff format --check on the files already formatted (.ci/formatted.txt; the rest follows file by file).
format-check: setup
	$(VENV)/bin/ruff format --check $$(grep -v '^#' .ci/formatted.txt)

bench: setup
	$(PY) benchmarks/run_all.py
