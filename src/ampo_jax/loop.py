"""The compiled training loop: the components composed into one seed's ``init / explore / epoch``.

``make_train(config, env)`` builds the components the algorithm's row of ``algorithms.ALGORITHMS``
names (the SAC agent, or for pets the planner; the evaluation; the model phase if model-based; the
adaptation phase if it has one) and returns a ``Program`` of pure functions of one seed's
``TrainState``:

- ``init(key) -> TrainState``: env, agent, replay buffer(s), dynamics model, RNG;
- ``explore(ts) -> ts``: ``loop.init_steps`` uniform random actions, stored (one ``lax.scan``;
  ``trainer.Trainer.start`` runs it on the explored fields alone, so its program is shared across
  algorithms);
- ``epoch(ts, epoch_index) -> (ts, metrics, eval_key)``: ``loop.epoch_length`` real steps in chunks of
  ``mbpo.model_train_freq`` (E) steps. A model-based chunk starts with the model phase (train on all
  real data, roll the policy out for k = ``algorithms.rollout_length`` steps), then the adaptation
  phase if ``algorithms.adapting`` (a ``lax.cond`` on the unbatched epoch index, G2 =
  ``algorithms.adapt_steps`` a traced loop count); each real step is followed by G3 =
  ``loop.updates_per_step`` SAC updates on batches of ``real_ratio`` real and the rest model data
  (all real for SAC). For pets a chunk trains the model and each real step executes the planner's
  action (``planner.plan``), with no rollouts and no SAC. For slbo the epoch is one SLBO stage
  (``_make_stage``): real steps with the policy and OU noise, then rounds of multi-step model steps
  and TRPO updates on virtual rollouts from the env's start states;
- ``evaluate_metrics(agent_state, eval_key) -> metrics``: then ``loop.eval_episodes`` deterministic
  episodes, in a program of their own (``trainer.Trainer``): the epoch program then holds one copy of
  the env's step rather than two (compiling MuJoCo's step is most of an epoch's compile time), and the
  evaluation program, which depends only on the env, the policy's sizes and the episode counts, is
  compiled once for all algorithms of a sweep through the persistent cache.

Shapes never depend on the schedules: the model buffer is allocated once for the largest k, the
rollout loop count and every fill level are traced values, so a run compiles its epoch once.
``epoch_index`` is unbatched under the seed vmap (``in_axes=None``), so k, G2 and the adaptation
predicate are shared by all seeds and ``lax.cond`` stays a real branch. Metrics leave the program as
per-epoch scalars per seed; ``nonfinite_<phase>`` flags feed the host's NaN guard.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
from flax import struct

from ampo_jax import adaptation, algorithms, buffers, dynamics, evaluation, model_phase, planner, sac, slbo
from ampo_jax.buffers import Transition
from ampo_jax.config import Config
from ampo_jax.envs import EnvState, MjxEnv
from ampo_jax.model_phase import finite
from ampo_jax.rundir import ADAPT_METRICS, PHASES, PLAN_METRICS, PLAN_REWARD_COLUMN, SAC_METRICS, TRPO_METRICS


class TrainState(struct.PyTreeNode):
    """Everything one seed's training carries between epochs (a pytree; vmapped over seeds)."""

    env_state: EnvState
    agent: Optional[sac.SACState]  # None for a planner (pets) and for slbo
    buffer: buffers.BufferState  # real transitions
    key: jax.Array
    episode_return: jax.Array  # [] running return of the current training episode
    env_steps: jax.Array  # [] int32 real env steps so far, initial exploration included
    model: Optional[dynamics.ModelState] = None  # model-based algorithms only
    model_buffer: Optional[buffers.BufferState] = None  # model rollouts (model-based only)
    adapt: Optional[adaptation.AdaptState] = None  # critic and optimizer states (an adaptation phase only)
    plan: Optional[jax.Array] = None  # [H, act_dim] the planner's warm start for the next real step (pets)
    slbo: Optional[slbo.SLBOState] = None  # policy, value, OU noise (slbo)


