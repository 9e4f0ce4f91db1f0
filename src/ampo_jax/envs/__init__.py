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
# model files' 4-8 iterations and 50 line-search iterations (3-12x more steps/s at batch 128).
# Whether to keep the Euler integrator's implicit damping was measured per env (docs/environments.md, "Solver
# tuning"): turning it off changed s' - s by 4-12% (median) on inverted_pendulum, halfcheetah and
# humanoid, but kept ant and walker2d closer to the model file's dynamics (ant's random-policy
# termination rate is 4x off with it on). The swimmer integrates with RK4, where the flag has no effect.
TUNED = SolverOptions(solver="newton", iterations=1, ls_iterations=4)
TUNED_NO_EULERDAMP = SolverOptions(solver="newton", iterations=1, ls_iterations=4, eulerdamp=False)
XML_DEFAULTS = SolverOptions()

# name -> (env class, solver options used by default)
ENVS: dict[str, tuple[type[MjxEnv], SolverOptions]] = {
    "inverted_pendulum": (tasks.InvertedPendulum, TUNED),
    "swimmer": (tasks.FixedSwimmer, TUNED),
    "hopper": (tasks.Hopper, TUNED),
    "walker2d": (tasks.Walker2d, TUNED_NO_EULERDAMP),
    "ant": (tasks.Ant, TUNED_NO_EULERDAMP),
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
           "TUNED_NO_EULERDAMP", "XML_DEFAULTS"]
