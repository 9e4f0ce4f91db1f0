"""Soft Actor-Critic with a learned temperature (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms
and Applications", arXiv:1812.05905; the equation numbers below are that paper's), as MBPO and AMPO
use it (the softlearning code that MBPO's reference implementation builds on).

- actor: MLP ``s -> (mean, log_std)`` (2 x 256 ReLU), log_std hard-clipped into [-20, 2], action
  ``a = tanh(u)``, ``u ~ N(mean, std^2)``; the deterministic action is ``tanh(mean)``;
- twin critics: two MLPs ``(s, a) -> Q`` (2 x 256 ReLU) held as ONE param tree whose leaves carry a
  leading axis of size 2 (``w: [2, in, out]``), both evaluated by one batched matmul per layer;
- target critics: a Polyak average of the critics, ``tau = 5e-3`` after every update;
- temperature ``alpha = exp(log_alpha)``, learned so that the policy entropy tracks ``target_entropy``.

One ``update`` does, as the reference does in one ``session.run`` of its training ops (no control
dependencies between them, so all three gradients see the same pre-update parameters):
  1. critic step on ``critic_loss`` with the target ``critic_target`` (a' from the current actor,
     the current alpha, the target critics);
  2. actor step on ``actor_loss`` with the *pre-update* critics and alpha;
  3. temperature step on ``alpha_loss`` with the log pi of the actor step's own action sample;
  4. Polyak update of the target critics toward the *new* critics (the reference's
     ``_update_target`` runs after the training ops, every ``target_update_interval = 1`` update).

Components follow the optax style: pure functions of pytrees; ``update`` is jittable with the config
static (``jax.jit(update, static_argnames="config")``) and vmappable over seeds
(``jax.vmap(functools.partial(update, config=config))(states, batches, keys)``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from ampo_jax import nets
from ampo_jax.buffers import Transition

# Rows per block when the policy acts on many states at once (a model rollout's F = 100,000): small
# enough that a block's 256-wide activations stay in a core's cache (``nets.map_blocks``).
ACT_BLOCK = 2048

# ----------------------------------------------------------------------------------------------
# Config, data, state
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Every number of SAC (docs/design.md, "SAC"). Frozen and hashable: a static jit argument."""

    hidden_sizes: tuple[int, ...] = (256, 256)  # ReLU after each; actor and each critic
    actor_lr: float = 3e-4  # Adam
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 5e-3  # Polyak: target <- (1 - tau) target + tau critic, every update
    # alpha = exp(log_alpha) starts at 1: softlearning (MBPO's SAC) creates log_alpha with
    # initializer 0.0.
    init_alpha: float = 1.0
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    target_entropy: float = -1.0  # the caller sets it per env (MBPO's table; softlearning's 'auto' = -act_dim)
    batch_size: int = 256  # used by the caller's sampler; ``update`` takes whatever batch it is given

    def __post_init__(self):
        if not self.init_alpha > 0:
            raise ValueError("init_alpha must be > 0 (it is stored as log_alpha)")
        if not self.log_std_min < self.log_std_max:
            raise ValueError("need log_std_min < log_std_max")


class SACState(struct.PyTreeNode):
    """actor: tuple of {"w": [in, out], "b": [out]} per layer (the last outputs [mean, log_std]).
    critic, target_critic: tuple of {"w": [2, in, out], "b": [2, out]} per layer (twin critics on a
    leading axis of size 2). log_alpha: []. Three Adam states. step: int32 [] (updates done)."""

    actor: tuple
    critic: tuple
    target_critic: tuple
    log_alpha: jax.Array
    actor_opt_state: Any
    critic_opt_state: Any
    alpha_opt_state: Any
    step: jax.Array