def real_rows(config: Config, epoch_index, steps_done) -> jax.Array:
    """The real buffer's fill level after the initial exploration, ``epoch_index`` whole epochs and
    ``steps_done`` real steps of the next (every real step stores one transition). The epoch computes
    it from these unbatched counts instead of reading the per-seed buffer, so that under the seed vmap
    the model training's minibatch and holdout loop counts stay unbatched: a loop with a batched count
    selects its whole carry at every step (docs/benchmarks.md, "The compiled epoch, seeds, compile
    time", measures the difference)."""
    steps = config.loop.init_steps + jnp.asarray(epoch_index, jnp.int32) * config.loop.epoch_length + steps_done
    return jnp.minimum(steps, algorithms.replay_capacity(config)).astype(jnp.int32)


def transition_example(obs_dim: int, act_dim: int) -> Transition:
    """One zero transition: the item shape of both buffers."""
    return Transition(obs=jnp.zeros(obs_dim), act=jnp.zeros(act_dim), reward=jnp.zeros(()),
                      next_obs=jnp.zeros(obs_dim), terminated=jnp.zeros(()))


class Steps(NamedTuple):
    """The loop's own steps over a ``TrainState`` (benchmarks and tests drive them one by one).

    env_step(ts, action) -> (ts, done, episode return so far, finite); sac_batch(ts, window, key) ->
    Transition; sac_updates(ts, window, key) -> (agent, mean metrics [len(SAC_METRICS)]);
    adapt(ts, steps, window, key) -> (ts, metrics, finite); plan_step(ts) -> (ts, done, return so
    far, finite, action, plan metrics) (pets: a real step with the planner's action)."""

    env_step: Callable
    sac_batch: Optional[Callable]
    sac_updates: Optional[Callable]
    adapt: Optional[Callable]
    plan_step: Optional[Callable] = None


class Program(NamedTuple):
    """One seed's pure functions and the components they are made of (``None`` where the algorithm
    has no such phase). ``policy_state(ts)`` is what the evaluation's policy reads (the agent's
    state; a planner's model) and ``evaluate_metrics`` takes."""

    init: Callable
    explore: Callable
    epoch: Callable
    evaluate_metrics: Callable
    steps: Steps
    agent: Optional[sac.Agent]
    model: Optional[model_phase.ModelPhase]
    adaptation: Optional[adaptation.Adaptation]
    evaluate: Callable
    policy_state: Callable
    plan: Optional[Callable] = None  # (model, obs, warm, key) -> (action, warm, metrics) (pets)


# Live progress points inside a model-based epoch, at chunk boundaries: each chunk's start (model
# training, rollouts, adaptation) and the start of its real steps (env steps, SAC updates).
PHASE_MODEL, PHASE_SAC = 0, 1


