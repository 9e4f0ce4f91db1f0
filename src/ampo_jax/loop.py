"""The compiled training loop (DESIGN.md section 4), shaped after PureJaxRL's ``make_train``.

``make_train(config, env)`` returns a ``Program`` of pure functions of one seed's ``TrainState``:

- ``init(key) -> TrainState``: env, agent, replay buffer(s), dynamics model, RNG;
- ``explore(ts) -> ts``: ``loop.init_steps`` uniform random actions, stored (one ``lax.scan``);
- ``epoch(ts, epoch_index) -> (ts, metrics)``: ``loop.epoch_length`` real steps in chunks of
  ``mbpo.model_train_freq`` (E) steps. Model-based algorithms (MBPO) start each chunk by training the
  model on all real data (early stopping) and rolling the current policy out in it from F real start
  states for k = schedule(epoch) steps into the model buffer. Each real step is followed by
  G3 = ``loop.updates_per_step`` SAC updates, on real minibatches (SAC) or on batches of
  ``real_ratio`` real and the rest model transitions (MBPO). AMPO and its variants adapt the model's
  feature extractor after each rollout while ``epoch <= adapt.stop_epoch`` (``adaptation.adapt``;
  a ``lax.cond`` on the unbatched epoch index, G2 a traced loop count); mbpo trains a monitoring
  critic there instead (W1 metric only, on its own RNG stream). Then ``loop.eval_episodes``
  deterministic episodes on vmapped eval envs. ``epoch_index`` is an unbatched argument
  (``in_axes=None`` under the seed vmap), so the rollout length derived from it is shared by all
  seeds and the rollout loop runs exactly k steps.

Shapes never depend on the schedule: the model buffer is allocated once for the largest k, the
rollout loop count and every fill level are traced values, so a run compiles its epoch once.

The host vmaps these over seeds and jits them once per run (``Trainer``). Metrics leave the program
as per-epoch scalars per seed (means, last values), never per-update stacks. ``nonfinite_<phase>``
metrics (1.0 where a loss, parameter or observation of that phase went non-finite in the epoch)
feed the host's NaN guard.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
from flax import struct

from ampo_jax import adaptation, buffers, dynamics, sac
from ampo_jax.buffers import Transition
from ampo_jax.config import Config
from ampo_jax.envs import EnvState, MjxEnv


class TrainState(struct.PyTreeNode):
    """Everything one seed's training carries between epochs (a pytree; vmapped over seeds)."""

    env_state: EnvState
    agent: sac.SACState
    buffer: buffers.BufferState  # real transitions
    key: jax.Array
    episode_return: jax.Array  # [] running return of the current training episode
    env_steps: jax.Array  # [] int32 real env steps so far, initial exploration included
    model: Optional[dynamics.ModelState] = None  # model-based algorithms only
    model_buffer: Optional[buffers.BufferState] = None  # model rollouts (model-based only)
    adapt: Optional[adaptation.AdaptState] = None  # critic and optimizer states (an adaptation phase only)


def replay_capacity(config: Config) -> int:
    """The real buffer never needs more slots than the run takes env steps."""
    total = config.loop.init_steps + config.epochs * config.loop.epoch_length
    return max(1, min(config.loop.replay_capacity, total))


def real_rows(config: Config, epoch_index, steps_done) -> jax.Array:
    """The real buffer's fill level after the initial exploration, ``epoch_index`` whole epochs and
    ``steps_done`` real steps of the next (every real step stores one transition). The epoch computes
    it from these unbatched counts instead of reading the per-seed buffer, so that under the seed vmap
    the model training's minibatch and holdout loop counts stay unbatched: a loop with a batched count
    selects its whole carry at every step (4 seeds' smoke-size trainings: 158 ms instead of 181)."""
    steps = config.loop.init_steps + jnp.asarray(epoch_index, jnp.int32) * config.loop.epoch_length + steps_done
    return jnp.minimum(steps, replay_capacity(config)).astype(jnp.int32)


def chunks_per_epoch(config: Config) -> int:
    return config.loop.epoch_length // config.mbpo.model_train_freq if config.model_based else 1


def max_rollout_length(config: Config) -> int:
    return max(config.mbpo.rollout_schedule[2:])


def model_buffer_capacity(config: Config) -> int:
    """Rollouts of ``retain_epochs`` epochs at the largest k: F * k_max * (epoch_length / E) * retain."""
    m = config.mbpo
    return m.rollout_batch_size * max_rollout_length(config) * chunks_per_epoch(config) * m.retain_epochs


