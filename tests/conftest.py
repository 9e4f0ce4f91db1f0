"""Session fixtures: the shared smoke runs (``smoke_runs``) that several test files read, trained once.

After each test module, JAX's in-memory caches are cleared: every compiled XLA:CPU program keeps
thousands of memory maps (about 3,950 for a smoke MBPO epoch program), and a process that holds
more than ``vm.max_map_count`` (65,530 by default) crashes in the next compile or cache read. The
whole suite compiles far more programs than that; a later module that needs one again reads it
from the persistent cache."""

import gc
import os

import jax
import pytest

import smoke_runs


# Files whose tests compile the same programs or read the same session fixtures, run in one test
# process (``make test``'s ``--dist loadgroup``): the env tests' random rollouts and the MuJoCo C
# comparison step each env through one program (``envs.reference.rollout``), five files read the
# shared smoke runs below, and three train SAC at the smoke size on the default env model (the CLI's
# runs and the sweeps' cells, one set of programs). Two processes compiling the same program at the
# same time would both pay for it, and each process trains a session fixture it needs once.
SHARED_PROGRAMS = {
    "test_envs": "envs", "test_gym_reference": "envs",
    **{name: "sac_smoke" for name in ("test_cli", "test_sweep", "test_executors")},
    **{name: "smoke_runs" for name in ("test_ampo", "test_checkpoint", "test_mbpo", "test_multistep", "test_plot")},
}


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Every test in an xdist group: its file's (so ``--dist loadgroup`` keeps a file in one process,
    as ``loadfile`` does) or its file's ``SHARED_PROGRAMS`` group."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            module = os.path.splitext(os.path.basename(item.nodeid.split("::")[0]))[0]
            item.add_marker(pytest.mark.xdist_group(SHARED_PROGRAMS.get(module, module)))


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
