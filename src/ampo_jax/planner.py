"""PETS' planner: the cross-entropy method over action sequences, scored through the ensemble.

At every real step ``plan`` optimizes a sequence of ``horizon`` actions for the current state and
returns its first action (Chua et al. 2018; docs/design.md, "PETS: planning through the ensemble"):

- ``cem``: ``iterations`` rounds (fewer if every variance falls below ``min_variance``) of
  ``population`` sequences drawn from a normal around the mean, truncated at 2 standard deviations,
  the deviation capped at half the distance to the nearer action bound so no sample leaves the
  bounds; the mean and variance move towards the ``num_elites`` best sequences' with momentum
  ``alpha``. The mean starts from the previous step's solution shifted by one step (the last step
  filled with the bounds' midpoint); the variance restarts at (ub - lb)^2 / 16 on every call.
- ``sequence_returns``: a sequence's score is the mean over ``particles`` particles of the
  undiscounted sum of model-predicted rewards. Each particle is a sample path through one ensemble
  member: with ``ts-inf`` particle p of every sequence stays with member p // (particles / members)
  for the whole horizon; with ``ts-1`` the particles are re-dealt over the members at every step.
  A particle whose predicted state ends the episode (the env's termination function) counts that
  step's reward and nothing after it. A sequence whose score is not finite scores ``NAN_RETURN``.
- ``objective``: which reward that is (``PlannerConfig.reward``): the model's learned one with the
  env's termination, or the task's known reward (``MjxEnv.known_reward``) with none, as PETS plans.

The functions take the model as a ``MemberStep``, so the tests drive them with toy models and the
loop with the ensemble's elites (``ensemble_step``). ``cem``'s loop is made of ``cem_start``,
``cem_continues`` and ``cem_iteration``, and ``plan`` of ``plan_score`` and ``plan_outputs`` around
it, so that ``ampo bench`` can run the same plan one jitted iteration at a time. Everything is
shape-static: one real step's plan is a ``while_loop`` over the CEM iterations around a ``scan`` over
the horizon, all sequences and particles in one batched forward pass per member and step.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from ampo_jax import dynamics

PROPAGATIONS = ("ts-inf", "ts-1")
# What a sequence is scored by (``objective``): "learned", the model's predicted reward until the
# env's termination function ends a particle (mbrl-lib's setting); "known", the task's known reward
# of each predicted transition and no termination (the PETS code's: it never learns the reward).
REWARDS = ("learned", "known")
NAN_RETURN = -1e6  # the score of a sequence whose predicted return is not finite (the PETS code's cost 1e6)
ACTION_LOW, ACTION_HIGH = -1.0, 1.0  # every env's actions are scaled to [-1, 1] (envs.MjxEnv.action_to_ctrl)

# (obs [M, R, obs_dim], act [M, R, act_dim], key) -> (next_obs [M, R, obs_dim], reward [M, R]): one
# stochastic step of R rows through each of M members.
MemberStep = Callable[[jax.Array, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """The planner's numbers (defaults: the PETS code's halfcheetah settings). ``config.validate``
    checks what involves two fields (num_elites <= population, particles over the model's elites)."""

    horizon: int = 30  # actions per sequence
    population: int = 500  # sequences per CEM iteration
    num_elites: int = 50  # the best sequences the distribution moves towards
    iterations: int = 5  # CEM iterations per real step (at most)
    alpha: float = 0.1  # momentum: new = alpha * old + (1 - alpha) * elites'
    particles: int = 20  # sample paths per sequence; a multiple of the model's elites
    propagation: str = "ts-inf"  # ts-inf: a particle keeps its member; ts-1: re-dealt every step
    min_variance: float = 0.001  # CEM stops early once every variance is below this
    reward: str = "learned"  # one of REWARDS; config's presets choose it per env

    def __post_init__(self):
        for name in ("horizon", "population", "num_elites", "iterations", "particles"):
            if getattr(self, name) < 1:
                raise ValueError(f"planner.{name} must be a positive integer, got {getattr(self, name)}")
        if not 0 <= self.alpha < 1:
            raise ValueError(f"planner.alpha must be in [0, 1), got {self.alpha}")
        if self.propagation not in PROPAGATIONS:
            raise ValueError(f"unknown planner.propagation {self.propagation!r}; valid: {', '.join(PROPAGATIONS)}")
        if self.reward not in REWARDS:
            raise ValueError(f"unknown planner.reward {self.reward!r}; valid: {', '.join(REWARDS)}")


def ensemble_step(model: dynamics.ModelState) -> MemberStep:
    """The ensemble's elites as a ``MemberStep``: row block m goes through elite m, next state and
    reward sampled from its Gaussian (mean + std * noise), as in the model's rollouts."""
    elites = dynamics.elite_params(model)

    def step(obs, act, key):
        x = dynamics.normalize(model.normalizer, dynamics.model_inputs(obs, act))
        mean, logvar = dynamics.apply(elites, x)
        sample = mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape)
        return obs + sample[..., 1:], sample[..., 0]

    return step


