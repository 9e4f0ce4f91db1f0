"""MBPO's model phase: train the ensemble on all real data, roll the policy out in it, serve the pool.

``make_model_phase(model_config, mbpo, epoch_length, env, agent)`` binds the settings once and returns a ``ModelPhase`` of pure
functions over the model state and the two buffers (the real one, and the model buffer that holds
the rollouts):

- ``train``: ``model_training.train`` on the real buffer's first ``rows`` transitions (early stopping, warm
  start), with the epoch's scalar statistics and a finiteness flag;
- ``rollout``: k-step branched rollouts of the stochastic policy from F real start states into the
  model buffer (``rollout_start`` and ``rollout_step`` are its carry and loop body, a
  ``RolloutCarry``); terminated and non-finite samples are dropped;
- ``sample_pool``: a minibatch from the newest ``window`` rollout samples (``algorithms.model_window``),
  real data where the pool is empty;
- ``input_samplers``: per-member minibatches of standardized model inputs from the real buffer and
  from the pool, for the adaptation phase;
- ``compounding_error``: AMPO's h-step compounding error on the last epoch's real data;

and ``epoch_metrics``, the phase's per-epoch metrics from its chunks' statistics.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from ampo_jax import buffers, dynamics, model_training
from ampo_jax.buffers import BufferState, Transition
from ampo_jax.config import MBPOConfig
from ampo_jax.envs import MjxEnv
from ampo_jax.sac import Agent


class RolloutCarry(NamedTuple):
    """A rollout in progress: obs [F, obs_dim] of every sample, alive [F] (not yet terminated, every
    prediction finite), the model buffer, the key, and int32 counts of the transitions stored, of
    those that terminated and of the samples dropped for a non-finite prediction."""

    obs: jax.Array
    alive: jax.Array
    buffer: BufferState
    key: jax.Array
    stored: jax.Array
    terminal: jax.Array
    bad: jax.Array


class ModelPhase(NamedTuple):
    """The model phase's functions with config, env and agent bound (``make_model_phase``):
    train(model, real, rows, key); rollout(model, agent_state, real, model_buffer, k, key);
    rollout_start(real, model_buffer, key); rollout_step(model, agent_state, carry);
    sample_pool(real, model_buffer, window, k_model, k_fill, n);
    input_samplers(model, real, model_buffer, window, batch); compounding_error(model, real)."""

    train: Callable
    rollout: Callable
    rollout_start: Callable
    rollout_step: Callable
    sample_pool: Callable
    input_samplers: Callable
    compounding_error: Callable


def finite(tree) -> jax.Array:
    """True where every leaf of ``tree`` is finite everywhere (the NaN guard's test)."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def one_seed_at_a_time() -> bool:
    """Whether a vmapped model training runs its seeds one after another (on CPU) rather than as
    one batched loop (on an accelerator). A batched early-stopping loop runs every seed until the
    slowest one stops, selecting the whole carry of each at every pass: on CPU, where one seed's
    minibatch steps already keep the cores busy, that waste is all cost (docs/design.md, "Rules
    that keep it one program"); a GPU has the width to spare."""
    return jax.default_backend() == "cpu"


def _fit(model_config, model: dynamics.ModelState, data, rows, key):
    """``model_training.train``, one seed at a time under vmap where ``one_seed_at_a_time``. A study's
    traced fields of ``model_config`` (a vmapped learning rate) go in as arguments: a function that
    runs sequentially under vmap cannot close over batched values."""
    if not one_seed_at_a_time():
        return model_training.train(model, data, rows, key, model_config)
    traced = {f.name: getattr(model_config, f.name) for f in dataclasses.fields(model_config)
              if isinstance(getattr(model_config, f.name), jax.Array)}

    def fit(values, model, data, rows, key):
        return model_training.train(model, data, rows, key, dataclasses.replace(model_config, **values))

    return jax.custom_batching.sequential_vmap(fit)(traced, model, data, rows, key)


def train(model_config: dynamics.DynamicsConfig, model: dynamics.ModelState, real: BufferState, rows, key):
    """Model training on the real buffer's first ``rows`` transitions until early stopping (warm
    start). -> (model, stats {train_loss (elites' mean NLL), val_loss and train_mse (their holdout and
    training MSE), passes}, ok)."""
    model, m = _fit(model_config, model, real.data, rows, key)
    stats = dict(train_loss=jnp.mean(m["train_nll"][m["elites"]]), val_loss=m["elite_holdout_mse"],
                 train_mse=m["elite_train_mse"], passes=m["passes"].astype(jnp.float32))
    return model, stats, finite((stats["train_loss"], stats["val_loss"], model.params))


def rollout_start(mbpo: MBPOConfig, real: BufferState, model_buffer: BufferState, key) -> RolloutCarry:
    """F start states drawn uniformly from the real buffer, all alive, zero counts."""
    F = mbpo.rollout_batch_size
    k_start, key = jax.random.split(key)
    start = jax.random.randint(k_start, (F,), 0, jnp.maximum(real.size, 1))
    zero = jnp.zeros((), jnp.int32)
    return RolloutCarry(real.data.obs[start], jnp.ones((F,), bool), model_buffer, key, zero, zero, zero)


def rollout_step(env: MjxEnv, agent: Agent, model: dynamics.ModelState, agent_state, c: RolloutCarry) -> RolloutCarry:
    """One model step of all F samples: the stochastic policy acts, each sample goes through one
    random elite, live samples are stored, terminated ones dropped."""
    key, k_act, k_model = jax.random.split(c.key, 3)
    act = agent.act(agent_state, c.obs, k_act)
    next_obs, reward = dynamics.step(model, c.obs, act, k_model)
    ok = jnp.all(jnp.isfinite(next_obs), axis=-1) & jnp.isfinite(reward)
    term = env.termination_fn(next_obs)
    keep = c.alive & ok
    buffer = buffers.add_masked(
        c.buffer, Transition(obs=c.obs, act=act, reward=reward, next_obs=next_obs,
                             terminated=term.astype(jnp.float32)), keep)
    alive = keep & ~term
    return RolloutCarry(
        obs=jnp.where(alive[:, None], next_obs, c.obs), alive=alive, buffer=buffer, key=key,
        stored=c.stored + jnp.sum(keep), terminal=c.terminal + jnp.sum(keep & term),
        bad=c.bad + jnp.sum(c.alive & ~ok))


def rollout(mbpo: MBPOConfig, env: MjxEnv, agent: Agent, model, agent_state, real: BufferState,
            model_buffer: BufferState, k, key):
    """k-step branched rollouts of the stochastic policy in the model from F real start states.

    Each step stores the transitions of the samples still alive, with ``terminated`` from the
    env's termination function on the predicted next state (MBPO stores a terminal transition,
    so that the critic learns that the episode ends there), and then drops the terminated
    samples: a sample that has terminated never enters the buffer again. A sample whose
    prediction is not finite is dropped too, and counted (the NaN guard's ``rollout`` phase).
    -> (model buffer, stats {stored, terminal}, ok).
    """
    c = jax.lax.fori_loop(0, k, lambda i, c: rollout_step(env, agent, model, agent_state, c),
                          rollout_start(mbpo, real, model_buffer, key))
    stats = dict(stored=c.stored.astype(jnp.float32), terminal=c.terminal.astype(jnp.float32))
    return c.buffer, stats, c.bad == 0


def sample_pool(real: BufferState, model_buffer: BufferState, window, k_model, k_fill, n: int):
    """n transitions from the model pool (the newest ``window`` rollout samples); an empty pool
    (every rollout ended at once) is replaced by real data rather than sampled as zeros."""
    return _real_if_empty(model_buffer, window, buffers.sample_recent(model_buffer, k_model, n, window),
                          buffers.sample(real, k_fill, n))


def _real_if_empty(model_buffer: BufferState, window, simulated, fill):
    """``simulated`` (drawn from the model pool), or ``fill`` (real data) where the pool is empty."""
    empty = buffers.recent_size(model_buffer, window) == 0
    return jax.tree.map(lambda f, s: jnp.where(empty, f, s), fill, simulated)


def input_samplers(model_config: dynamics.DynamicsConfig, model, real: BufferState, model_buffer: BufferState,
                   window, batch: int):
    """(sample_real, sample_sim): ``key -> [E, batch, in]`` standardized model inputs per member,
    from the real buffer and from the model pool (the newest ``window`` rollout samples; real data
    while it is empty, as ``sample_pool``) respectively. Each member's minibatch is drawn without
    replacement (``buffers.sample_distinct``), as in the reference code."""
    E = model_config.ensemble_size

    def inputs(b):
        x = dynamics.normalize(model.normalizer, dynamics.model_inputs(b.obs, b.act))
        return x.reshape(E, batch, -1)

    def sample_real(k):
        return inputs(buffers.sample_distinct(real, k, E, batch))

    def sample_sim(k):
        k_model, k_fill = jax.random.split(k)
        return inputs(_real_if_empty(model_buffer, window,
                                     buffers.sample_recent_distinct(model_buffer, k_model, E, batch, window),
                                     buffers.sample_distinct(real, k_fill, E, batch)))

    return sample_real, sample_sim


def compounding_error(mbpo: MBPOConfig, epoch_length: int, model, real: BufferState):
    """AMPO's h-step compounding error (``dynamics.compounding_error``) on the last epoch's real
    data: the mean over ``compounding_windows`` evenly spaced h-step windows that lie within one
    episode (NaN if none does)."""
    h, W, buf = mbpo.compounding_horizon, mbpo.compounding_windows, real
    span = jnp.minimum(buf.size, epoch_length)
    first = buf.ptr - span  # the oldest transition of the span, as an unwrapped index
    offsets = (jnp.arange(W) * jnp.maximum(span - h, 0)) // max(W - 1, 1)
    idx = (first + offsets[:, None] + jnp.arange(h)) % buf.capacity  # [W, h]
    d = buf.data
    obs_traj = jnp.concatenate([d.obs[idx[:, :1]], d.next_obs[idx]], axis=1)  # [W, h + 1]
    chained = jnp.all(d.obs[idx[:, 1:]] == d.next_obs[idx[:, :-1]], axis=(1, 2))
    valid = chained & (jnp.sum(d.terminated[idx[:, :-1]], axis=1) == 0) & (span >= h)
    err = dynamics.compounding_error(model, obs_traj, d.act[idx], h)  # [W]
    count = jnp.sum(valid)
    return jnp.where(count > 0, jnp.sum(jnp.where(valid, err, 0.0)) / jnp.maximum(count, 1), jnp.nan)


def epoch_metrics(chunk_stats: dict, k, model_buffer: BufferState, window, rollouts: bool) -> dict:
    """The model phase's per-epoch metrics (``rundir.MODEL_METRICS`` but the compounding error): the last
    training's losses, the mean passes, and with rollouts k, the pool's size, the share of stored
    samples that ended."""
    metrics = dict(
        model_train_loss=chunk_stats["train_loss"][-1],
        model_val_loss=chunk_stats["val_loss"][-1],
        model_train_mse=chunk_stats["train_mse"][-1],
        model_passes=jnp.mean(chunk_stats["passes"]),
    )
    if rollouts:
        stored = jnp.sum(chunk_stats["rollout_stored"])
        metrics.update(
            rollout_length=k.astype(jnp.float32),
            model_buffer_size=buffers.recent_size(model_buffer, window).astype(jnp.float32),
            rollout_terminal_frac=jnp.sum(chunk_stats["rollout_terminal"]) / jnp.maximum(stored, 1.0))
    return metrics


def make_model_phase(model_config: dynamics.DynamicsConfig, mbpo: MBPOConfig, epoch_length: int, env: MjxEnv,
                     agent: Agent) -> ModelPhase:
    """The model phase with the model's and MBPO's settings, the epoch's length (the compounding
    error's span), the env (its termination function) and the agent (its stochastic policy; None
    without rollouts) bound; the functions' remaining arguments are those after these."""
    bind = functools.partial
    return ModelPhase(
        train=bind(train, model_config), rollout=bind(rollout, mbpo, env, agent),
        rollout_start=bind(rollout_start, mbpo), rollout_step=bind(rollout_step, env, agent),
        sample_pool=sample_pool, input_samplers=bind(input_samplers, model_config),
        compounding_error=bind(compounding_error, mbpo, epoch_length))
