"""Session fixtures: the shared smoke runs (``smoke_runs``) that several test files read, trained once."""

import pytest

import smoke_runs


@pytest.fixture(scope="session")
def ampo_run():
    """AMPO's shared smoke run, its first 2 epochs (adaptation in epoch 0 only: stop_epoch 0, G2 2,
    2 chunks): (config, trainer, states before each epoch and after the last, seed 0's metrics)."""
    return smoke_runs.run_epochs("ampo", 2)


@pytest.fixture(scope="session")
def mbpo_run():
    """MBPO's shared smoke run (monitoring critic off, the default), all 4 epochs, as ``ampo_run``."""
    return smoke_runs.run_epochs("mbpo", smoke_runs.EPOCHS)