def never_terminates(next_obs: jax.Array) -> jax.Array:
    """The termination function of the known reward: no predicted state ends a particle."""
    return jnp.zeros(next_obs.shape[:-1], bool)


def objective(config: PlannerConfig, env, step: MemberStep) -> tuple[MemberStep, Callable]:
    """The ``(step, termination_fn)`` a plan scores sequences with: for ``reward="learned"`` the
    model's ``step`` and the env's termination function; for ``"known"`` ``step`` with its reward
    replaced by ``env.known_reward(obs, action, next_obs)`` and ``never_terminates``."""
    if config.reward == "learned":
        return step, env.termination_fn

    def known(obs, act, key):
        nxt, _ = step(obs, act, key)
        return nxt, env.known_reward(obs, act, nxt)

    return known, never_terminates


def particle_returns(step: MemberStep, termination_fn: Callable, obs: jax.Array, seqs: jax.Array,
                     key: jax.Array, members: int, particles: int, propagation: str = "ts-inf") -> jax.Array:
    """Each particle's predicted return of each sequence from ``obs``: the summed rewards until its
    state terminates. obs [obs_dim], seqs [N, H, act_dim] -> [particles, N]. Particle slot p runs
    through member p // (particles / members); ``ts-1`` permutes each sequence's particles over the
    slots before every step (a permutation per sequence, as the PETS code does)."""
    if particles % members:
        raise ValueError(f"{particles} particles do not split evenly over {members} members")
    N, H, A = seqs.shape
    per_member = particles // members
    s = jnp.broadcast_to(obs, (particles, N, obs.shape[-1]))

    def body(carry, xs):
        s, ret, alive = carry
        act, k = xs  # act [N, A]
        k_perm, k_step = jax.random.split(k)
        if propagation == "ts-1":
            perm = jnp.argsort(jax.random.uniform(k_perm, (particles, N)), axis=0)  # [P, N]
            s = jnp.take_along_axis(s, perm[..., None], axis=0)
            ret, alive = jnp.take_along_axis(ret, perm, axis=0), jnp.take_along_axis(alive, perm, axis=0)
        a = jnp.broadcast_to(act, (particles, N, A))
        nxt, r = step(s.reshape(members, per_member * N, -1), a.reshape(members, per_member * N, A), k_step)
        nxt, r = nxt.reshape(particles, N, -1), r.reshape(particles, N)
        ret = ret + jnp.where(alive, r, 0.0)
        alive = alive & ~termination_fn(nxt)
        return (jnp.where(alive[..., None], nxt, s), ret, alive), None

    carry = (s, jnp.zeros((particles, N), s.dtype), jnp.ones((particles, N), bool))
    (_, ret, _), _ = jax.lax.scan(body, carry, (jnp.swapaxes(seqs, 0, 1), jax.random.split(key, H)))
    return ret


def sequence_returns(step: MemberStep, termination_fn: Callable, obs: jax.Array, seqs: jax.Array,
                     key: jax.Array, members: int, particles: int, propagation: str = "ts-inf") -> jax.Array:
    """Each sequence's score: the mean of its ``particle_returns``, ``NAN_RETURN`` where that is not
    finite. -> [N]."""
    mean = jnp.mean(particle_returns(step, termination_fn, obs, seqs, key, members, particles, propagation), axis=0)
    return jnp.where(jnp.isfinite(mean), mean, NAN_RETURN)


