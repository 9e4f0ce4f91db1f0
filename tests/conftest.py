"""Session fixtures: the shared smoke runs (``smoke_runs``) that several test files read, trained once.

After each test module, JAX's in-memory caches are cleared: every compiled XLA:CPU program keeps
thousands of memory maps (about 3,950 for a smoke MBPO epoch program), and a process that holds
more than ``vm.max_map_count`` (65,530 by default) crashes in the next compile or cache read. The
whole suite compiles far more programs than that; a later module that needs one again reads it
from the persistent cache."""

import gc

import jax
import pytest

import smoke_runs


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    yield
    jax.clear_caches()
    gc.collect()


@pytest.fixture(scope="session")
def ampo_run():
    """AMPO's shared smoke run, its first 2 epochs (adaptation in epoch 0 only: stop_epoch 0, G2 2,
    2 chunks): (config, trainer, states before each epoch and after the last, seed 0's metrics)."""
    return smoke_runs.run_epochs("ampo", 2)


@pytest.fixture(scope="session")
def mbpo_run():
    """MBPO's shared smoke run (monitoring critic off, the default), all 4 epochs, as ``ampo_run``."""
    return smoke_runs.run_epochs("mbpo", smoke_runs.EPOCHS)
