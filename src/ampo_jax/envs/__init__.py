"""MJX environments of the AMPO paper: ``make(name)`` and the table they are built from.

>>> env = make("hopper")
>>> state = env.reset(jax.random.key(0))
>>> state = env.step(state, jnp.zeros(env.spec.act_dim))
>>> done_in_model = env.termination_fn(state.next_obs)   # == state.terminated on real transitions
"""

from __future__ import annotations

from typing import Optional

from ampo_jax.envs.base import EnvSpec, EnvState, MjxEnv, SolverOptions
from ampo_jax.envs import tasks

# Solver settings for CPU speed: one Newton iteration with 4 line-search iterations instead of the
# model files' 4-8 iterations and 50 line-search iterations (2-7x more steps/s at batch 128). Implicit
# Euler damping stays on: turning it off bought no speed here but changed s' - s by 4-7% on
# inverted_pendulum and halfcheetah (README, "Solver tuning", has the measurements).
TUNED = SolverOptions(solver="newton", iterations=1, ls_iterations=4)
XML_DEFAULTS = SolverOptions()

# name -> (env class, solver options used by default)
ENVS: dict[str, tuple[type[MjxEnv], SolverOptions]] = {
    "inverted_pendulum": (tasks.InvertedPendulum, TUNED),
    "swimmer": (tasks.FixedSwimmer, TUNED),
    "hopper": (tasks.Hopper, TUNED),
    "walker2d": (tasks.Walker2d, TUNED),
    "ant": (tasks.Ant, TUNED),
    "halfcheetah": (tasks.HalfCheetah, TUNED),
    "humanoid": (tasks.Humanoid, TUNED),
}
ENV_NAMES = tuple(ENVS)


def make(name: str, *, solver: Optional[SolverOptions] = None, episode_length: int = 1000) -> MjxEnv:
    """Build env ``name``. ``solver`` overrides the tuned solver settings (``XML_DEFAULTS`` keeps the
    model file's own); ``episode_length`` is the time limit in steps (truncation, not termination)."""
    if name not in ENVS:
        raise ValueError(f"unknown env {name!r}; valid names: {', '.join(ENV_NAMES)}")
    if int(episode_length) < 1:
        raise ValueError(f"episode_length must be a positive integer, got {episode_length!r}")
    cls, default_solver = ENVS[name]
    return cls(solver=default_solver if solver is None else solver, episode_length=episode_length)


__all__ = ["make", "ENVS", "ENV_NAMES", "EnvSpec", "EnvState", "MjxEnv", "SolverOptions", "TUNED",
           "XML_DEFAULTS"]