def initial_variance(shape) -> jax.Array:
    """(ub - lb)^2 / 16 everywhere: the variance every CEM call starts from."""
    return jnp.full(shape, (ACTION_HIGH - ACTION_LOW) ** 2 / 16, jnp.float32)


class CEMCarry(NamedTuple):
    """CEM's state between iterations: iterations done, the distribution's mean and variance [H, A],
    the key, and the last iteration's elite spread (the standard deviation of its elite scores)."""

    iteration: jax.Array
    mean: jax.Array
    var: jax.Array
    key: jax.Array
    elite_spread: jax.Array


def cem_start(mean: jax.Array, key: jax.Array) -> CEMCarry:
    """The carry ``cem`` starts from: ``mean`` [H, A] and ``initial_variance``, no iteration done."""
    return CEMCarry(jnp.zeros((), jnp.int32), mean, initial_variance(mean.shape), key, jnp.zeros((), mean.dtype))


def cem_continues(carry: CEMCarry, config: PlannerConfig) -> jax.Array:
    """Whether ``cem`` runs another iteration: fewer than ``iterations`` done and some variance
    still above ``min_variance``."""
    return (carry.iteration < config.iterations) & (jnp.max(carry.var) > config.min_variance)


def cem_iteration(score: Callable, carry: CEMCarry, config: PlannerConfig) -> CEMCarry:
    """One CEM iteration: ``population`` sequences sampled around the mean, scored by ``score``, the
    mean and variance moved towards the ``num_elites`` best ones'."""
    lb, ub, c = ACTION_LOW, ACTION_HIGH, config
    key, k_sample, k_score = jax.random.split(carry.key, 3)
    mean, var = carry.mean, carry.var
    sd = jnp.sqrt(jnp.minimum(var, jnp.minimum(jnp.square((mean - lb) / 2), jnp.square((ub - mean) / 2))))
    noise = jax.random.truncated_normal(k_sample, -2.0, 2.0, (c.population,) + mean.shape)
    seqs = jnp.clip(mean + sd * noise, lb, ub)
    top, idx = jax.lax.top_k(score(seqs, k_score), c.num_elites)
    elite = seqs[idx]
    mean = c.alpha * mean + (1 - c.alpha) * jnp.mean(elite, axis=0)
    var = c.alpha * var + (1 - c.alpha) * jnp.var(elite, axis=0)
    return CEMCarry(carry.iteration + 1, mean, var, key, jnp.std(top))


def cem(score: Callable, mean: jax.Array, key: jax.Array, config: PlannerConfig):
    """Maximize ``score(seqs [N, H, A], key) -> [N]`` over sequences within the action bounds,
    starting from ``mean`` [H, A]: ``cem_iteration`` while ``cem_continues``. -> (mean [H, A],
    {iterations, elite_spread}); elite_spread is the standard deviation of the last iteration's
    elite scores."""
    carry = jax.lax.while_loop(lambda c: cem_continues(c, config), lambda c: cem_iteration(score, c, config),
                               cem_start(mean, key))
    return carry.mean, dict(iterations=carry.iteration, elite_spread=carry.elite_spread)


def shift(mean: jax.Array) -> jax.Array:
    """The warm start of the next step: the solution shifted by one step, the bounds' midpoint last."""
    fill = jnp.full_like(mean[:1], (ACTION_LOW + ACTION_HIGH) / 2)
    return jnp.concatenate([mean[1:], fill], axis=0)


def initial_plan(config: PlannerConfig, act_dim: int) -> jax.Array:
    """The mean an episode starts from: the bounds' midpoint at every step, [H, act_dim]."""
    return jnp.full((config.horizon, act_dim), (ACTION_LOW + ACTION_HIGH) / 2, jnp.float32)