def init(key: jax.Array, obs_dim: int, act_dim: int, config: SACConfig) -> SACState:
    """Fresh SAC state. Weights Glorot-uniform, biases 0; the two critics are drawn independently;
    target critics = a copy of the critics; log_alpha = log(init_alpha)."""
    k_actor, k_critic = jax.random.split(key)
    hidden = tuple(config.hidden_sizes)
    actor = nets.mlp_init(k_actor, (obs_dim,) + hidden + (2 * act_dim,), nets.glorot_uniform)
    critic = nets.mlp_init(k_critic, (obs_dim + act_dim,) + hidden + (1,), nets.glorot_uniform, lead=(2,))
    # dtype explicit: a weakly typed leaf would make the first jitted update compile twice.
    log_alpha = jnp.asarray(math.log(config.init_alpha), jnp.float32)
    actor_opt, critic_opt, alpha_opt = _optimizers(config)
    return SACState(
        actor=actor, critic=critic, target_critic=jax.tree.map(jnp.array, critic), log_alpha=log_alpha,
        actor_opt_state=actor_opt.init(actor), critic_opt_state=critic_opt.init(critic),
        alpha_opt_state=alpha_opt.init(log_alpha), step=jnp.zeros((), jnp.int32),
    )


def _optimizers(config: SACConfig):
    return optax.adam(config.actor_lr), optax.adam(config.critic_lr), optax.adam(config.alpha_lr)


# ----------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------


def actor_forward(actor_params, obs: jax.Array, config: SACConfig):
    """obs [..., obs_dim] -> (mean, log_std), each [..., act_dim], log_std clipped into
    [log_std_min, log_std_max] (a hard clip, as softlearning's GaussianPolicy)."""
    out = nets.mlp_apply(actor_params, obs, jax.nn.relu)
    mean, log_std = jnp.split(out, 2, axis=-1)
    return mean, jnp.clip(log_std, config.log_std_min, config.log_std_max)


def critic_apply(critic_params, obs: jax.Array, act: jax.Array) -> jax.Array:
    """Both critics: obs [B, obs_dim], act [B, act_dim] -> Q [2, B] (one batched matmul per layer)."""
    return nets.mlp_apply(critic_params, jnp.concatenate([obs, act], axis=-1), jax.nn.relu)[..., 0]


def tanh_gaussian_log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """log pi(a) of a = tanh(u), u ~ N(mean, exp(log_std)^2), summed over the last axis: [...].

    Change of variables (SAC appendix C, eq. 21): log pi(a) = log N(u) - sum log(1 - tanh(u)^2), with
    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)) (stable for large |u|; tfp's Tanh bijector).
    """
    # log N(u; mu, sigma) = -0.5 ((u - mu) / sigma)^2 - log sigma - 0.5 log(2 pi)
    z = (u - mean) * jnp.exp(-log_std)
    gauss = -0.5 * jnp.square(z) - log_std - 0.5 * math.log(2.0 * math.pi)
    # log |da/du| = log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))
    log_det = 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.sum(gauss - log_det, axis=-1)


def sample_action(actor_params, obs: jax.Array, key: jax.Array, config: SACConfig):
    """Reparametrized sample: u = mean + std * eps, eps = jax.random.normal(key, mean.shape),
    a = tanh(u). obs [..., obs_dim] -> (a [..., act_dim], log pi(a|s) [...])."""
    mean, log_std = actor_forward(actor_params, obs, config)
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return jnp.tanh(u), tanh_gaussian_log_prob(u, mean, log_std)


