"""SLBO's pieces (Luo et al., ICLR 2019): the stage's numbers, its policy state, OU exploration noise
and the virtual rollouts TRPO learns from.

A stage (one epoch of ``loop``, one row of metrics.csv; docs/design.md, "SLBO: stages of TRPO in the
model") is:

1. ``loop.epoch_length`` real steps with the stochastic policy plus Ornstein-Uhlenbeck noise
   (``ou_step``; the noise's state carries over between stages and is never reset);
2. ``iterations`` rounds, each ``model_steps`` Adam steps of the ensemble on the multi-step loss
   (``model_training.steps_on`` on the stage's data, prepared once; ``model.loss = multistep``), then ``policy_updates`` TRPO updates
   (``trpo.update``), each on a fresh batch of ``virtual_envs`` model rollouts of ``rollout_steps``
   steps from start states of the real env's reset distribution (``virtual_rollout``).

Policy and value read observations standardized with the model's current input statistics (SLBO
shares one normalizer among model, policy and value); the entropy bonus is
``trpo.entropy_coef`` before stage ``entropy_stop_stage`` and 0 from then on.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from ampo_jax import dynamics, nets, trpo
from ampo_jax.planner import ACTION_HIGH, ACTION_LOW  # every env's actions are scaled to [-1, 1]

STATE_CLIP = 100.0  # a predicted state is clipped to +-100 standard deviations (SLBO's model does this)


@dataclasses.dataclass(frozen=True)
class SLBOConfig:
    """A stage's numbers (defaults: the official code's ``configs/algos/slbo.yml``)."""

    iterations: int = 20  # rounds of (model steps, policy updates) per stage (n_iters)
    model_steps: int = 100  # Adam steps of the multi-step loss per round (n_model_iters)
    policy_updates: int = 40  # TRPO updates per round (n_policy_iters)
    virtual_envs: int = 8  # model rollouts per TRPO batch (plan.n_envs)
    rollout_steps: int = 500  # steps of each: a batch is virtual_envs x rollout_steps samples (plan.max_steps)
    ou_theta: float = 0.15  # OU noise: x <- x + theta (0 - x) + sigma N(0, 1), added to the real actions
    ou_sigma: float = 0.3
    entropy_stop_stage: int = 50  # the entropy bonus is 0 from this stage on
    start_states: int = 256  # real reset states drawn per stage, the virtual envs' start distribution (ours)

    def __post_init__(self):
        for name in ("iterations", "model_steps", "policy_updates", "virtual_envs", "rollout_steps", "start_states"):
            if getattr(self, name) < 1:
                raise ValueError(f"slbo.{name} must be a positive integer, got {getattr(self, name)}")
        if self.ou_theta < 0 or self.ou_sigma < 0:
            raise ValueError(f"slbo.ou_theta and slbo.ou_sigma must be >= 0, got {self.ou_theta}, {self.ou_sigma}")
        if self.entropy_stop_stage < 0:
            raise ValueError(f"slbo.entropy_stop_stage must be >= 0, got {self.entropy_stop_stage}")


class SLBOState(struct.PyTreeNode):
    """What SLBO carries between stages besides the model: policy, value and their optimizer, the OU
    noise's state, and the observation statistics the policy was trained with (evaluation reads them)."""

    trpo: trpo.TRPOState
    ou: jax.Array  # [act_dim]
    obs_mean: jax.Array  # [obs_dim]
    obs_std: jax.Array  # [obs_dim]


def init(key: jax.Array, obs_dim: int, act_dim: int, config: trpo.TRPOConfig) -> SLBOState:
    """A fresh policy and value, zero noise, identity statistics (stage 0 acts on raw observations)."""
    return SLBOState(trpo=trpo.init(key, obs_dim, act_dim, config), ou=jnp.zeros(act_dim),
                     obs_mean=jnp.zeros(obs_dim), obs_std=jnp.ones(obs_dim))


def standardize(state: SLBOState, obs: jax.Array) -> jax.Array:
    """obs [..., obs_dim] -> (obs - mean) / std, the policy's and value's input."""
    return (obs - state.obs_mean) / state.obs_std


