"""ampo_jax: AMPO, MBPO and SAC in JAX with MuJoCo MJX environments, compiled end to end.

Importing the package turns on JAX's persistent compilation cache, so a second run of the same
program skips XLA compilation. The cache folder is ``$AMPO_JAX_CACHE_DIR`` if set (set it to an empty
string or ``off`` to disable the cache), else ``$XDG_CACHE_HOME/ampo_jax/jax`` (``~/.cache/ampo_jax/jax``).
A cache directory already configured through JAX's own ``JAX_COMPILATION_CACHE_DIR`` is left alone.
"""

import os

__version__ = "0.1.0"


def _enable_compilation_cache() -> None:
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    path = os.environ.get("AMPO_JAX_CACHE_DIR")
    if path is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        path = os.path.join(base, "ampo_jax", "jax")
    if path.strip().lower() in ("", "off", "none", "0"):
        return
    jax.config.update("jax_compilation_cache_dir", path)
    # Cache every program that took at least half a second to compile (JAX's default is 1 s).
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


_enable_compilation_cache()