def plan_score(step: MemberStep, termination_fn: Callable, obs: jax.Array, config: PlannerConfig,
               members: int) -> Callable:
    """``plan``'s ``score(seqs, key) -> [N]``: ``sequence_returns`` from ``obs`` with the config's
    particles and propagation."""

    def score(seqs, key):
        return sequence_returns(step, termination_fn, obs, seqs, key, members, config.particles, config.propagation)

    return score


def plan_outputs(score: Callable, mean: jax.Array, stats: dict, key: jax.Array):
    """What ``plan`` returns from CEM's final ``mean`` and ``stats``: the first action, the next
    step's warm start and the metrics, plan_return scored with ``key``'s fresh particles."""
    metrics = dict(plan_return=score(mean[None], key)[0], plan_iterations=stats["iterations"].astype(jnp.float32),
                   plan_elite_spread=stats["elite_spread"])
    return mean[0], shift(mean), metrics


def plan(step: MemberStep, termination_fn: Callable, obs: jax.Array, warm: jax.Array, key: jax.Array,
         config: PlannerConfig, members: int):
    """One real step's plan from ``obs`` [obs_dim], CEM starting at ``warm`` [H, A] (the previous
    solution shifted, or ``initial_plan``). -> (action [A]: the final mean's first action, the next
    step's warm start, metrics ``rundir.PLAN_METRICS``: plan_return is the final mean sequence's predicted
    return, scored with fresh particles). ``cem`` gets the first key of ``jax.random.split(key)``, the
    final scoring the second."""
    k_cem, k_return = jax.random.split(key)
    score = plan_score(step, termination_fn, obs, config, members)
    mean, stats = cem(score, warm, k_cem, config)
    return plan_outputs(score, mean, stats, k_return)


def make_plan(config: PlannerConfig, env, members: int) -> Callable:
    """``plan`` through the ensemble's elites, scored by ``objective``: ``(model, obs, warm, key) ->
    (action, warm, metrics)``."""

    def act(model: dynamics.ModelState, obs, warm, key):
        step, termination_fn = objective(config, env, ensemble_step(model))
        return plan(step, termination_fn, obs, warm, key, config, members)

    return act


def batched(act: Callable) -> Callable:
    """``make_plan``'s function over a batch of envs sharing one model, each with its own warm start
    and key: ``(model, obs [N, obs_dim], warm [N, H, A], key) -> (actions [N, A], warm)``."""

    def act_all(model, obs, warm, key):
        actions, warm, _ = jax.vmap(act, in_axes=(None, 0, 0, 0))(model, obs, warm,
                                                                   jax.random.split(key, obs.shape[0]))
        return actions, warm

    return act_all


def forward_passes(config: PlannerConfig, iterations: Optional[int] = None) -> int:
    """Member forward passes (rows through one member) of one real step's plan: iterations x
    population x particles x horizon, plus the final sequence's particles x horizon. ``iterations``:
    the CEM iterations it ran (default ``config.iterations``, the most)."""
    c = config
    iterations = c.iterations if iterations is None else iterations
    return (iterations * c.population + 1) * c.particles * c.horizon


def working_bytes(config: PlannerConfig, model: dynamics.DynamicsConfig, obs_dim: int, act_dim: int,
                  envs: int = 1) -> int:
    """Bytes of the largest temporaries of ``envs`` plans at once (float32): per particle row the
    state, next state and input, a few live hidden activations and the output; the sampled sequences,
    their noise and the elite copy."""
    c = config
    rows = c.population * c.particles
    per_row = 3 * obs_dim + 2 * act_dim + 3 * max(model.hidden_sizes) + 2 * (1 + obs_dim) + 4
    return 4 * envs * (rows * per_row + 4 * c.population * c.horizon * act_dim)


def flops_per_step(config: PlannerConfig, model: dynamics.DynamicsConfig, obs_dim: int, act_dim: int,
                   iterations: Optional[int] = None) -> int:
    """Multiply-add FLOPs (2 per MAC) of the member forward passes of one real step's plan
    (``forward_passes``, at ``iterations``)."""
    return forward_passes(config, iterations) * dynamics.member_flops(model, obs_dim, act_dim)