def make_train(config: Config, env: MjxEnv, progress: Optional[Callable] = None,
               seed_axis: Optional[str] = None) -> Program:
    """``progress``, if given, is called on the host at the epoch's progress points with
    (epoch index, real steps done in the epoch, PHASE_MODEL or PHASE_SAC); a model-free epoch (one
    chunk, no model phase) has none. It reads no training state, but its presence can change how XLA
    fuses the epoch and so the float rounding (``run.train``). ``seed_axis``: the mesh axis the
    program runs sharded over (``Trainer``), so that only its first shard reports progress."""
    lc = config.loop
    obs_dim, act_dim = env.spec.obs_dim, env.spec.act_dim
    row = algorithms.get(config.algo)
    agent = sac.make_agent(config.sac, obs_dim, act_dim) if row.learner == "sac" else None
    model = model_phase.make_model_phase(config, env, agent) if row.model_based else None
    plan = planner.make_plan(config.planner, env, config.model.num_elites) if row.planner else None
    variant = algorithms.adaptation_variant(config)
    adapter = (adaptation.make_adaptation(config.adapt, variant, config.model.weight_decays)
               if variant is not None else None)
    if row.stages:
        evaluate = evaluation.make_evaluate(env, slbo.act_deterministic, lc.eval_episodes, lc.eval_max_steps)
        policy_state = lambda ts: ts.slbo  # noqa: E731
    elif plan is None:
        evaluate = evaluation.make_evaluate(env, agent.act_deterministic, lc.eval_episodes, lc.eval_max_steps)
        policy_state = lambda ts: ts.agent  # noqa: E731
    else:  # the planner, each episode with its own warm start
        evaluate = evaluation.make_evaluate(env, planner.batched(plan), lc.eval_episodes, lc.eval_max_steps,
                                            memory=lambda n: jnp.stack([planner.initial_plan(config.planner, act_dim)] * n))
        policy_state = lambda ts: ts.model  # noqa: E731

    def init(key: jax.Array) -> TrainState:
        key, env_key, agent_key, model_key = jax.random.split(key, 4)
        example = transition_example(obs_dim, act_dim)
        ts = TrainState(env_state=env.reset(env_key), agent=agent.init(agent_key) if agent else None,
                        buffer=buffers.init(algorithms.replay_capacity(config), example), key=key,
                        episode_return=jnp.zeros(()), env_steps=jnp.zeros((), jnp.int32))
        if model is not None:
            ts = ts.replace(model=dynamics.init(model_key, obs_dim, act_dim, config.model))
        if row.rollouts:
            ts = ts.replace(model_buffer=buffers.init(algorithms.model_buffer_capacity(config), example))
        if plan is not None:
            ts = ts.replace(plan=planner.initial_plan(config.planner, act_dim))
        if row.stages:
            ts = ts.replace(slbo=slbo.init(agent_key, obs_dim, act_dim, config.trpo))
        if adapter is not None:
            ts = ts.replace(adapt=adapter.init(jax.random.fold_in(model_key, 1), ts.model.params))
        return ts

    env_step, explore = _make_env_steps(env, lc.init_steps)
    sac_batch, sac_updates = _make_sac_steps(config, agent, model) if agent else (None, None)
    adapt = _make_adapt_step(config, model, adapter) if adapter is not None else None

    def real_step(window, carry, _):
        """One real env step with the stochastic policy, then G3 SAC updates; sums the metrics."""
        ts, sums = carry
        key, k_act, k_update = jax.random.split(ts.key, 3)
        action = agent.act(ts.agent, ts.env_state.obs, k_act)
        ts, done, ret, env_ok = env_step(ts.replace(key=key), action)
        agent_state, m = sac_updates(ts, window, k_update)
        sums = dict(sums, sac=sums["sac"] + m, episodes=sums["episodes"] + done,
                    train_return=sums["train_return"] + jnp.where(done, ret, 0.0),
                    env_ok=sums["env_ok"] & env_ok, sac_ok=sums["sac_ok"] & jnp.all(jnp.isfinite(m)))
        return (ts.replace(agent=agent_state), sums), None

    def planned_env_step(ts: TrainState):
        """One real env step with the planner's action; a new episode starts from a fresh warm start.
        -> (ts, done, episode return so far, env finite, action, plan metrics [len(PLAN_METRICS)])."""
        key, k_plan = jax.random.split(ts.key)
        action, warm, m = plan(ts.model, ts.env_state.obs, ts.plan, k_plan)
        ts, done, ret, env_ok = env_step(ts.replace(key=key), action)
        ts = ts.replace(plan=jnp.where(done, planner.initial_plan(config.planner, act_dim), warm))
        return ts, done, ret, env_ok, action, jnp.stack([m[name] for name in PLAN_METRICS])

    def plan_step(window, carry, _):
        ts, sums = carry
        ts, done, ret, env_ok, action, m = planned_env_step(ts)
        sums = dict(sums, plan=sums["plan"] + m, episodes=sums["episodes"] + done,
                    train_return=sums["train_return"] + jnp.where(done, ret, 0.0),
                    env_ok=sums["env_ok"] & env_ok, plan_ok=sums["plan_ok"] & jnp.all(jnp.isfinite(action)))
        return (ts, sums), None

    steps = Steps(env_step=env_step, sac_batch=sac_batch, sac_updates=sac_updates, adapt=adapt,
                  plan_step=planned_env_step if plan else None)
    if row.stages:
        epoch = _make_stage(config, env, model, env_step, progress, seed_axis)
    else:
        epoch = _make_epoch(config, model, adapt, plan_step if plan else real_step, progress, seed_axis)
    return Program(init=init, explore=explore, epoch=epoch,
                   evaluate_metrics=lambda state, key: eval_metrics(evaluate(state, key)),
                   steps=steps, agent=agent, model=model, adaptation=adapter, evaluate=evaluate,
                   policy_state=policy_state, plan=plan)