def with_model_statistics(state: SLBOState, model: dynamics.ModelState) -> SLBOState:
    """``state`` reading the model's input statistics (the observation part of its normalizer)."""
    obs_dim = state.obs_mean.shape[0]
    return state.replace(obs_mean=model.normalizer.mean[:obs_dim], obs_std=model.normalizer.std[:obs_dim])


def ou_step(x: jax.Array, key: jax.Array, config: SLBOConfig) -> jax.Array:
    """One step of the Ornstein-Uhlenbeck noise around 0: x + theta (0 - x) + sigma N(0, I)."""
    return x - config.ou_theta * x + config.ou_sigma * jax.random.normal(key, x.shape)


def explore_action(state: SLBOState, obs: jax.Array, key: jax.Array, config: SLBOConfig):
    """The real env's action while collecting: a policy sample plus OU noise, clipped to the bounds.
    -> (action [act_dim], the noise's next state)."""
    k_act, k_noise = jax.random.split(key)
    ou = ou_step(state.ou, k_noise, config)
    action = trpo.act(state.trpo.policy, standardize(state, obs), k_act) + ou
    return jnp.clip(action, ACTION_LOW, ACTION_HIGH), ou


def act_deterministic(state: SLBOState, obs: jax.Array) -> jax.Array:
    """The evaluation's action: the policy's mean, clipped to the bounds. obs [..., obs_dim]."""
    return jnp.clip(trpo.mean_action(state.trpo.policy, standardize(state, obs)), ACTION_LOW, ACTION_HIGH)


class VirtualBatch(NamedTuple):
    """``rollout_steps`` x ``virtual_envs`` model transitions, [T, B, ...] (raw observations)."""

    obs: jax.Array  # [T, B, obs_dim]
    act: jax.Array  # [T, B, act_dim] the policy's unclipped samples (TRPO's actions)
    reward: jax.Array  # [T, B] predicted
    next_obs: jax.Array  # [T, B, obs_dim] predicted
    terminated: jax.Array  # [T, B] the env's termination function on next_obs
    timeout: jax.Array  # [T, B] the batch ends here without termination (bootstrap with V(s'))
    finite: jax.Array  # [] every prediction was finite before clipping


def model_step(model: dynamics.ModelState, obs: jax.Array, act: jax.Array):
    """The deterministic model SLBO rolls out: the elites' mean prediction, actions clipped to the
    bounds, the next state clipped to +-STATE_CLIP standard deviations of the model's inputs.
    obs [B, obs_dim], act [B, act_dim] -> (next_obs, reward [B], finite [B])."""
    next_obs, reward = dynamics.predict_mean(model, obs, jnp.clip(act, ACTION_LOW, ACTION_HIGH))
    ok = jnp.all(jnp.isfinite(next_obs), axis=-1) & jnp.isfinite(reward)
    obs_dim = obs.shape[-1]
    mean, std = model.normalizer.mean[:obs_dim], model.normalizer.std[:obs_dim]
    next_obs = jnp.clip(jnp.nan_to_num(next_obs), mean - STATE_CLIP * std, mean + STATE_CLIP * std)
    return next_obs, jnp.nan_to_num(reward), ok


def virtual_rollout(model: dynamics.ModelState, state: SLBOState, starts: jax.Array,
                    termination_fn: Callable, key: jax.Array, config: SLBOConfig) -> VirtualBatch:
    """``virtual_envs`` rollouts of the stochastic policy through ``model_step``, each starting from a
    state drawn from ``starts [S, obs_dim]``; a rollout that terminates restarts from a fresh draw in
    the same batch (SLBO's ``start='reset'``). The last step of the batch is a timeout for every
    rollout that did not terminate there."""
    B, T = config.virtual_envs, config.rollout_steps
    k_start, k_steps = jax.random.split(key)
    draw = lambda k: starts[jax.random.randint(k, (B,), 0, starts.shape[0])]  # noqa: E731

    def step(obs, k):
        k_act, k_reset = jax.random.split(k)
        act = trpo.act(state.trpo.policy, standardize(state, obs), k_act)
        next_obs, reward, ok = model_step(model, obs, act)
        term = termination_fn(next_obs)
        return jnp.where(term[:, None], draw(k_reset), next_obs), (obs, act, reward, next_obs, term, ok)

    _, (obs, act, reward, next_obs, term, ok) = jax.lax.scan(step, draw(k_start), jax.random.split(k_steps, T))
    timeout = jnp.zeros((T, B), bool).at[-1].set(~term[-1])
    return VirtualBatch(obs=obs, act=act, reward=reward, next_obs=next_obs, terminated=term, timeout=timeout,
                        finite=jnp.all(ok))