def schedule_value(schedule, epoch) -> jax.Array:
    """A schedule ``(a, b, x, y)`` at ``epoch`` (the rollout length k, the adaptation steps G2):
    ``int(x + min(1, max(0, (e - a) / (b - a))) * (y - x))`` in exact integer arithmetic
    (x + floor(t (y - x) / (b - a)) equals the truncation for values >= 0)."""
    a, b, x, y = (int(v) for v in schedule)
    t = jnp.clip(jnp.asarray(epoch, jnp.int32) - a, 0, b - a)
    return (x + (t * (y - x)) // (b - a)).astype(jnp.int32)


def model_window(config: Config, k) -> jax.Array:
    """The model pool SAC samples from: the newest F * k * (epoch_length / E) * retain rollout samples
    (MBPO sizes its pool this way for the current k)."""
    m = config.mbpo
    return (m.rollout_batch_size * chunks_per_epoch(config) * m.retain_epochs) * jnp.asarray(k, jnp.int32)


def real_batch_size(config: Config) -> int:
    """Real transitions in each SAC batch: ``int(batch * real_ratio)`` (MBPO's split); all for SAC."""
    if not config.model_based:
        return config.sac.batch_size
    return int(config.sac.batch_size * config.mbpo.real_ratio)


SAC_METRICS = ("q_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean")
MODEL_METRICS = ("model_train_loss", "model_val_loss", "model_passes", "rollout_length",
                 "model_buffer_size", "rollout_terminal_frac", "compounding_error")
ADAPT_METRICS = adaptation.ADAPT_METRICS
PHASES = ("env", "model", "rollout", "adapt", "sac", "eval")  # the NaN guard names the phase that went bad


def _finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def _transition_example(obs_dim, act_dim) -> Transition:
    return Transition(obs=jnp.zeros(obs_dim), act=jnp.zeros(act_dim), reward=jnp.zeros(()),
                      next_obs=jnp.zeros(obs_dim), terminated=jnp.zeros(()))


class Program(NamedTuple):
    """The pure functions of one seed. ``parts`` holds the phases one by one (benchmarks, tests)."""

    init: Callable
    explore: Callable
    epoch: Callable
    parts: dict


# Live progress points inside a model-based epoch, at chunk boundaries: each chunk's start (model
# training, rollouts, adaptation) and the start of its real steps (env steps, SAC updates).
PHASE_MODEL, PHASE_SAC = 0, 1


def make_train(config: Config, env: MjxEnv, progress: Optional[Callable] = None) -> Program:
    """``progress``, if given, is called on the host at the epoch's progress points with
    (epoch index, real steps done in the epoch, PHASE_MODEL or PHASE_SAC); a model-free epoch (one
    chunk, no model phase) has none."""
    lc, sc, mc, dc = config.loop, config.sac, config.mbpo, config.model
    model_based = config.model_based
    obs_dim, act_dim = env.spec.obs_dim, env.spec.act_dim
    capacity = replay_capacity(config)
    update = functools.partial(sac.update, config=sc)
    n_chunks = chunks_per_epoch(config)
    chunk_len = lc.epoch_length // n_chunks
    n_real = real_batch_size(config)
    n_model = sc.batch_size - n_real
    ac = config.adapt
    adapt_phase = config.adaptation_phase
    variant = adaptation.VARIANTS[config.algo] if adapt_phase else None

    def init(key: jax.Array) -> TrainState:
        key, env_key, agent_key, model_key = jax.random.split(key, 4)
        example = _transition_example(obs_dim, act_dim)
        ts = TrainState(
            env_state=env.reset(env_key),
            agent=sac.init(agent_key, obs_dim, act_dim, sc),
            buffer=buffers.init(capacity, example),
            key=key,
            episode_return=jnp.zeros(()),
            env_steps=jnp.zeros((), jnp.int32),
        )
        if model_based:
            ts = ts.replace(model=dynamics.init(model_key, obs_dim, act_dim, dc),
                            model_buffer=buffers.init(model_buffer_capacity(config), example))
        if adapt_phase:
            ts = ts.replace(adapt=adaptation.init(jax.random.fold_in(model_key, 1), ts.model.params, ac, variant))
        return ts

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
        return ts, done, ret, _finite((es.next_obs, es.reward))

    def explore(ts: TrainState) -> TrainState:
        def body(ts, _):
            key, k = jax.random.split(ts.key)
            action = jax.random.uniform(k, (act_dim,), minval=-1.0, maxval=1.0)
            ts = env_step(ts.replace(key=key), action)[0]
            return ts, None

        return jax.lax.scan(body, ts, None, lc.init_steps)[0] if lc.init_steps else ts

    def sample_model_pool(ts: TrainState, window, k_model, k_fill, n):
        """n transitions from the model pool (the newest ``window`` rollout samples); an empty pool
        (every rollout ended at once) is replaced by real data rather than sampled as zeros."""
        simulated = buffers.sample_recent(ts.model_buffer, k_model, n, window)
        fill = buffers.sample(ts.buffer, k_fill, n)
        empty = buffers.recent_size(ts.model_buffer, window) == 0
        return jax.tree.map(lambda f, s: jnp.where(empty, f, s), fill, simulated)

    def sac_batch(ts: TrainState, window, key) -> sac.Batch:
        """A SAC minibatch: ``n_real`` real transitions, then ``n_model`` from the model pool
        (``sample_model_pool``)."""
        k_real, k_model, k_fill = jax.random.split(key, 3)
        parts = []
        if n_real:
            parts.append(buffers.sample(ts.buffer, k_real, n_real))
        if n_model:
            parts.append(sample_model_pool(ts, window, k_model, k_fill, n_model))
        b = jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
        return sac.Batch(obs=b.obs, act=b.act, reward=b.reward, next_obs=b.next_obs, terminated=b.terminated)

    def sac_updates(ts: TrainState, window, key):
        """G3 updates; returns the agent and the mean of each metric over them."""

        def body(agent, k):
            k_sample, k_update = jax.random.split(k)
            agent, m = update(agent, sac_batch(ts, window, k_sample), k_update)
            return agent, jnp.stack([m[name] for name in SAC_METRICS])

        agent, m = jax.lax.scan(body, ts.agent, jax.random.split(key, lc.updates_per_step))
        return agent, m.mean(axis=0)

    def train_model(ts: TrainState, key, rows=None):
        """Model training on all real data until early stopping (warm start). ``rows``: the buffer's
        fill level if known from unbatched counts (``real_rows``), else read from the buffer."""
        model, m = dynamics.train(ts.model, ts.buffer.data, ts.buffer.size if rows is None else rows, key, dc)
        elites = m["elites"]
        stats = dict(train_loss=jnp.mean(m["train_nll"][elites]), val_loss=m["elite_holdout_mse"],
                     passes=m["passes"].astype(jnp.float32))
        ok = _finite((stats["train_loss"], stats["val_loss"], model.params))
        return ts.replace(model=model), stats, ok

    def rollout_start(ts: TrainState, key):
        """A rollout's carry: F start states drawn from the real buffer, all alive, the model buffer,
        the key and zero counts (stored, terminal, non-finite)."""
        k_start, key = jax.random.split(key)
        start = jax.random.randint(k_start, (mc.rollout_batch_size,), 0, jnp.maximum(ts.buffer.size, 1))
        zero = jnp.zeros((), jnp.int32)
        return (ts.buffer.data.obs[start], jnp.ones((mc.rollout_batch_size,), bool), ts.model_buffer, key,
                zero, zero, zero)

    def rollout_step(ts: TrainState, c):
        """One model step of all F samples (``rollout``'s loop body): the stochastic policy acts, each
        sample goes through one random elite, live samples are stored, terminated ones dropped."""
        obs, alive, mbuf, key, stored, terminal, bad = c
        key, k_act, k_model = jax.random.split(key, 3)
        act = sac.act(ts.agent, obs, k_act, config=sc)
        next_obs, reward = dynamics.step(ts.model, obs, act, k_model)
        finite = jnp.all(jnp.isfinite(next_obs), axis=-1) & jnp.isfinite(reward)
        term = env.termination_fn(next_obs)
        keep = alive & finite
        mbuf = buffers.add_masked(
            mbuf, Transition(obs=obs, act=act, reward=reward, next_obs=next_obs,
                             terminated=term.astype(jnp.float32)), keep)
        stored = stored + jnp.sum(keep)
        terminal = terminal + jnp.sum(keep & term)
        bad = bad + jnp.sum(alive & ~finite)
        alive = keep & ~term
        obs = jnp.where(alive[:, None], next_obs, obs)
        return obs, alive, mbuf, key, stored, terminal, bad

    def rollout(ts: TrainState, k, key):
        """k-step branched rollouts of the stochastic policy in the model from F real start states.

        Each step stores the transitions of the samples still alive, with ``terminated`` from the
        env's termination function on the predicted next state (MBPO stores a terminal transition,
        so that the critic learns that the episode ends there), and then drops the terminated
        samples: a sample that has terminated never enters the buffer again. A sample whose
        prediction is not finite is dropped too, and counted (the NaN guard's ``rollout`` phase).
        """
        carry = jax.lax.fori_loop(0, k, lambda i, c: rollout_step(ts, c), rollout_start(ts, key))
        _, _, mbuf, _, stored, terminal, bad = carry
        stats = dict(stored=stored.astype(jnp.float32), terminal=terminal.astype(jnp.float32))
        return ts.replace(model_buffer=mbuf), stats, bad == 0

    def adapt_samplers(ts: TrainState, window):
        """(sample_real, sample_sim): ``key -> [E, batch, in]`` standardized model inputs per member,
        from the real buffer and from the model pool (the newest ``window`` samples) respectively."""
        E, bs = dc.ensemble_size, ac.batch_size

        def inputs(b):
            x = dynamics.normalize(ts.model.normalizer, dynamics.model_inputs(b.obs, b.act))
            return x.reshape(E, bs, -1)

        def sample_real(k):
            return inputs(buffers.sample(ts.buffer, k, E * bs))

        def sample_sim(k):
            return inputs(sample_model_pool(ts, window, *jax.random.split(k), E * bs))

        return sample_real, sample_sim

    def adapt(ts: TrainState, steps, window, key):
        """G2 = ``steps`` adaptation iterations (``adaptation.adapt``) on per-member minibatches of real
        inputs (the real buffer) and simulated inputs (the newest ``window`` model samples, the pool
        SAC draws from), both standardized with the model's normalizer; the adapted extractor
        becomes the model's features."""
        state, (_, features), stats = adaptation.adapt(ts.adapt, ts.model.params, *adapt_samplers(ts, window),
                                                       steps, key, ac, variant)
        model = ts.model.replace(params=ts.model.params.replace(features=features))
        ok = _finite((features, state.critic))
        return ts.replace(model=model, adapt=state), stats, ok

    def recent_compounding_error(ts: TrainState):
        """AMPO's h-step compounding error on the last epoch's real data: the mean over
        ``compounding_windows`` evenly spaced h-step windows that lie within one episode (NaN if
        none does)."""
        h, W, buf = mc.compounding_horizon, mc.compounding_windows, ts.buffer
        span = jnp.minimum(buf.size, lc.epoch_length)
        first = buf.ptr - span  # the oldest transition of the span, as an unwrapped index
        offsets = (jnp.arange(W) * jnp.maximum(span - h, 0)) // max(W - 1, 1)
        idx = (first + offsets[:, None] + jnp.arange(h)) % buf.capacity  # [W, h]
        d = buf.data
        obs_traj = jnp.concatenate([d.obs[idx[:, :1]], d.next_obs[idx]], axis=1)  # [W, h + 1]
        chained = jnp.all(d.obs[idx[:, 1:]] == d.next_obs[idx[:, :-1]], axis=(1, 2))
        valid = chained & (jnp.sum(d.terminated[idx[:, :-1]], axis=1) == 0) & (span >= h)
        err = dynamics.compounding_error(ts.model, obs_traj, d.act[idx], h)  # [W]
        count = jnp.sum(valid)
        return jnp.where(count > 0, jnp.sum(jnp.where(valid, err, 0.0)) / jnp.maximum(count, 1), jnp.nan)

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

    def report(epoch_index, steps_done, phase):
        """Live progress: the host's ``progress(epoch, real steps done in the epoch, phase)``. Its
        arguments are unbatched, so it runs once for all seeds. It reads no training state, but its
        presence can change how XLA fuses the epoch and so the float rounding (``run.train``)."""
        jax.debug.callback(progress, epoch_index, steps_done, phase)

    def real_step(window, carry, _):
        ts, sums = carry
        key, k_act, k_update = jax.random.split(ts.key, 3)
        action = sac.act(ts.agent, ts.env_state.obs, k_act, config=sc)
        ts, done, ret, env_ok = env_step(ts.replace(key=key), action)
        agent, m = sac_updates(ts, window, k_update)
        sums = dict(
            sums,
            sac=sums["sac"] + m,
            episodes=sums["episodes"] + done,
            train_return=sums["train_return"] + jnp.where(done, ret, 0.0),
            env_ok=sums["env_ok"] & env_ok,
            sac_ok=sums["sac_ok"] & jnp.all(jnp.isfinite(m)),
        )
        return (ts.replace(agent=agent), sums), None

    def adaptation_switch(ts: TrainState, active, steps, window, key):
        """The adaptation phase if ``active`` (unbatched: a real branch under the seed vmap), else
        nothing, with NaN metrics and zero steps."""

        def off(ts):
            stats = {name: jnp.full((), jnp.nan) for name in ADAPT_METRICS}
            return ts, dict(stats, adapt_steps=jnp.zeros(())), jnp.asarray(True)

        return jax.lax.cond(active, lambda ts: adapt(ts, steps, window, key), off, ts)

    def trained_model(ts: TrainState, trained):
        """The model as the epoch's last training left it, before any adaptation: the one whose
        rollouts SAC learns from, so its compounding error is the one comparable with MBPO's."""
        if not adapt_phase:
            return ts
        return ts.replace(model=ts.model.replace(params=ts.model.params.replace(features=trained)))

    def epoch(ts: TrainState, epoch_index: jax.Array):
        k = schedule_value(mc.rollout_schedule, epoch_index) if model_based else jnp.zeros((), jnp.int32)
        window = model_window(config, k)
        if adapt_phase:
            active = epoch_index <= ac.stop_epoch if variant.stops else jnp.asarray(True)
            g2 = schedule_value(ac.schedule, epoch_index)

        def chunk(carry, c):
            ts, sums, trained = carry
            stats = {}
            if model_based:
                if progress is not None:
                    report(epoch_index, c * chunk_len, PHASE_MODEL)
                key, k_model, k_roll = jax.random.split(ts.key, 3)
                rows = real_rows(config, epoch_index, c * chunk_len)
                ts, model_stats, model_ok = train_model(ts.replace(key=key), k_model, rows)
                ts, roll_stats, roll_ok = rollout(ts, k, k_roll)
                stats = dict(**model_stats, **{f"rollout_{n}": v for n, v in roll_stats.items()})
                sums = dict(sums, model_ok=sums["model_ok"] & model_ok, rollout_ok=sums["rollout_ok"] & roll_ok)
            if adapt_phase:
                trained = ts.model.params.features  # the model the rollouts used
                # its own key stream: mbpo's monitoring critic leaves the training trajectory unchanged
                ts, adapt_stats, adapt_ok = adaptation_switch(ts, active, g2, window, jax.random.fold_in(k_roll, 1))
                stats.update({f"adapt_{n}": v for n, v in adapt_stats.items()})
                sums = dict(sums, adapt_ok=sums["adapt_ok"] & adapt_ok)
            if model_based and progress is not None:
                report(epoch_index, c * chunk_len, PHASE_SAC)
            (ts, sums), _ = jax.lax.scan(functools.partial(real_step, window), (ts, sums), None, chunk_len)
            return (ts, sums, trained), stats

        zero, yes = jnp.zeros(()), jnp.asarray(True)
        sums = dict(sac=jnp.zeros(len(SAC_METRICS)), episodes=zero, train_return=zero, env_ok=yes,
                    sac_ok=yes, model_ok=yes, rollout_ok=yes, adapt_ok=yes)
        trained = ts.model.params.features if adapt_phase else None
        (ts, sums, trained), chunk_stats = jax.lax.scan(chunk, (ts, sums, trained), jnp.arange(n_chunks))
        key, eval_key = jax.random.split(ts.key)
        returns = evaluate(ts.agent, eval_key)
        sac_means = sums["sac"] / lc.epoch_length
        ok = dict(env=sums["env_ok"], model=sums["model_ok"], rollout=sums["rollout_ok"], adapt=sums["adapt_ok"],
                  sac=sums["sac_ok"] & _finite((ts.agent.actor, ts.agent.critic, ts.agent.log_alpha)),
                  eval=jnp.all(jnp.isfinite(returns)))
        metrics = dict(
            eval_return=returns.mean(),
            eval_return_std=returns.std(),
            train_return=jnp.where(sums["episodes"] > 0, sums["train_return"] / sums["episodes"], jnp.nan),
            train_episodes=sums["episodes"],
            env_steps_total=ts.env_steps,
            **{f"sac_{name}": sac_means[i] for i, name in enumerate(SAC_METRICS)},
            **{f"nonfinite_{phase}": 1.0 - ok[phase].astype(jnp.float32) for phase in PHASES},
        )
        if model_based:
            stored = jnp.sum(chunk_stats["rollout_stored"])
            metrics.update(
                model_train_loss=chunk_stats["train_loss"][-1],
                model_val_loss=chunk_stats["val_loss"][-1],
                model_passes=jnp.mean(chunk_stats["passes"]),
                rollout_length=k.astype(jnp.float32),
                model_buffer_size=buffers.recent_size(ts.model_buffer, window).astype(jnp.float32),
                rollout_terminal_frac=jnp.sum(chunk_stats["rollout_terminal"]) / jnp.maximum(stored, 1.0),
                compounding_error=recent_compounding_error(trained_model(ts, trained)),
            )
        if adapt_phase:
            # the last adaptation of the epoch; adapt_steps counts the epoch's extractor steps
            metrics.update({name: chunk_stats[f"adapt_{name}"][-1] for name in ADAPT_METRICS})
            metrics["adapt_steps"] = jnp.sum(chunk_stats["adapt_adapt_steps"])
        return ts.replace(key=key), metrics

    parts = dict(env_step=env_step, sac_batch=sac_batch, sac_updates=sac_updates, train_model=train_model,
                 rollout=rollout, rollout_start=rollout_start, rollout_step=rollout_step, adapt=adapt,
                 adapt_samplers=adapt_samplers, evaluate=evaluate, compounding_error=recent_compounding_error)
    return Program(init=init, explore=explore, epoch=epoch, parts=parts)


def _nbytes(tree) -> int:
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree)))