def _make_env_steps(env: MjxEnv, init_steps: int):
    """(env_step, explore): one real step that stores its transition, and the initial exploration."""
    act_dim = env.spec.act_dim

    def env_step(ts: TrainState, action: jax.Array):
        """Step the real env, store the transition (true next obs, terminal flag only)."""
        es = env.step(ts.env_state, action)
        transition = Transition(obs=ts.env_state.obs, act=action, reward=es.reward, next_obs=es.next_obs,
                                terminated=es.terminated.astype(jnp.float32))
        done = jnp.logical_or(es.terminated, es.truncated)
        ret = ts.episode_return + es.reward
        ts = ts.replace(env_state=es, buffer=buffers.add_one(ts.buffer, transition),
                        episode_return=jnp.where(done, 0.0, ret), env_steps=ts.env_steps + 1)
        return ts, done, ret, finite((es.next_obs, es.reward))

    def explore(ts: TrainState) -> TrainState:
        """``init_steps`` uniform random actions in [-1, 1], stored."""

        def body(ts, _):
            key, k = jax.random.split(ts.key)
            action = jax.random.uniform(k, (act_dim,), minval=-1.0, maxval=1.0)
            return env_step(ts.replace(key=key), action)[0], None

        return jax.lax.scan(body, ts, None, init_steps)[0] if init_steps else ts

    return env_step, explore


def _make_sac_steps(config: Config, agent: sac.Agent, model: Optional[model_phase.ModelPhase]):
    """(sac_batch, sac_updates): the mixed minibatch and the G3 updates after a real step."""
    n_real = algorithms.real_batch_size(config)
    n_model = config.sac.batch_size - n_real

    def sac_batch(ts: TrainState, window, key) -> Transition:
        """A SAC minibatch: ``n_real`` real transitions, then ``n_model`` from the model pool."""
        k_real, k_model, k_fill = jax.random.split(key, 3)
        parts = []
        if n_real:
            parts.append(buffers.sample(ts.buffer, k_real, n_real))
        if n_model:
            parts.append(model.sample_pool(ts.buffer, ts.model_buffer, window, k_model, k_fill, n_model))
        return jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)

    def sac_updates(ts: TrainState, window, key):
        """G3 updates; returns the agent and the mean of each metric over them."""

        def body(agent_state, k):
            k_sample, k_update = jax.random.split(k)
            agent_state, m = agent.update(agent_state, sac_batch(ts, window, k_sample), k_update)
            return agent_state, jnp.stack([m[name] for name in SAC_METRICS])

        agent_state, m = jax.lax.scan(body, ts.agent, jax.random.split(key, config.loop.updates_per_step))
        return agent_state, m.mean(axis=0)

    return sac_batch, sac_updates


def _make_adapt_step(config: Config, model: model_phase.ModelPhase, adapter: adaptation.Adaptation):
    def adapt(ts: TrainState, steps, window, key):
        """G2 = ``steps`` adaptation iterations on per-member minibatches of real inputs and of the
        model pool's inputs (``ModelPhase.input_samplers``); the adapted extractor becomes the model's
        features (and, for ampo-mmd's weight decay, the adapted copy's decoder its decoder)."""
        samplers = model.input_samplers(ts.model, ts.buffer, ts.model_buffer, window, config.adapt.batch_size)
        state, (_, features), decoder, stats = adapter.adapt(ts.adapt, ts.model.params, *samplers, steps, key)
        new_model = ts.model.replace(params=ts.model.params.replace(features=features, decoder=decoder))
        return ts.replace(model=new_model, adapt=state), stats, finite((features, decoder, state.critic))

    return adapt


