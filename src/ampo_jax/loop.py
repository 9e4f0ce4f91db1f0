"""The compiled training loop: one seed's ``init / explore / epoch``, composed from its learner's
pieces (``learners``).

``make_train(config, env)`` asks the learner that the algorithm's row of ``algorithms.ALGORITHMS``
names for its epoch pieces (``learners.base.Pieces``) and returns a ``Program`` of pure functions
of one seed's state (the learner's subclass of ``learners.base.RunState``):

- ``init(key)``: the env, the real buffer, the counters and the learner's own state;
- ``explore(ts)``: ``loop.init_steps`` uniform random actions, stored (one ``lax.scan`` over the
  shared ``RunState`` fields alone: ``trainer.Trainer.start`` runs it on ``learners.base.shared_part``,
  so its program is the same for every algorithm);
- ``epoch(ts, epoch_index) -> (ts, metrics, eval_key)``: ``loop.epoch_length`` real steps in the
  learner's chunks, each chunk the learner's model work before its real steps (``Pieces.before``),
  the real steps (the learner's action, the env step that stores the true transition, the learner's
  update), then any work after them (``Pieces.after``); then the metrics: the training episodes',
  the learner's, and the NaN guard's ``nonfinite_<phase>`` flags;
- ``evaluate_metrics(policy_state, eval_key)``: ``loop.eval_episodes`` deterministic episodes of the
  learner's policy, in a program of their own (``trainer.Trainer``): the epoch program then holds one
  copy of the env's step rather than two (compiling MuJoCo's step is most of an epoch's compile
  time), and the evaluation program, which depends only on the env, the policy's sizes and the
  episode counts, is compiled once for all algorithms of a sweep through the persistent cache.

Shapes never depend on the schedules: buffers are allocated once for the largest sizes, loop counts
and fill levels are traced values, so a run compiles its epoch once. ``epoch_index`` is unbatched
under the seed vmap (``in_axes=None``), so the schedules are shared by all seeds and ``lax.cond``
stays a real branch. Metrics leave the program as per-epoch scalars per seed.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from ampo_jax import algorithms, buffers, evaluation, learners
from ampo_jax.buffers import Transition
from ampo_jax.config import Config
from ampo_jax.envs import MjxEnv
from ampo_jax.learners.base import PHASE_MODEL, PHASE_REAL, RunState, accumulate, real_rows, transition_example
from ampo_jax.model_phase import finite
from ampo_jax.rundir import PHASES

__all__ = ["PHASE_MODEL", "PHASE_REAL", "Program", "RunState", "eval_metrics", "make_train", "real_rows",
           "transition_example"]


class Program(NamedTuple):
    """One seed's pure functions. ``policy_state(ts)`` is what the evaluation's policy reads (an
    agent's state, a planner's model) and ``evaluate_metrics`` takes; ``steps``: the learner's single
    steps; ``components``: its parts (the agent, the model phase, ...), also readable as attributes
    of the program (``program.model``)."""

    init: Callable
    explore: Callable
    epoch: Callable
    evaluate_metrics: Callable
    evaluate: Callable
    policy_state: Callable
    steps: Any
    components: Any

    def __getattr__(self, name):
        try:
            return getattr(self.components, name)
        except AttributeError:
            raise AttributeError(f"{type(self.components).__module__} has no component {name!r}") from None


def make_train(config: Config, env: MjxEnv, progress: Optional[Callable] = None,
               seed_axis: Optional[str] = None) -> Program:
    """``progress``, if given, is called on the host at the epoch's progress points with
    (epoch index, real steps done in the epoch, PHASE_MODEL or PHASE_REAL); a model-free epoch has
    none. It reads no training state, but its presence can change how XLA fuses the epoch and so the
    float rounding (``run.train``). ``seed_axis``: the mesh axis the program runs sharded over
    (``Trainer``), so that only its first shard reports progress."""
    lc = config.loop
    obs_dim, act_dim = env.spec.obs_dim, env.spec.act_dim
    env_step, explore = _env_steps(env, lc.init_steps)
    pieces = learners.get(config.algo).make(config, env, env_step)
    act, memory = pieces.policy
    evaluate = evaluation.make_evaluate(env, act, lc.eval_episodes, lc.eval_max_steps, memory=memory)

    def init(key: jax.Array):
        key, env_key, agent_key, model_key = jax.random.split(key, 4)
        buffer = buffers.init(algorithms.replay_capacity(config), transition_example(obs_dim, act_dim))
        base = RunState(env_state=env.reset(env_key), buffer=buffer, key=key, episode_return=jnp.zeros(()),
                        env_steps=jnp.zeros((), jnp.int32))
        return pieces.init(base, agent_key, model_key)

    report = _reporter(config.model_based, progress, seed_axis)
    return Program(init=init, explore=explore, epoch=_epoch(config, pieces, env_step, report),
                   evaluate_metrics=lambda state, key: eval_metrics(evaluate(state, key)), evaluate=evaluate,
                   policy_state=pieces.policy_state, steps=pieces.steps, components=pieces.components)


def _env_steps(env: MjxEnv, init_steps: int):
    """(env_step, explore): one real step that stores its transition, and the initial exploration."""
    act_dim = env.spec.act_dim

    def env_step(ts: RunState, action: jax.Array):
        """Step the real env, store the transition (true next obs, terminal flag only) -> (ts, done,
        episode return so far, finite)."""
        es = env.step(ts.env_state, action)
        transition = Transition(obs=ts.env_state.obs, act=action, reward=es.reward, next_obs=es.next_obs,
                                terminated=es.terminated.astype(jnp.float32))
        done = jnp.logical_or(es.terminated, es.truncated)
        ret = ts.episode_return + es.reward
        ts = ts.replace(env_state=es, buffer=buffers.add_one(ts.buffer, transition),
                        episode_return=jnp.where(done, 0.0, ret), env_steps=ts.env_steps + 1)
        return ts, done, ret, finite((es.next_obs, es.reward))

    def explore(ts: RunState) -> RunState:
        """``init_steps`` uniform random actions in [-1, 1], stored."""

        def body(ts, _):
            key, k = jax.random.split(ts.key)
            action = jax.random.uniform(k, (act_dim,), minval=-1.0, maxval=1.0)
            return env_step(ts.replace(key=key), action)[0], None

        return jax.lax.scan(body, ts, None, init_steps)[0] if init_steps else ts

    return env_step, explore


def _reporter(model_based: bool, progress, seed_axis) -> Callable:
    """``report(epoch_index, steps_done, phase)``: live progress from inside the epoch (unbatched
    arguments: once for all seeds; sharded, by the first shard only); nothing without a model."""

    def first_shard(shard, *args):
        if shard == 0:
            progress(*args)

    def report(epoch_index, steps_done, phase):
        if not model_based or progress is None:
            return
        if seed_axis is None:
            jax.debug.callback(progress, epoch_index, steps_done, phase)
        else:
            jax.debug.callback(first_shard, jax.lax.axis_index(seed_axis), epoch_index, steps_done, phase)

    return report


def _epoch(config: Config, pieces, env_step: Callable, report: Callable) -> Callable:
    """The epoch program: the learner's chunks of (model work, real steps, work after them); it
    returns the key of the evaluation that follows (``evaluate_metrics``)."""
    chunk_len = config.loop.epoch_length // pieces.chunks

    def real_step(plan, carry, _):
        """One real env step with the learner's action, then its update; sums the metrics."""
        ts, sums = carry
        ts, action, carry = pieces.act(ts, plan)
        ts, done, ret, env_ok = env_step(ts, action)
        ts, more = pieces.learn(ts, done, carry, plan)
        sums = accumulate(sums, dict(more, episodes=done, train_return=jnp.where(done, ret, 0.0), env_ok=env_ok))
        return (ts, sums), None

    def epoch(ts, epoch_index: jax.Array):
        plan = pieces.schedule(epoch_index)

        def chunk(carry, c):
            ts, sums, aux = carry
            stats = {}
            if pieces.before is not None:
                report(epoch_index, c * chunk_len, PHASE_MODEL)
                ts, aux, stats, more = pieces.before(ts, plan, c, aux)
                sums = accumulate(sums, more)
            report(epoch_index, c * chunk_len, PHASE_REAL)
            (ts, sums), _ = jax.lax.scan(functools.partial(real_step, plan), (ts, sums), None, chunk_len)
            if pieces.after is not None:
                report(epoch_index, (c + 1) * chunk_len, PHASE_MODEL)
                ts, aux, stats, more = pieces.after(ts, plan, aux)
                sums = accumulate(sums, more)
            return (ts, sums, aux), stats

        zero = jnp.zeros(())
        sums = dict(pieces.sums0, episodes=zero, train_return=zero, env_ok=jnp.asarray(True))
        (ts, sums, aux), stats = jax.lax.scan(chunk, (ts, sums, pieces.aux0(ts)), jnp.arange(pieces.chunks))
        key, eval_key = jax.random.split(ts.key)
        metrics, ok = pieces.metrics(ts, sums, stats, aux, plan)
        metrics.update(_return_metrics(ts, sums), **_guard_flags(dict(ok, env=sums["env_ok"])))
        return ts.replace(key=key), metrics, eval_key

    return epoch


def eval_metrics(returns: jax.Array) -> dict:
    """The evaluation's metrics from its episodes' returns: mean, std and the NaN guard's eval flag."""
    return dict(eval_return=returns.mean(), eval_return_std=returns.std(),
                nonfinite_eval=1.0 - jnp.all(jnp.isfinite(returns)).astype(jnp.float32))


def _return_metrics(ts: RunState, sums: dict) -> dict:
    """The training episodes' mean return and count, and the env steps so far."""
    return dict(train_return=jnp.where(sums["episodes"] > 0, sums["train_return"] / sums["episodes"], jnp.nan),
                train_episodes=sums["episodes"], env_steps_total=ts.env_steps)


def _guard_flags(ok: dict) -> dict:
    """The NaN guard's ``nonfinite_<phase>`` flags from ``ok`` (phase -> all finite); a phase the
    algorithm lacks is never bad (the evaluation's flag comes with its metrics)."""
    return {f"nonfinite_{phase}": 1.0 - jnp.asarray(ok.get(phase, True)).astype(jnp.float32)
            for phase in PHASES if phase != "eval"}
