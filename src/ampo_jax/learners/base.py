"""What every learner and the loop share: the state every seed carries whatever learns
(``RunState``), a learner's interface (``Learner``, and the epoch pieces its ``make`` returns,
``Pieces``), and the small helpers both sides call.

A learner's own state is a subclass of ``RunState`` with its fields after the shared ones, so that
the loop, the exploration and the host read and write the shared fields of every learner's state
alike, and no learner carries another's fields.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
from flax import struct

from ampo_jax import algorithms
from ampo_jax.buffers import BufferState, Transition
from ampo_jax.config import Config
from ampo_jax.envs import EnvState

# Live progress points inside an epoch (``loop``): where a chunk's model work starts (PHASE_MODEL:
# model training, rollouts, adaptation; SLBO's model steps and TRPO updates) and where its real
# steps start (PHASE_REAL).
PHASE_MODEL, PHASE_REAL = 0, 1


class RunState(struct.PyTreeNode):
    """What one seed carries between epochs whatever learns (a pytree; vmapped over seeds): the env,
    the real buffer, the RNG and the episode counters. The initial exploration reads and writes these
    fields alone."""

    env_state: EnvState
    buffer: BufferState  # real transitions
    key: jax.Array
    episode_return: jax.Array  # [] running return of the current training episode
    env_steps: jax.Array  # [] int32 real env steps so far, initial exploration included


def extend(base: RunState, cls: type, **fields) -> Any:
    """A learner's state (``cls``, a subclass of ``RunState``) holding ``base``'s shared fields and
    ``fields``."""
    return cls(**_shared_fields(base), **fields)


def shared_part(ts: RunState) -> RunState:
    """The ``RunState`` fields of a learner's state: what the exploration program takes, the same
    type for every learner, so that one compile serves every algorithm of a sweep."""
    return RunState(**_shared_fields(ts))


def _shared_fields(ts: RunState) -> dict:
    return {f.name: getattr(ts, f.name) for f in dataclasses.fields(RunState)}


def transition_example(obs_dim: int, act_dim: int) -> Transition:
    """One zero transition: the item shape of every buffer."""
    return Transition(obs=jnp.zeros(obs_dim), act=jnp.zeros(act_dim), reward=jnp.zeros(()),
                      next_obs=jnp.zeros(obs_dim), terminated=jnp.zeros(()))


def real_rows(config: Config, epoch_index, steps_done) -> jax.Array:
    """The real buffer's fill level after the initial exploration, ``epoch_index`` whole epochs and
    ``steps_done`` real steps of the next (every real step stores one transition). Computed from
    these unbatched counts instead of the per-seed buffer, so that under the seed vmap the model
    training's minibatch and holdout loop counts stay unbatched: a loop with a batched count selects
    its whole carry at every step (docs/benchmarks.md)."""
    steps = config.loop.init_steps + jnp.asarray(epoch_index, jnp.int32) * config.loop.epoch_length + steps_done
    return jnp.minimum(steps, algorithms.replay_capacity(config)).astype(jnp.int32)


class EpochIndex(NamedTuple):
    """The schedule of a learner whose pieces need only the epoch's index."""

    epoch: jax.Array


class Pieces(NamedTuple):
    """One learner's epoch as the loop composes it (``Learner.make``). The epoch is ``chunks``
    chunks of ``epoch_length / chunks`` real steps, each:

    1. ``before(ts, plan, c, aux) -> (ts, aux, stats, sums)``, if given: the chunk's model work
       (model training, rollouts, adaptation) before its real steps;
    2. each real step: ``act(ts, plan) -> (ts, action, carry)``, the loop's env step, then
       ``learn(ts, done, carry, plan) -> (ts, sums)``;
    3. ``after(ts, plan, aux) -> (ts, aux, stats, sums)``, if given: work after the real steps
       (SLBO's stage).

    ``plan = schedule(epoch_index)``: what the epoch's pieces share (the rollout length, the pool's
    window, whether adaptation runs). ``sums``: the epoch's running sums, starting from ``sums0``; a
    piece's ``sums`` are added in (names ending ``_ok``: and-ed). ``aux0(ts)``: the chunks' carried
    value. ``stats``: per chunk, stacked. ``metrics(ts, sums, stats, aux, plan) -> (metrics, ok)``:
    the learner's per-epoch metrics and its phases' finiteness (phase -> flag, ``rundir.PHASES``).

    The rest is what the evaluation and the callers read: ``init(base, agent_key, model_key)`` the
    learner's state from the shared part; ``policy``: (act_deterministic(policy_state, obs), the
    evaluation's per-episode memory or None); ``policy_state(ts)``; ``steps``: its single steps (a
    named tuple, for benchmarks and tests); ``components``: the learner's parts (a named tuple: the
    agent, the model phase, ... as the learner has them)."""

    init: Callable
    chunks: int
    schedule: Callable
    act: Callable
    learn: Callable
    sums0: dict
    metrics: Callable
    policy: tuple
    policy_state: Callable
    steps: Any
    components: Any
    before: Optional[Callable] = None
    after: Optional[Callable] = None
    aux0: Callable = lambda ts: None  # noqa: E731


class Learner(NamedTuple):
    """One kind of learner (a row of ``algorithms.ALGORITHMS`` names it; ``learners.get``).

    - ``make(config, env, env_step) -> Pieces``: its epoch pieces (``env_step(ts, action) -> (ts,
      done, episode return so far, finite)`` is the loop's real step, for the learner's own steps);
    - ``columns(config)``: its metrics.csv columns after ``rundir.BASE_COLUMNS``;
    - ``working_bytes(config, env, shapes) -> dict``: per seed, the bytes of the epoch's temporaries
      the learner adds (``"working"``), and its buffers by name as the memory line prints them
      (``"buffers"``: {name: bytes}), from the state's shapes;
    - ``memory_hint``: the settings that make it smaller, for the refusal;
    - ``seconds(config, obs_dim, act_dim, epochs, rates)``: a rough time of ``epochs`` epochs of one
      seed on 2 CPU cores but the compile and the evaluation's env steps (``cost.seconds``);
    - ``cost_line(config, env, epoch_s)``: the line ``ampo train`` prints of its cost, or None;
    - ``doing(config, phase)``: what an epoch does at a progress point (PHASE_MODEL, PHASE_REAL)."""

    make: Callable
    columns: Callable
    working_bytes: Callable
    memory_hint: str
    seconds: Callable
    cost_line: Callable
    doing: Callable


def accumulate(sums: dict, more: dict) -> dict:
    """``sums`` with ``more`` added in: flags (names ending ``_ok``) and-ed, the rest summed."""
    return dict(sums, **{k: sums[k] & v if k.endswith("_ok") else sums[k] + v for k, v in more.items()})


def nbytes(tree) -> int:
    """Bytes of a pytree's arrays (or ``jax.ShapeDtypeStruct`` leaves)."""
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree)))


def mlp_params(sizes) -> int:
    """Weights of a dense stack of ``sizes`` (biases left out): the FLOP counts' unit."""
    return sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))


def env_rate(cfg: Config, rates: dict) -> float:
    """Real env steps per second on 2 CPU cores for ``cfg``'s env and model (``cost_rates.toml``)."""
    return rates["env_steps_per_s" if cfg.env_model == "fast" else "gym_env_steps_per_s"][cfg.env]