def _adaptation_switch(adapt: Callable, ts: TrainState, active, steps, window, key, per_member: bool = False):
    """The adaptation phase if ``active`` (unbatched: a real branch under the seed vmap), else
    nothing, with NaN metrics and zero steps. ``per_member`` (a vmapped study of adapt.stop_epoch:
    ``active`` differs between members): the adaptation with its loop count zeroed where inactive
    and its results kept only where active; under the vmap its loop runs while any member adapts."""

    def off(ts):
        stats = {name: jnp.full((), jnp.nan) for name in ADAPT_METRICS}
        return ts, dict(stats, adapt_steps=jnp.zeros(())), jnp.asarray(True)

    if not per_member:
        return jax.lax.cond(active, lambda ts: adapt(ts, steps, window, key), off, ts)
    on_ts, on_stats, ok = adapt(ts, jnp.where(active, steps, 0), window, key)
    off_ts, off_stats, _ = off(ts)
    pick = functools.partial(jax.tree.map, lambda on, off: jnp.where(active, on, off))
    return pick(on_ts, off_ts), pick(on_stats, off_stats), ok | ~active


def _reporter(model, progress, seed_axis) -> Callable:
    """``report(epoch_index, steps_done, phase)``: live progress from inside the epoch (unbatched
    arguments: once for all seeds; sharded, by the first shard only); nothing without a model."""

    def first_shard(shard, *args):
        if shard == 0:
            progress(*args)

    def report(epoch_index, steps_done, phase):
        if model is None or progress is None:
            return
        if seed_axis is None:
            jax.debug.callback(progress, epoch_index, steps_done, phase)
        else:
            jax.debug.callback(first_shard, jax.lax.axis_index(seed_axis), epoch_index, steps_done, phase)

    return report


def _make_epoch(config: Config, model, adapt, real_step, progress, seed_axis):
    """The epoch program: chunks of (model phase, adaptation phase, E real steps); it returns the key
    of the evaluation that follows (``evaluate_metrics``)."""
    n_chunks = algorithms.chunks_per_epoch(config)
    chunk_len = config.loop.epoch_length // n_chunks
    row = algorithms.get(config.algo)
    rollouts = row.rollouts
    report = _reporter(model, progress, seed_axis)

    def epoch(ts: TrainState, epoch_index: jax.Array):
        k = algorithms.rollout_length(config, epoch_index)
        window = algorithms.model_window(config, k)
        active, g2 = algorithms.adapting(config, epoch_index), algorithms.adapt_steps(config, epoch_index)
        per_member = not isinstance(config.adapt.stop_epoch, int)  # a vmapped study's traced stop epoch

        def chunk(carry, c):
            ts, sums, trained = carry
            stats = {}
            if model is not None:
                report(epoch_index, c * chunk_len, PHASE_MODEL)
                key, k_model, k_roll = jax.random.split(ts.key, 3)
                trained_model, model_stats, model_ok = model.train(
                    ts.model, ts.buffer, real_rows(config, epoch_index, c * chunk_len), k_model)
                ts = ts.replace(key=key, model=trained_model)
                stats = dict(model_stats)
                sums = dict(sums, model_ok=sums["model_ok"] & model_ok)
                if rollouts:
                    mbuf, roll_stats, roll_ok = model.rollout(ts.model, ts.agent, ts.buffer, ts.model_buffer, k, k_roll)
                    ts = ts.replace(model_buffer=mbuf)
                    stats.update({f"rollout_{n}": v for n, v in roll_stats.items()})
                    sums = dict(sums, rollout_ok=sums["rollout_ok"] & roll_ok)
            if adapt is not None:
                trained = ts.model.params  # the model the rollouts used
                # its own key stream: mbpo's monitoring critic leaves the training trajectory unchanged
                ts, adapt_stats, adapt_ok = _adaptation_switch(adapt, ts, active, g2, window,
                                                               jax.random.fold_in(k_roll, 1), per_member)
                stats.update({f"adapt_{n}": v for n, v in adapt_stats.items()})
                sums = dict(sums, adapt_ok=sums["adapt_ok"] & adapt_ok)
            report(epoch_index, c * chunk_len, PHASE_SAC)
            (ts, sums), _ = jax.lax.scan(functools.partial(real_step, window), (ts, sums), None, chunk_len)
            return (ts, sums, trained), stats

        zero, yes = jnp.zeros(()), jnp.asarray(True)
        sums = dict(episodes=zero, train_return=zero, env_ok=yes, model_ok=yes, rollout_ok=yes, adapt_ok=yes)
        if row.planner:
            sums.update(plan=jnp.zeros(len(PLAN_METRICS)), plan_ok=yes)
        else:
            sums.update(sac=jnp.zeros(len(SAC_METRICS)), sac_ok=yes)
        trained = ts.model.params if adapt is not None else None
        (ts, sums, trained), chunk_stats = jax.lax.scan(chunk, (ts, sums, trained), jnp.arange(n_chunks))
        key, eval_key = jax.random.split(ts.key)
        metrics = _epoch_metrics(config, ts, sums)
        if model is not None:
            # the compounding error of the model as the epoch's last training left it, before any
            # adaptation: the one whose rollouts SAC learned from, comparable with MBPO's
            trained_model = ts.model if adapt is None else ts.model.replace(params=trained)
            metrics.update(_model_metrics(chunk_stats, k, ts.model_buffer, window, rollouts),
                           compounding_error=model.compounding_error(trained_model, ts.buffer))
        if adapt is not None:
            # the last adaptation of the epoch; adapt_steps counts the epoch's extractor steps
            metrics.update({name: chunk_stats[f"adapt_{name}"][-1] for name in ADAPT_METRICS})
            metrics["adapt_steps"] = jnp.sum(chunk_stats["adapt_adapt_steps"])
        return ts.replace(key=key), metrics, eval_key

    return epoch


