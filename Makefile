# Two commands matter: `make run` (the main job) and `make test` (the fast test suite).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# The exact set CI installs (Python 3.11); pyproject.toml holds the ranges. `make install CONSTRAINTS=`
# installs the newest releases within the ranges instead (README, "Install").
CONSTRAINTS ?= constraints/py311.txt

.PHONY: install install-cluster test test-slow run bench env-speed gpu-wheels clean

install: $(STAMP)

# The cluster extra (submitit, Ray) for `ampo sweep --executor submitit|ray`; without it their tests skip.
install-cluster: $(STAMP)
	$(BIN)/python -m pip install --quiet $(if $(CONSTRAINTS),-c $(CONSTRAINTS)) -e '.[test,cluster]'

$(STAMP): pyproject.toml $(CONSTRAINTS)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(if $(CONSTRAINTS),-c $(CONSTRAINTS)) -e '.[test]'
	touch $(STAMP)

# Test processes (pytest-xdist), each given whole files (files that share compiled programs together:
# tests/conftest.py): most of the suite's time is XLA compiling, which uses one core, so two processes
# use both of a 2-core machine. TEST_WORKERS=0 runs in this one.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

# The main job: a smoke sweep of AMPO vs MBPO on inverted_pendulum, 4 seeds per cell (the two cells
# at once, one process each, each pinned to its share of the cores), then its
# figures (README, "The two commands"). Finished cells are skipped, so a second call only redraws.
run: $(STAMP)
	$(BIN)/ampo sweep experiments/main.toml --size smoke --out runs/main_smoke --workers 2
	$(BIN)/ampo plot runs/main_smoke

# Throughput per phase (eager / per-step jit / compiled), seeds scaling, compile times
# (docs/benchmarks.md); 15 min on a 2-core AMD EPYC, 55 min on an older one (Zen 1). Time it alone.
# `ampo bench --quick` takes about 4.
bench: $(STAMP)
	$(BIN)/ampo bench --out runs/bench --overwrite

# Every env built under both models (gym, fast), stepped with random actions and timed at batch 1 and 128 (docs/environments.md, "Speed").
env-speed: $(STAMP)
	$(BIN)/python experiments/env_speed.py --out runs/env_speed

# The wheels scripts/gpu_setup.sh installs on a GPU machine with no network (docs/usage.md, "Running on a GPU").
gpu-wheels:
	bash scripts/gpu_wheels.sh

clean:
	rm -rf $(VENV) .pytest_cache runs
