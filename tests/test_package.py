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


def _scheduler_probe(code: str):
    """``run(extra_env)`` -> what ``code`` prints in a fresh process whose environment has none of the
    scheduler variables but those in ``extra_env``."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("XLA_FLAGS", "AMPO_JAX_CONCURRENT_SCHEDULER", "AMPO_JAX_OWN_XLA_FLAG")}
    return lambda extra: subprocess.run([sys.executable, "-c", code], env={**env, **extra},
                                        capture_output=True, text=True, check=True).stdout.strip()


def test_import_turns_off_the_concurrent_cpu_scheduler_unless_told_otherwise():
    run = _scheduler_probe("import ampo_jax, os; print(os.environ.get('XLA_FLAGS', ''))")
    ours = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
    assert run({}) == ours
    assert run({"XLA_FLAGS": "--xla_dump_to=/tmp/x"}) == "--xla_dump_to=/tmp/x " + ours
    assert run({"AMPO_JAX_CONCURRENT_SCHEDULER": "1"}) == ""
    # a user's own scheduler choice wins: nothing of ours beside it
    for own in ("--xla_cpu_scheduler_type=default", "--xla_cpu_enable_concurrency_optimized_scheduler=true"):
        assert run({"XLA_FLAGS": own}) == own


def test_a_child_process_does_not_take_the_parents_flag_for_the_users_choice():
    """A process started by one that imported the package inherits our flag and its mark: the child
    adds it once, not twice, and still compiles its programs with XLA's default scheduler where safe;
    a scheduler the child's caller added after ours is the user's, and ours goes."""
    run = _scheduler_probe("import ampo_jax, os; from ampo_jax import xla; print(os.environ['XLA_FLAGS'], '|', "
                           "ampo_jax._USER_XLA_FLAGS, '|', xla.user_chose_scheduler())")
    ours = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
    mark = {"AMPO_JAX_OWN_XLA_FLAG": ours}
    assert run({"XLA_FLAGS": ours, **mark}) == f"{ours} |  | False"
    inherited = f"--xla_dump_to=/tmp/x {ours} --xla_force_host_platform_device_count=2"
    assert run({"XLA_FLAGS": inherited, **mark}) == \
        f"--xla_dump_to=/tmp/x --xla_force_host_platform_device_count=2 {ours} | " \
        "--xla_dump_to=/tmp/x --xla_force_host_platform_device_count=2 | False"
    own = "--xla_cpu_scheduler_type=default"
    assert run({"XLA_FLAGS": f"{ours} {own}", **mark}) == f"{own} | {own} | True"
    assert run({"XLA_FLAGS": ours}) == f"{ours} | {ours} | True"  # no mark: the user's own flag


def test_importing_the_package_plot_and_rundir_loads_no_jax_but_jax_then_uses_the_cache(tmp_path):
    probe = ("import sys, ampo_jax, ampo_jax.rundir, ampo_jax.algorithms, ampo_jax.plot; "
             "print(sorted(m for m in ('jax', 'jaxlib', 'flax', 'optax') if m in sys.modules)); "
             "import jax; print(jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)")
    env = {k: v for k, v in os.environ.items() if k not in ("AMPO_JAX_CACHE_DIR", "JAX_COMPILATION_CACHE_DIR",
                                                            "AMPO_JAX_OWN_CACHE_DIR")}
    out = subprocess.run([sys.executable, "-c", probe], env={**env, "AMPO_JAX_CACHE_DIR": str(tmp_path / "c")},
                         capture_output=True, text=True, check=True).stdout.strip().splitlines()
    assert out == ["[]", f"{tmp_path / 'c'} 0.5"]


def test_a_child_with_its_own_cache_folder_gets_it_not_the_parents(tmp_path):
    parent = ("import ampo_jax, os, subprocess, sys; env = dict(os.environ, AMPO_JAX_CACHE_DIR=sys.argv[1]); "
              "subprocess.run([sys.executable, '-c', sys.argv[2]], env=env, check=True)")
    env = {k: v for k, v in os.environ.items() if k not in ("AMPO_JAX_CACHE_DIR", "JAX_COMPILATION_CACHE_DIR",
                                                            "AMPO_JAX_OWN_CACHE_DIR")}
    env["AMPO_JAX_CACHE_DIR"] = str(tmp_path / "parent")
    for child_dir, expected in ((str(tmp_path / "child"), str(tmp_path / "child")), ("off", "None")):
        out = subprocess.run([sys.executable, "-c", parent, child_dir, PROBE], env=env, capture_output=True,
                             text=True, check=True).stdout.strip().splitlines()
        assert out[-1] == expected
    # a folder set through JAX's own variable is left alone
    assert _cache_dir({"JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jax_own")}) == str(tmp_path / "jax_own")
