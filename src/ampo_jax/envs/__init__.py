"""MJX environments of the AMPO paper: ``make(name, model=...)`` and the table they are built from.

>>> env = make("hopper")                  # Gym's model file, as the paper ran it
>>> fast = make("hopper", model="fast")   # Brax's trimmed model file and a speed-tuned solver
>>> state = env.reset(jax.random.key(0))
>>> state = env.step(state, jnp.zeros(env.spec.act_dim))
>>> done_in_model = env.termination_fn(state.next_obs)   # == state.terminated on real transitions
"""

from __future__ import annotations

from typing import Optional

from ampo_jax import threefry  # noqa: F401  (jax.random's hash, compiled faster on CPU)
from ampo_jax.envs.base import EnvSpec, EnvState, MjxEnv, SolverOptions
from ampo_jax.envs import tasks
from ampo_jax.envs.tasks import MODELS

# The "gym" model's solver: the model file's own (Newton, Gym's iteration count), with 10 line-search
# iterations instead of 50. In float32 MJX's line search cannot reach the tolerance that MuJoCo C's
# float64 one stops at, so under vmap it ran all 50 iterations every step: 4.2x slower at batch 128
# (hopper), for no measurable difference from MuJoCo C (docs/environments.md, "The two models").
# Humanoid's file asks for PGS, which MJX lacks; Newton converges to the same solution of the same
# (strictly convex) constraint problem.
GYM_SOLVER = SolverOptions(solver="newton", ls_iterations=10)

# The "fast" model's solver settings, for CPU speed: one Newton iteration with 4 line-search
# iterations instead of Brax's files' 4-8 iterations and 50 line-search iterations (3-12x more
# steps/s at batch 128). Whether to keep the Euler integrator's implicit damping was measured per
# env (docs/environments.md, "The fast model's solver tuning"): turning it off changed s' - s by 4-12% (median) on inverted_pendulum, halfcheetah and
# humanoid, but kept ant and walker2d closer to the model file's dynamics (ant's random-policy
# termination rate is 4x off with it on). The swimmer integrates with RK4, where the flag has no effect.
TUNED = SolverOptions(solver="newton", iterations=1, ls_iterations=4)
TUNED_NO_EULERDAMP = SolverOptions(solver="newton", iterations=1, ls_iterations=4, eulerdamp=False)
XML_DEFAULTS = SolverOptions()

# name -> (env class, the "fast" model's solver options)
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


def default_solver(name: str, model: str = "gym") -> SolverOptions:
    """The solver options ``make(name, model=model)`` applies unless given others."""
    return GYM_SOLVER if model == "gym" else ENVS[name][1]


def make(name: str, *, model: str = "gym", solver: Optional[SolverOptions] = None,
         episode_length: int = 1000) -> MjxEnv:
    """Build env ``name`` from ``model``'s files: "gym" (Gym's own, the default) or "fast" (Brax's,
    with a speed-tuned solver). ``solver`` overrides the model's solver settings (``XML_DEFAULTS``
    keeps the model file's own); ``episode_length`` is the time limit in steps (truncation, not
    termination)."""
    if name not in ENVS:
        raise ValueError(f"unknown env {name!r}; valid names: {', '.join(ENV_NAMES)}")
    if model not in MODELS:
        raise ValueError(f"unknown env model {model!r}; valid: {', '.join(MODELS)}")
    if int(episode_length) < 1:
        raise ValueError(f"episode_length must be a positive integer, got {episode_length!r}")
    cls = ENVS[name][0]
    return cls(model=model, solver=default_solver(name, model) if solver is None else solver,
               episode_length=episode_length)


def from_config(cfg) -> MjxEnv:
    """The env of a run's config (``cfg.env``, built from ``cfg.env_model``'s files)."""
    return make(cfg.env, model=cfg.env_model)


__all__ = ["make", "from_config", "default_solver", "ENVS", "ENV_NAMES", "MODELS", "EnvSpec", "EnvState", "MjxEnv",
           "SolverOptions", "GYM_SOLVER", "TUNED", "TUNED_NO_EULERDAMP", "XML_DEFAULTS"]
