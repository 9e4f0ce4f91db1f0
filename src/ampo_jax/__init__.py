"""ampo_jax: AMPO, MBPO and SAC in JAX with MuJoCo MJX environments, compiled end to end.

Importing the package turns on JAX's persistent compilation cache, so a second run of the same
program skips XLA compilation. The cache folder is ``$AMPO_JAX_CACHE_DIR`` if set (set it to an empty
string or ``off`` to disable the cache), else ``$XDG_CACHE_HOME/ampo_jax/jax`` (``~/.cache/ampo_jax/jax``).
A cache directory already configured through JAX's own ``JAX_COMPILATION_CACHE_DIR`` is left alone.
Where jax is not imported yet, the setting goes through JAX's environment variables (which jax reads
when it is imported), so importing the package does not import jax: ``ampo_jax.plot``,
``ampo_jax.rundir`` and ``ampo_jax.algorithms`` stay light. ``AMPO_JAX_OWN_CACHE_DIR`` marks the
variable as ours, so a child process with its own ``AMPO_JAX_CACHE_DIR`` still gets that one.

It also adds ``--xla_cpu_enable_concurrency_optimized_scheduler=false`` to ``XLA_FLAGS`` (unless
``XLA_FLAGS`` already chooses a CPU scheduler, with that flag or ``--xla_cpu_scheduler_type``, or
``AMPO_JAX_CONCURRENT_SCHEDULER=1``: a user's own flags win; ``AMPO_JAX_OWN_XLA_FLAG`` marks it as
ours, so a child process does not take it for the user's), making the memory-optimized scheduler
every program's default. With XLA's default scheduler, two LAPACK factorizations that no data path
orders can run at once and deadlock XLA:CPU's thread pool (docs/troubleshooting.md). The run's own
programs are compiled through ``ampo_jax.xla``, which gives XLA's default scheduler back to every
program that has no such pair. The flag must be set before JAX creates its CPU client, so import
ampo_jax before running any JAX code.
"""

import os
import sys

__version__ = "0.1.0"


_OWN = "AMPO_JAX_OWN_CACHE_DIR"  # equals JAX_COMPILATION_CACHE_DIR where this package set that


def _cache_path():
    """The cache folder ``AMPO_JAX_CACHE_DIR`` asks for (or the per-user default); None for off."""
    path = os.environ.get("AMPO_JAX_CACHE_DIR")
    if path is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        path = os.path.join(base, "ampo_jax", "jax")
    return None if path.strip().lower() in ("", "off", "none", "0") else path


def _enable_compilation_cache() -> None:
    jax_dir = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if jax_dir and os.environ.get(_OWN) != jax_dir:
        return  # configured through JAX's own variable
    path = _cache_path()
    if "jax" in sys.modules:  # jax has read its environment already: set its config
        import jax

        jax.config.update("jax_compilation_cache_dir", path)
        if path is not None:
            # Cache every program that took at least half a second to compile (JAX's default is 1 s).
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        return
    if path is None:
        os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
        os.environ.pop(_OWN, None)
        return
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[_OWN] = path
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")


# A user's XLA_FLAGS that choose the CPU scheduler themselves get no flag of ours beside them.
_SCHEDULER_FLAGS = ("xla_cpu_enable_concurrency_optimized_scheduler", "xla_cpu_scheduler_type")
_FLAG = f"--{_SCHEDULER_FLAGS[0]}=false"  # the one this package adds
# Set to _FLAG where this package added it: a child process inherits both, and takes ours back out
# before it reads the user's flags (else every subprocess of a run, a sweep's workers, a test
# process of pytest-xdist, would count our flag as the user's choice).
_OWN_FLAG = "AMPO_JAX_OWN_XLA_FLAG"


def _user_xla_flags() -> str:
    """XLA_FLAGS without the flag an ancestor process that imported this package added."""
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get(_OWN_FLAG) == _FLAG:
        head, found, tail = flags.rpartition(_FLAG)
        if found:
            flags = " ".join((head + tail).split())
    return flags


def _avoid_cpu_pool_deadlock(user_flags: str) -> None:
    if any(f in user_flags for f in _SCHEDULER_FLAGS) or os.environ.get("AMPO_JAX_CONCURRENT_SCHEDULER") == "1":
        os.environ.pop(_OWN_FLAG, None)
        if "XLA_FLAGS" in os.environ:  # an inherited flag of ours goes
            os.environ["XLA_FLAGS"] = user_flags
        return
    os.environ["XLA_FLAGS"] = (user_flags + " " + _FLAG).strip()
    os.environ[_OWN_FLAG] = _FLAG


_USER_XLA_FLAGS = _user_xla_flags()  # before ours are added (ampo_jax.xla reads it)
_avoid_cpu_pool_deadlock(_USER_XLA_FLAGS)
_enable_compilation_cache()