def memory_estimate(config: Config, env: MjxEnv) -> dict:
    """Bytes one seed needs: its training state (from the shapes ``init`` returns, nothing allocated)
    and the largest temporaries of the epoch (model training's standardized copy of the real data,
    its [E, N] bootstrap and shuffle indices, a rollout step's F-row arrays)."""
    shapes = jax.eval_shape(make_train(config, env).init, jax.random.PRNGKey(0))
    per_seed = dict(real_buffer=_nbytes(shapes.buffer), model_buffer=_nbytes(shapes.model_buffer),
                    state=_nbytes(shapes))
    work = 0
    if config.model_based:
        n, d_in, d_out = replay_capacity(config), env.spec.obs_dim + env.spec.act_dim, 1 + env.spec.obs_dim
        work += 4 * n * (2 * (d_in + d_out) + 4 * config.model.ensemble_size)
        work += 4 * 8 * config.mbpo.rollout_batch_size * (2 * env.spec.obs_dim + env.spec.act_dim + 2)
    per_seed["working"] = work
    per_seed["total"] = per_seed["state"] + work
    return per_seed


def available_memory() -> tuple[int, str]:
    """(bytes, what) the run may use: the accelerator's memory limit, or the host's available RAM."""
    device = jax.devices()[0]
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        if "bytes_limit" in stats:
            return int(stats["bytes_limit"]), f"{device.device_kind} memory"
    try:
        with open("/proc/meminfo") as f:
            info = dict(line.split(":", 1) for line in f)
        return int(info["MemAvailable"].split()[0]) * 1024, "available host memory"
    except (OSError, KeyError, ValueError):
        import os

        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "host memory"


def seed_keys(base_seed: int, num_seeds: int) -> jax.Array:
    """Seed i of a run uses PRNGKey(base_seed + i): a 2-seed run's seed 1 is a 1-seed run of seed + 1."""
    return jnp.stack([jax.random.PRNGKey(base_seed + i) for i in range(num_seeds)])


class Trainer:
    """The host side: the vmapped-over-seeds, jitted-once functions of one run."""

    def __init__(self, config: Config, env: MjxEnv, progress: Optional[Callable] = None):
        self.config = config
        init, explore, epoch, _ = make_train(config, env, progress)
        self.init = jax.jit(jax.vmap(init))
        self.explore = jax.jit(jax.vmap(explore), donate_argnums=0)
        self.epoch = jax.jit(jax.vmap(epoch, in_axes=(0, None)), donate_argnums=0)

    def start(self) -> Any:
        ts = self.init(seed_keys(self.config.seed, self.config.seeds))
        return self.explore(ts)

    def state_shapes(self) -> Any:
        """The shapes and dtypes of ``start()``'s state, computed without running it."""
        return jax.eval_shape(self.start)

    def run_epoch(self, ts, epoch_index: int):
        return self.epoch(ts, jnp.asarray(epoch_index, jnp.int32))