def _make_stage(config: Config, env: MjxEnv, model: model_phase.ModelPhase, env_step: Callable, progress,
                seed_axis):
    """SLBO's stage as the epoch program (``slbo``): ``epoch_length`` real steps with the policy and
    OU noise; then ``slbo.iterations`` rounds of ``slbo.model_steps`` multi-step-loss Adam steps on all
    real data and ``slbo.policy_updates`` TRPO updates on virtual rollouts from fresh start states.
    Progress points: the collection's start (PHASE_SAC) and the rounds' (PHASE_MODEL)."""
    sc, tc, lc = config.slbo, config.trpo, config.loop
    report = _reporter(model, progress, seed_axis)

    def collect(carry, _):
        ts, sums = carry
        key, k_act = jax.random.split(ts.key)
        action, ou = slbo.explore_action(ts.slbo, ts.env_state.obs, k_act, sc)
        ts, done, ret, env_ok = env_step(ts.replace(key=key, slbo=ts.slbo.replace(ou=ou)), action)
        sums = dict(sums, episodes=sums["episodes"] + done, train_return=sums["train_return"] + jnp.where(done, ret, 0.0),
                    env_ok=sums["env_ok"] & env_ok)
        return (ts, sums), None

    def epoch(ts: TrainState, epoch_index: jax.Array):
        zero, yes = jnp.zeros(()), jnp.asarray(True)
        sums = dict(episodes=zero, train_return=zero, env_ok=yes)
        report(epoch_index, 0, PHASE_SAC)
        (ts, sums), _ = jax.lax.scan(collect, (ts, sums), None, lc.epoch_length)
        report(epoch_index, lc.epoch_length, PHASE_MODEL)
        rows = real_rows(config, epoch_index, lc.epoch_length)
        key, k_starts, k_prepare, k_rounds = jax.random.split(ts.key, 4)
        starts = jax.vmap(env.reset)(jax.random.split(k_starts, sc.start_states)).obs  # [S, obs_dim]
        data = dynamics.prepare(ts.buffer.data, rows, dynamics.training_keys(k_prepare)[0], config.model)
        entropy_coef = slbo.entropy_coefficient(epoch_index, sc, tc)

        def update(carry, k):
            state, model_state = carry
            state, stats, ok = slbo.policy_update(model_state, state, starts, env.termination_fn, entropy_coef, k, sc, tc)
            return (state, model_state), (jnp.stack([stats[name] for name in TRPO_METRICS]), ok)

        def round_(carry, k):
            model_state, state = carry
            k_model, k_policy = jax.random.split(k)
            model_state, model_stats = dynamics.steps_on(model_state, data, sc.model_steps, k_model, config.model)
            state = slbo.with_model_statistics(state, model_state)
            (state, _), (stats, ok) = jax.lax.scan(update, (state, model_state), jax.random.split(k_policy, sc.policy_updates))
            return (model_state, state), (model_stats, stats.mean(axis=0), jnp.all(ok))

        (model_state, state), (model_stats, stats, rollout_ok) = jax.lax.scan(
            round_, (ts.model, ts.slbo), jax.random.split(k_rounds, sc.iterations))
        ts = ts.replace(key=key, model=model_state, slbo=state)
        trpo_means = stats.mean(axis=0)
        ok = dict(env=sums["env_ok"], model=finite((model_state.params, model_stats["elite_holdout_mse"][-1])),
                  rollout=jnp.all(rollout_ok), trpo=finite((state.trpo, trpo_means)))
        train_loss = (model_stats["multistep_loss"][-1] if config.model.multistep
                      else jnp.mean(model_stats["train_nll"][-1][model_state.elites]))
        metrics = dict(
            _return_metrics(ts, sums), **_guard_flags(ok),
            model_train_loss=train_loss, model_val_loss=model_stats["elite_holdout_mse"][-1],
            compounding_error=model.compounding_error(model_state, ts.buffer),
            **{f"trpo_{name}": trpo_means[i] for i, name in enumerate(TRPO_METRICS)})
        key, eval_key = jax.random.split(ts.key)
        return ts.replace(key=key), metrics, eval_key

    return epoch


