# quadtk — the two commands of the README:
#   make fit    set up (once) and fit superquadrics to the built-in default scene
#   make test   set up (once) and run the test suite
#   make gpu-check   on a machine with an NVIDIA GPU: the GPU acceptance check (scripts/gpu_check.sh)
VENV ?= .venv
export QUADTK_THREADS ?= 2
# make test: pytest-xdist workers, QUADTK_THREADS shared between them (tests/conftest.py); tests
# of one file run in one worker (their module fixtures are built once)
TEST_WORKERS ?= 2

.PHONY: setup fit test bench gpu-check

setup:
	@bash scripts/setup.sh

fit: setup
	$(VENV)/bin/quadtk fit --out out/default --force $(ARGS)

test: setup
	$(VENV)/bin/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile $(ARGS)

bench: setup
	$(VENV)/bin/python benchmarks/bench_mixture.py $(ARGS)

gpu-check: setup
	@QUADTK_VENV=$(VENV) bash scripts/gpu_check.sh $(ARGS)