def act(state_or_actor_params, obs: jax.Array, key: jax.Array | None = None, *, deterministic: bool = False,
        config: SACConfig) -> jax.Array:
    """The policy: obs [..., obs_dim] -> action [..., act_dim] in [-1, 1].

    deterministic: tanh(mean) (evaluation; key may be None), else a sample of the tanh-Gaussian.
    ``deterministic`` may be a Python bool or a traced bool (then both are computed and selected).
    Accepts a ``SACState`` or its ``actor`` params; ``config`` supplies only the log-std clip.
    """
    params = state_or_actor_params.actor if isinstance(state_or_actor_params, SACState) else state_or_actor_params
    if isinstance(deterministic, bool) and deterministic:
        return jnp.tanh(actor_forward(params, obs, config)[0])
    noise = jax.random.normal(key, obs.shape[:-1] + (params[-1]["w"].shape[-1] // 2,), obs.dtype)

    def policy(obs, noise):
        mean, log_std = actor_forward(params, obs, config)
        sample = jnp.tanh(mean + jnp.exp(log_std) * noise)
        return sample if isinstance(deterministic, bool) else jnp.where(deterministic, jnp.tanh(mean), sample)

    if obs.ndim == 2:  # a rollout's 100,000 states: in cache-sized blocks (same numbers)
        return nets.map_blocks(policy, (obs, noise), ACT_BLOCK)
    return policy(obs, noise)


# ----------------------------------------------------------------------------------------------
# The paper's losses
# ----------------------------------------------------------------------------------------------


def critic_target(actor_params, target_critic_params, log_alpha: jax.Array, reward: jax.Array,
                  next_obs: jax.Array, terminated: jax.Array, key: jax.Array,
                  config: SACConfig) -> jax.Array:
    """Soft TD target (SAC eqs. 2-3 with the twin-critic minimum), gradient-stopped: y [B].

    reward [B], next_obs [B, obs_dim], terminated [B] (1 = MDP ended; truncation is 0). a' is drawn
    by ``sample_action(actor_params, next_obs, key)``.
    """
    next_act, next_log_pi = sample_action(actor_params, next_obs, key, config)
    next_q = jnp.min(critic_apply(target_critic_params, next_obs, next_act), axis=0)  # [B]
    alpha = jnp.exp(log_alpha)
    # y = r + gamma (1 - terminated) (min_j Q'_j(s', a') - alpha log pi(a'|s')),  a' ~ pi(.|s')
    y = reward + config.gamma * (1.0 - terminated.astype(reward.dtype)) * (next_q - alpha * next_log_pi)
    return jax.lax.stop_gradient(y)


def critic_loss(critic_params, obs: jax.Array, act: jax.Array, target: jax.Array):
    """Soft Bellman residual (SAC eq. 5), summed over the twin critics: (loss [], q [2, B]).

    Each critic's term is 0.5 * mean_B (Q_j - y)^2, softlearning's
    ``tf.losses.mean_squared_error(labels=y, predictions=Q_j, weights=0.5)``; the reference trains
    each critic with its own Adam on its own term, which is the same as one Adam on the sum here
    (the critics' params are disjoint and Adam is elementwise).
    """
    q = critic_apply(critic_params, obs, act)
    # J_Q = sum_j 0.5 * mean (Q_j(s, a) - y)^2
    return jnp.sum(0.5 * jnp.mean(jnp.square(q - target[None, :]), axis=-1)), q


def actor_loss(actor_params, critic_params, log_alpha: jax.Array, obs: jax.Array, key: jax.Array,
               config: SACConfig):
    """Policy loss (SAC eq. 9, the reparametrized eq. 7), gradient only into the actor: (loss [], log_pi [B]).

    The critics and alpha enter gradient-stopped; ``log_pi`` is returned for ``alpha_loss``.
    """
    a, log_pi = sample_action(actor_params, obs, key, config)
    q = jnp.min(critic_apply(jax.lax.stop_gradient(critic_params), obs, a), axis=0)
    alpha = jnp.exp(jax.lax.stop_gradient(log_alpha))
    # J_pi = mean (alpha log pi(a|s) - min_j Q_j(s, a)),  a = tanh(mean + std eps)
    return jnp.mean(alpha * log_pi - q), log_pi


def alpha_loss(log_alpha: jax.Array, log_pi: jax.Array, target_entropy: float) -> jax.Array:
    """Temperature loss (SAC eq. 18) in softlearning's log_alpha parametrization: [].

    d/d log_alpha = entropy - target_entropy (entropy = -mean log pi): alpha falls while the
    entropy is above the target and rises while below.
    """
    # J_alpha = mean -log_alpha (log pi(a|s) + target_entropy),  log pi stopped
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_pi + target_entropy))