def eval_metrics(returns: jax.Array) -> dict:
    """The evaluation's metrics from its episodes' returns: mean, std and the NaN guard's eval flag."""
    return dict(eval_return=returns.mean(), eval_return_std=returns.std(),
                nonfinite_eval=1.0 - jnp.all(jnp.isfinite(returns)).astype(jnp.float32))


def _epoch_metrics(config: Config, ts: TrainState, sums: dict) -> dict:
    """Every algorithm's per-epoch metrics but the evaluation's: training returns, the SAC means (or
    the planner's), NaN-guard flags."""
    ok = dict(env=sums["env_ok"], model=sums["model_ok"], rollout=sums["rollout_ok"], adapt=sums["adapt_ok"])
    metrics = _return_metrics(ts, sums)
    if "sac" in sums:
        sac_means = sums["sac"] / config.loop.epoch_length
        ok["sac"] = sums["sac_ok"] & finite((ts.agent.actor, ts.agent.critic, ts.agent.log_alpha))
        metrics.update({f"sac_{name}": sac_means[i] for i, name in enumerate(SAC_METRICS)})
    else:
        plan_means = sums["plan"] / config.loop.epoch_length
        ok["plan"] = sums["plan_ok"]
        metrics.update({name: plan_means[i] for i, name in enumerate(PLAN_METRICS)})
        metrics[PLAN_REWARD_COLUMN] = jnp.float32(config.planner.reward == "known")
    return dict(metrics, **_guard_flags(ok))


def _return_metrics(ts: TrainState, sums: dict) -> dict:
    """The training episodes' mean return and count, and the env steps so far."""
    return dict(train_return=jnp.where(sums["episodes"] > 0, sums["train_return"] / sums["episodes"], jnp.nan),
                train_episodes=sums["episodes"], env_steps_total=ts.env_steps)


def _guard_flags(ok: dict) -> dict:
    """The NaN guard's ``nonfinite_<phase>`` flags from ``ok`` (phase -> all finite); a phase the
    algorithm lacks is never bad (the evaluation's flag comes with its metrics)."""
    return {f"nonfinite_{phase}": 1.0 - jnp.asarray(ok.get(phase, True)).astype(jnp.float32)
            for phase in PHASES if phase != "eval"}


def _model_metrics(chunk_stats: dict, k, model_buffer: buffers.BufferState, window, rollouts: bool) -> dict:
    """The model phase's per-epoch metrics (``rundir.MODEL_METRICS`` but the compounding error): the last
    training's losses, the mean passes, and with rollouts k, the pool's size, the share of stored
    samples that ended."""
    metrics = dict(
        model_train_loss=chunk_stats["train_loss"][-1],
        model_val_loss=chunk_stats["val_loss"][-1],
        model_passes=jnp.mean(chunk_stats["passes"]),
    )
    if rollouts:
        stored = jnp.sum(chunk_stats["rollout_stored"])
        metrics.update(
            rollout_length=k.astype(jnp.float32),
            model_buffer_size=buffers.recent_size(model_buffer, window).astype(jnp.float32),
            rollout_terminal_frac=jnp.sum(chunk_stats["rollout_terminal"]) / jnp.maximum(stored, 1.0))
    return metrics
