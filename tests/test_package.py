"""Package-level behaviour: the persistent compilation cache is on by default and overridable."""

import os
import subprocess
import sys

PROBE = "import ampo_jax, jax; print(jax.config.jax_compilation_cache_dir)"


def _cache_dir(env_overrides):
    env = {k: v for k, v in os.environ.items() if k not in ("AMPO_JAX_CACHE_DIR", "JAX_COMPILATION_CACHE_DIR")}
    env.update(env_overrides)
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    return out.stdout.strip().splitlines()[-1]


def test_compilation_cache_defaults_to_a_per_user_folder(tmp_path):
    assert _cache_dir({"XDG_CACHE_HOME": str(tmp_path)}) == str(tmp_path / "ampo_jax" / "jax")


def test_compilation_cache_folder_is_overridable_and_can_be_disabled(tmp_path):
    assert _cache_dir({"AMPO_JAX_CACHE_DIR": str(tmp_path / "c")}) == str(tmp_path / "c")
    assert _cache_dir({"AMPO_JAX_CACHE_DIR": "off"}) == "None"


def test_import_turns_off_the_concurrent_cpu_scheduler_unless_told_otherwise():
    probe = "import ampo_jax, os; print(os.environ.get('XLA_FLAGS', ''))"
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "AMPO_JAX_CONCURRENT_SCHEDULER")}
    run = lambda extra: subprocess.run([sys.executable, "-c", probe], env={**env, **extra},
                                       capture_output=True, text=True, check=True).stdout.strip()
    assert run({}) == "--xla_cpu_enable_concurrency_optimized_scheduler=false"
    assert run({"XLA_FLAGS": "--xla_dump_to=/tmp/x"}) == "--xla_dump_to=/tmp/x --xla_cpu_enable_concurrency_optimized_scheduler=false"
    assert run({"AMPO_JAX_CONCURRENT_SCHEDULER": "1"}) == ""