def polyak_update(target, online, tau: float):
    """target <- (1 - tau) * target + tau * online, leaf by leaf."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


# ----------------------------------------------------------------------------------------------
# One update
# ----------------------------------------------------------------------------------------------


def update(state: SACState, batch: Transition, key: jax.Array, config: SACConfig):
    """One SAC update (order in the module docstring): critic, actor and temperature steps, all three
    gradients from the pre-update parameters, then the Polyak step toward the new critics.

    batch: a ``Transition`` with B rows (obs [B, obs_dim], act [B, act_dim], reward [B], next_obs
    [B, obs_dim], terminated [B]: 1 only where the MDP ended; a truncation is 0, so the target
    bootstraps through it). Returns (state, metrics) with scalar metrics: q_loss (the summed
    ``critic_loss``, the minimized objective; the reference's logged ``Q_loss`` is the mean over the
    two critics, i.e. q_loss / 2), actor_loss, alpha_loss, alpha (after the update), entropy (-mean
    log pi of the actor step's sample), q_mean (mean of both critics' Q on the batch, before the update).
    """
    k_target, k_actor = jax.random.split(key)
    actor_opt, critic_opt, alpha_opt = _optimizers(config)
    reward = batch.reward.astype(jnp.float32)

    # 1. critic: y from the current actor, alpha and target critics.
    y = critic_target(state.actor, state.target_critic, state.log_alpha, reward, batch.next_obs,
                      batch.terminated, k_target, config)
    critic, critic_opt_state, q_loss, q = nets.gradient_step(
        critic_opt, critic_loss, state.critic, state.critic_opt_state, batch.obs, batch.act, y)
    # 2. actor: against the pre-update critics and alpha.
    actor, actor_opt_state, pi_loss, log_pi = nets.gradient_step(
        actor_opt, actor_loss, state.actor, state.actor_opt_state, state.critic, state.log_alpha, batch.obs,
        k_actor, config)
    # 3. temperature: the actor step's log pi, stopped.
    log_alpha, alpha_opt_state, a_loss, _ = nets.gradient_step(
        alpha_opt, lambda la: (alpha_loss(la, log_pi, config.target_entropy), None), state.log_alpha,
        state.alpha_opt_state)
    # 4. Polyak toward the new critics.
    target_critic = polyak_update(state.target_critic, critic, config.tau)

    new_state = SACState(
        actor=actor, critic=critic, target_critic=target_critic, log_alpha=log_alpha,
        actor_opt_state=actor_opt_state, critic_opt_state=critic_opt_state,
        alpha_opt_state=alpha_opt_state, step=state.step + 1,
    )
    metrics = dict(q_loss=q_loss, actor_loss=pi_loss, alpha_loss=a_loss, alpha=jnp.exp(log_alpha),
                   entropy=-jnp.mean(log_pi), q_mean=jnp.mean(q))
    return new_state, metrics


class Agent(NamedTuple):
    """SAC with its config bound (``make_agent``): the functions the loop composes.

    init(key) -> SACState; act(state, obs [..., obs_dim], key) -> a sample of the policy;
    act_deterministic(state, obs) -> tanh(mean); update(state, batch, key) -> (state, metrics)."""

    init: Callable
    act: Callable
    act_deterministic: Callable
    update: Callable


def make_agent(config: SACConfig, obs_dim: int, act_dim: int) -> Agent:
    """SAC's component for an env with these dimensions, ``config`` bound once."""
    return Agent(
        init=lambda key: init(key, obs_dim, act_dim, config),
        act=lambda state, obs, key: act(state, obs, key, config=config),
        act_deterministic=lambda state, obs: act(state, obs, deterministic=True, config=config),
        update=lambda state, batch, key: update(state, batch, key, config),
    )


def flops_per_update(obs_dim: int, act_dim: int, config: SACConfig, batch_size: int | None = None) -> int:
    """Analytic matmul FLOPs (2 per multiply-add) of one ``update`` on a batch of ``batch_size``
    (default ``config.batch_size``); elementwise work not counted. Hopper at the paper sizes: 0.564
    GFLOP (XLA's cost analysis of the compiled update: 0.572 GFLOP).

    With F(net) = one forward of one net on the batch: target = actor + 2 critics forward;
    critic step = 2 critics forward + backward (weight grads of every layer, input grads of all but
    the first); actor step = actor forward, 2 critics forward and input-grad backward, actor backward
    (weight grads of every layer, input grads of all but the first).
    """
    hidden = tuple(config.hidden_sizes)
    batch_size = config.batch_size if batch_size is None else batch_size

    def layers(sizes):
        return [2 * batch_size * a * b for a, b in zip(sizes[:-1], sizes[1:])]

    actor = layers((obs_dim,) + hidden + (2 * act_dim,))
    critic = layers((obs_dim + act_dim,) + hidden + (1,))
    fa, fc = sum(actor), sum(critic)
    target = fa + 2 * fc
    critic_step = 2 * fc + 2 * (fc + (fc - critic[0]))
    actor_step = fa + 2 * fc + 2 * fc + fa + (fa - actor[0])
    return int(target + critic_step + actor_step)
