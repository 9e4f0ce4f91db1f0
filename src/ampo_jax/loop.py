"""The compiled training loop (DESIGN.md section 4), shaped after PureJaxRL's ``make_train``.

``make_train(config, env)`` returns pure functions of one seed's ``TrainState``:

- ``init(key) -> TrainState``: env, agent, replay buffer, RNG;
- ``explore(ts) -> ts``: ``loop.init_steps`` uniform random actions, stored (one ``lax.scan``);
- ``epoch(ts, epoch_index) -> (ts, metrics)``: ``loop.epoch_length`` real steps, each followed by
  G3 = ``loop.updates_per_step`` SAC updates on replay minibatches, then ``loop.eval_episodes``
  deterministic evaluation episodes on vmapped eval envs. ``epoch_index`` is an unbatched argument
  (``in_axes=None`` under the seed vmap), so schedules derived from it stay shared by all seeds.

The host vmaps these over seeds and jits them once per run (``Trainer``). Metrics leave the program
as per-epoch scalars per seed (means over the epoch's updates, last values), never per-update stacks.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from ampo_jax import buffers, sac
from ampo_jax.buffers import Transition
from ampo_jax.config import Config
from ampo_jax.envs import EnvState, MjxEnv


class TrainState(struct.PyTreeNode):
    """Everything one seed's training carries between epochs (a pytree; vmapped over seeds)."""

    env_state: EnvState
    agent: sac.SACState
    buffer: buffers.BufferState
    key: jax.Array
    episode_return: jax.Array  # [] running return of the current training episode
    env_steps: jax.Array  # [] int32 real env steps so far, initial exploration included


def replay_capacity(config: Config) -> int:
    """The real buffer never needs more slots than the run takes env steps."""
    total = config.loop.init_steps + config.epochs * config.loop.epoch_length
    return max(1, min(config.loop.replay_capacity, total))


SAC_METRICS = ("q_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean")