def virtual_return(batch: VirtualBatch) -> jax.Array:
    """The mean return of the batch's episodes (a rollout cut by the batch's end counts as one)."""
    ends = jnp.sum(batch.terminated | batch.timeout)
    return jnp.sum(batch.reward) / jnp.maximum(ends, 1)


def policy_update(model: dynamics.ModelState, state: SLBOState, starts: jax.Array, termination_fn: Callable,
                  entropy_coef, key: jax.Array, config: SLBOConfig, trpo_config: trpo.TRPOConfig):
    """One TRPO update (policy and value; GAE with V(s') at timeouts, ``trpo.update``) on a fresh
    virtual batch. -> (state, stats dict of scalars, finite)."""
    k_roll, k_update = jax.random.split(key)
    batch = virtual_rollout(model, state, starts, termination_fn, k_roll, config)
    samples = trpo.Rollout(obs=standardize(state, batch.obs), act=batch.act, reward=batch.reward,
                           next_obs=standardize(state, batch.next_obs), terminated=batch.terminated,
                           timeout=batch.timeout)
    new, stats = trpo.update(state.trpo, samples, entropy_coef, k_update, trpo_config)
    stats = dict(stats, virtual_return=virtual_return(batch))
    return state.replace(trpo=new), stats, batch.finite


def entropy_coefficient(epoch_index, config: SLBOConfig, trpo_config: trpo.TRPOConfig) -> jax.Array:
    """The entropy bonus in stage ``epoch_index``: ``trpo.entropy_coef`` before ``entropy_stop_stage``, then 0."""
    return jnp.where(jnp.asarray(epoch_index) < config.entropy_stop_stage, trpo_config.entropy_coef, 0.0)


def rollout_passes(config: SLBOConfig) -> int:
    """Model steps of virtual rollouts per stage (each one a pass of every elite on ``virtual_envs`` rows)."""
    return config.iterations * config.policy_updates * config.virtual_envs * config.rollout_steps


def flops_per_stage(config: SLBOConfig, trpo_config: trpo.TRPOConfig, model: dynamics.DynamicsConfig,
                    obs_dim: int, act_dim: int) -> dict:
    """Matmul FLOPs of one stage's learning (real steps and evaluation apart), by part:
    ``model``: the Adam steps, each member on ``model.batch_size`` windows of H steps (step 0 is
    the one-step NLL's pass), a backward pass at twice a forward's; ``rollouts``: every virtual step, the
    elites' mean prediction and a policy sample; ``trpo``: per update about 3 + 3 x cg_iters +
    line_search_steps policy passes over the batch (gradient, Fisher-vector products, line search)
    and the value fit's value_epochs passes, forward and backward."""
    model_pass = dynamics.member_flops(model, obs_dim, act_dim)
    policy_pass = nets.mlp_flops((obs_dim, *trpo_config.policy_hidden, act_dim))
    value_pass = nets.mlp_flops((obs_dim, *trpo_config.value_hidden, 1))
    steps = model.multistep_h if model.multistep else 1  # step 0 is the one-step NLL pass
    updates = config.iterations * config.policy_updates
    batch = config.virtual_envs * config.rollout_steps
    policy_passes = 3 + 3 * trpo_config.cg_iters + trpo_config.line_search_steps
    return dict(
        model=config.iterations * config.model_steps * model.ensemble_size * model.batch_size * steps * 3 * model_pass,
        rollouts=rollout_passes(config) * (model.num_elites * model_pass + policy_pass),
        trpo=updates * batch * (policy_passes * policy_pass + 3 * trpo_config.value_epochs * value_pass),
    )
