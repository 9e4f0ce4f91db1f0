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
