# Two commands matter: `make run` (the main job) and `make test` (the fast test suite).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install test test-slow run env-speed clean

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

# The main job: SAC on inverted_pendulum, 3 seeds side by side, 15,000 env steps (README, "Results").
run: $(STAMP)
	$(BIN)/ampo train --env inverted_pendulum --algo sac --seeds 3 --epochs 60 --out runs/sac_inverted_pendulum --overwrite

# Every env built, stepped with random actions and timed at batch 1 and 128 (the README's env table).
env-speed: $(STAMP)
	$(BIN)/python experiments/env_speed.py --out runs/env_speed

clean:
	rm -rf $(VENV) .pytest_cache runs