def make_train(config: Config, env: MjxEnv):
    lc, sc = config.loop, config.sac
    obs_dim, act_dim = env.spec.obs_dim, env.spec.act_dim
    capacity = replay_capacity(config)
    update = functools.partial(sac.update, config=sc)

    def init(key: jax.Array) -> TrainState:
        key, env_key, agent_key = jax.random.split(key, 3)
        example = Transition(
            obs=jnp.zeros(obs_dim), act=jnp.zeros(act_dim), reward=jnp.zeros(()),
            next_obs=jnp.zeros(obs_dim), terminated=jnp.zeros(()))
        return TrainState(
            env_state=env.reset(env_key),
            agent=sac.init(agent_key, obs_dim, act_dim, sc),
            buffer=buffers.init(capacity, example),
            key=key,
            episode_return=jnp.zeros(()),
            env_steps=jnp.zeros((), jnp.int32),
        )

    def env_step(ts: TrainState, action: jax.Array):
        """Step the real env, store the transition (true next obs, terminal flag only)."""
        es = env.step(ts.env_state, action)
        transition = Transition(
            obs=ts.env_state.obs, act=action, reward=es.reward, next_obs=es.next_obs,
            terminated=es.terminated.astype(jnp.float32))
        done = jnp.logical_or(es.terminated, es.truncated)
        ret = ts.episode_return + es.reward
        ts = ts.replace(
            env_state=es, buffer=buffers.add_one(ts.buffer, transition),
            episode_return=jnp.where(done, 0.0, ret), env_steps=ts.env_steps + 1)
        return ts, done, ret

    def explore(ts: TrainState) -> TrainState:
        def body(ts, _):
            key, k = jax.random.split(ts.key)
            action = jax.random.uniform(k, (act_dim,), minval=-1.0, maxval=1.0)
            ts, _, _ = env_step(ts.replace(key=key), action)
            return ts, None

        return jax.lax.scan(body, ts, None, lc.init_steps)[0] if lc.init_steps else ts

    def sac_updates(agent, buffer, key):
        """G3 updates on uniform replay minibatches; returns the mean of each metric over them."""

        def body(agent, k):
            k_sample, k_update = jax.random.split(k)
            b = buffers.sample(buffer, k_sample, sc.batch_size)
            batch = sac.Batch(obs=b.obs, act=b.act, reward=b.reward, next_obs=b.next_obs,
                              terminated=b.terminated)
            agent, m = update(agent, batch, k_update)
            return agent, jnp.stack([m[name] for name in SAC_METRICS])

        agent, m = jax.lax.scan(body, agent, jax.random.split(key, lc.updates_per_step))
        return agent, m.mean(axis=0)

    def evaluate(agent, key):
        """``eval_episodes`` deterministic episodes in parallel, each until it ends or is cut."""
        states = jax.vmap(env.reset)(jax.random.split(key, lc.eval_episodes))
        alive = jnp.ones((lc.eval_episodes,), bool)
        returns = jnp.zeros((lc.eval_episodes,))

        def cond(carry):
            t, _, _, alive = carry
            return jnp.logical_and(t < lc.eval_max_steps, jnp.any(alive))

        def body(carry):
            t, states, returns, alive = carry
            action = sac.act(agent, states.obs, deterministic=True, config=sc)
            states = jax.vmap(env.step)(states, action)
            returns = returns + jnp.where(alive, states.reward, 0.0)
            alive = alive & ~(states.terminated | states.truncated)
            return t + 1, states, returns, alive

        _, _, returns, _ = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), states, returns, alive))
        return returns

    def epoch(ts: TrainState, epoch_index: jax.Array):
        del epoch_index  # model-free SAC has no schedules; MBPO/AMPO derive theirs from it

        def real_step(carry, _):
            ts, sums = carry
            key, k_act, k_update = jax.random.split(ts.key, 3)
            action = sac.act(ts.agent, ts.env_state.obs, k_act, config=sc)
            ts, done, ret = env_step(ts.replace(key=key), action)
            agent, m = sac_updates(ts.agent, ts.buffer, k_update)
            sums = dict(
                sac=sums["sac"] + m,
                episodes=sums["episodes"] + done,
                train_return=sums["train_return"] + jnp.where(done, ret, 0.0),
            )
            return (ts.replace(agent=agent), sums), None

        zero = jnp.zeros(())
        sums = dict(sac=jnp.zeros(len(SAC_METRICS)), episodes=zero, train_return=zero)
        (ts, sums), _ = jax.lax.scan(real_step, (ts, sums), None, lc.epoch_length)
        key, eval_key = jax.random.split(ts.key)
        returns = evaluate(ts.agent, eval_key)
        sac_means = sums["sac"] / lc.epoch_length
        metrics = dict(
            eval_return=returns.mean(),
            eval_return_std=returns.std(),
            train_return=jnp.where(sums["episodes"] > 0, sums["train_return"] / sums["episodes"], jnp.nan),
            train_episodes=sums["episodes"],
            env_steps_total=ts.env_steps,
            **{f"sac_{name}": sac_means[i] for i, name in enumerate(SAC_METRICS)},
        )
        return ts.replace(key=key), metrics

    return init, explore, epoch


def seed_keys(base_seed: int, num_seeds: int) -> jax.Array:
    """Seed i of a run uses PRNGKey(base_seed + i): a 2-seed run's seed 1 is a 1-seed run of seed + 1."""
    return jnp.stack([jax.random.PRNGKey(base_seed + i) for i in range(num_seeds)])


class Trainer:
    """The host side: the vmapped-over-seeds, jitted-once functions of one run."""

    def __init__(self, config: Config, env: MjxEnv):
        self.config = config
        init, explore, epoch = make_train(config, env)
        self.init = jax.jit(jax.vmap(init))
        self.explore = jax.jit(jax.vmap(explore), donate_argnums=0)
        self.epoch = jax.jit(jax.vmap(epoch, in_axes=(0, None)), donate_argnums=0)

    def start(self) -> Any:
        ts = self.init(seed_keys(self.config.seed, self.config.seeds))
        return self.explore(ts)

    def run_epoch(self, ts, epoch_index: int):
        return self.epoch(ts, jnp.asarray(epoch_index, jnp.int32))
