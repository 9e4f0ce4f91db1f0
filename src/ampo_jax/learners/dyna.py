"""The Dyna learner: a SAC agent learning from real data and, model-based, from branched model
rollouts (sac, mbpo and the AMPO variants).

A chunk of a model-based epoch starts with the model phase (``model_phase``: train the ensemble on
all real data, roll the policy out for k = ``algorithms.rollout_length`` steps into the model
buffer), then the adaptation phase if the epoch has one (``adaptation``: a ``lax.cond`` on the
unbatched epoch index, G2 = ``algorithms.adapt_steps`` a traced loop count). Each real step is
followed by G3 = ``loop.updates_per_step`` SAC updates on batches of ``real_ratio`` real and the
rest model data (all real for SAC).
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from ampo_jax import adaptation, algorithms, buffers, dynamics, model_phase, sac
from ampo_jax.buffers import Transition
from ampo_jax.config import Config
from ampo_jax.envs import MjxEnv
from ampo_jax.learners.base import Learner, Pieces, RunState, env_rate, extend, mlp_params, nbytes, \
    real_rows, transition_example, PHASE_MODEL
from ampo_jax.model_phase import finite
from ampo_jax.rundir import ADAPT_METRICS, METRIC_COLUMNS, MODEL_METRICS, SAC_METRICS


class DynaState(RunState):
    """A SAC agent's run: the agent, and model-based, the dynamics model, the model buffer and an
    adaptation phase's critic and optimizer states (None where the algorithm has none)."""

    agent: sac.SACState
    model: Optional[dynamics.ModelState] = None
    model_buffer: Optional[buffers.BufferState] = None  # model rollouts
    adapt: Optional[adaptation.AdaptState] = None


class Steps(NamedTuple):
    """The learner's single steps over a ``DynaState`` (benchmarks and tests drive them one by one).

    env_step(ts, action) -> (ts, done, episode return so far, finite); sac_batch(ts, window, key) ->
    Transition; sac_updates(ts, window, key) -> (agent, mean metrics [len(SAC_METRICS)]);
    adapt(ts, steps, window, key) -> (ts, metrics, finite)."""

    env_step: Callable
    sac_batch: Callable
    sac_updates: Callable
    adapt: Optional[Callable]


class Components(NamedTuple):
    agent: sac.Agent
    model: Optional[model_phase.ModelPhase]
    adaptation: Optional[adaptation.Adaptation]


class Schedule(NamedTuple):
    """An epoch's k, the pool's window, whether adaptation runs, its G2 (``algorithms``) and the
    epoch's index."""

    k: jax.Array
    window: jax.Array
    active: jax.Array
    g2: jax.Array
    epoch: jax.Array


def make(config: Config, env: MjxEnv, env_step: Callable) -> Pieces:
    obs_dim, act_dim = env.spec.obs_dim, env.spec.act_dim
    row = algorithms.get(config.algo)
    agent = sac.make_agent(config.sac, obs_dim, act_dim)
    model = (model_phase.make_model_phase(config.model, config.mbpo, config.loop.epoch_length, env, agent)
             if row.model_based else None)
    variant = algorithms.adaptation_variant(config)
    adapter = (adaptation.make_adaptation(config.adapt, variant, config.model.weight_decays)
               if variant is not None else None)
    sac_batch, sac_updates = _sac_steps(config, agent, model)
    adapt = _adapt_step(config, model, adapter) if adapter is not None else None
    per_member = not isinstance(config.adapt.stop_epoch, int)  # a vmapped study's traced stop epoch
    rollouts = row.rollouts

    def init(base: RunState, agent_key, model_key) -> DynaState:
        ts = extend(base, DynaState, agent=agent.init(agent_key))
        if model is not None:
            ts = ts.replace(model=dynamics.init(model_key, obs_dim, act_dim, config.model))
        if rollouts:
            ts = ts.replace(model_buffer=buffers.init(algorithms.model_buffer_capacity(config),
                                                      transition_example(obs_dim, act_dim)))
        if adapter is not None:
            ts = ts.replace(adapt=adapter.init(jax.random.fold_in(model_key, 1), ts.model.params))
        return ts

    def schedule(epoch_index) -> Schedule:
        k = algorithms.rollout_length(config, epoch_index)
        return Schedule(k, algorithms.model_window(config, k), algorithms.adapting(config, epoch_index),
                        algorithms.adapt_steps(config, epoch_index), epoch_index)

    chunk_len = config.loop.epoch_length // algorithms.chunks_per_epoch(config)

    def before(ts: DynaState, plan: Schedule, c, trained):
        """The model phase (train, roll out), then the adaptation phase; ``trained``: the parameters
        the rollouts used, before any adaptation."""
        key, k_model, k_roll = jax.random.split(ts.key, 3)
        trained_model, stats, model_ok = model.train(ts.model, ts.buffer, real_rows(config, plan.epoch, c * chunk_len),
                                                     k_model)
        ts = ts.replace(key=key, model=trained_model)
        stats, sums = dict(stats), dict(model_ok=model_ok)
        if rollouts:
            mbuf, roll_stats, roll_ok = model.rollout(ts.model, ts.agent, ts.buffer, ts.model_buffer, plan.k, k_roll)
            ts = ts.replace(model_buffer=mbuf)
            stats.update({f"rollout_{n}": v for n, v in roll_stats.items()})
            sums["rollout_ok"] = roll_ok
        if adapt is not None:
            trained = ts.model.params  # the model the rollouts used
            # its own key stream: mbpo's monitoring critic leaves the training trajectory unchanged
            ts, adapt_stats, adapt_ok = adaptation_switch(adapt, ts, plan.active, plan.g2, plan.window,
                                                          jax.random.fold_in(k_roll, 1), per_member)
            stats.update({f"adapt_{n}": v for n, v in adapt_stats.items()})
            sums["adapt_ok"] = adapt_ok
        return ts, trained, stats, sums

    def act(ts: DynaState, plan):
        key, k_act, k_update = jax.random.split(ts.key, 3)
        return ts.replace(key=key), agent.act(ts.agent, ts.env_state.obs, k_act), k_update

    def learn(ts: DynaState, done, k_update, plan):
        """G3 SAC updates after the real step."""
        agent_state, m = sac_updates(ts, plan.window, k_update)
        return ts.replace(agent=agent_state), dict(sac=m, sac_ok=jnp.all(jnp.isfinite(m)))

    yes = jnp.asarray(True)
    sums0 = dict(sac=jnp.zeros(len(SAC_METRICS)), sac_ok=yes, model_ok=yes, rollout_ok=yes, adapt_ok=yes)

    def metrics(ts: DynaState, sums, stats, trained, plan):
        sac_means = sums["sac"] / config.loop.epoch_length
        out = {f"sac_{name}": sac_means[i] for i, name in enumerate(SAC_METRICS)}
        ok = dict(model=sums["model_ok"], rollout=sums["rollout_ok"], adapt=sums["adapt_ok"],
                  sac=sums["sac_ok"] & finite((ts.agent.actor, ts.agent.critic, ts.agent.log_alpha)))
        if model is not None:
            # the compounding error of the model as the epoch's last training left it, before any
            # adaptation: the one whose rollouts SAC learned from, comparable with MBPO's
            trained_model = ts.model if adapt is None else ts.model.replace(params=trained)
            out.update(model_phase.epoch_metrics(stats, plan.k, ts.model_buffer, plan.window, rollouts),
                       compounding_error=model.compounding_error(trained_model, ts.buffer))
        if adapt is not None:
            # the last adaptation of the epoch; adapt_steps counts the epoch's extractor steps
            out.update({name: stats[f"adapt_{name}"][-1] for name in ADAPT_METRICS})
            out["adapt_steps"] = jnp.sum(stats["adapt_adapt_steps"])
        return out, ok

    return Pieces(
        init=init, chunks=algorithms.chunks_per_epoch(config), schedule=schedule, act=act,
        learn=learn, sums0=sums0, metrics=metrics, policy=(agent.act_deterministic, None),
        policy_state=lambda ts: ts.agent, steps=Steps(env_step, sac_batch, sac_updates, adapt),
        components=Components(agent, model, adapter), before=before if model is not None else None,
        aux0=lambda ts: ts.model.params if adapt is not None else None)


def _sac_steps(config: Config, agent: sac.Agent, model: Optional[model_phase.ModelPhase]):
    """(sac_batch, sac_updates): the mixed minibatch and the G3 updates after a real step."""
    n_real = algorithms.real_batch_size(config)
    n_model = config.sac.batch_size - n_real

    def sac_batch(ts: DynaState, window, key) -> Transition:
        """A SAC minibatch: ``n_real`` real transitions, then ``n_model`` from the model pool."""
        k_real, k_model, k_fill = jax.random.split(key, 3)
        parts = []
        if n_real:
            parts.append(buffers.sample(ts.buffer, k_real, n_real))
        if n_model:
            parts.append(model.sample_pool(ts.buffer, ts.model_buffer, window, k_model, k_fill, n_model))
        return jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)

    def sac_updates(ts: DynaState, window, key):
        """G3 updates; returns the agent and the mean of each metric over them."""

        def body(agent_state, k):
            k_sample, k_update = jax.random.split(k)
            agent_state, m = agent.update(agent_state, sac_batch(ts, window, k_sample), k_update)
            return agent_state, jnp.stack([m[name] for name in SAC_METRICS])

        agent_state, m = jax.lax.scan(body, ts.agent, jax.random.split(key, config.loop.updates_per_step))
        return agent_state, m.mean(axis=0)

    return sac_batch, sac_updates


def _adapt_step(config: Config, model: model_phase.ModelPhase, adapter: adaptation.Adaptation):
    def adapt(ts: DynaState, steps, window, key):
        """G2 = ``steps`` adaptation iterations on per-member minibatches of real inputs and of the
        model pool's inputs (``ModelPhase.input_samplers``); the adapted extractor becomes the model's
        features (and, for ampo-mmd's weight decay, the adapted copy's decoder its decoder)."""
        samplers = model.input_samplers(ts.model, ts.buffer, ts.model_buffer, window, config.adapt.batch_size)
        state, (_, features), decoder, stats = adapter.adapt(ts.adapt, ts.model.params, *samplers, steps, key)
        new_model = ts.model.replace(params=ts.model.params.replace(features=features, decoder=decoder))
        return ts.replace(model=new_model, adapt=state), stats, finite((features, decoder, state.critic))

    return adapt


def adaptation_switch(adapt: Callable, ts: DynaState, active, steps, window, key, per_member: bool = False):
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


# ----------------------------------------------------------------------------------------------
# What the host asks of the learner
# ----------------------------------------------------------------------------------------------


def columns(cfg: Config) -> tuple:
    """The SAC columns, then the model's for a model-based algorithm, then the adaptation phase's for
    an epoch that has one."""
    return METRIC_COLUMNS + (MODEL_METRICS if cfg.model_based else ()) + (ADAPT_METRICS if cfg.adaptation_phase else ())


def working_bytes(cfg: Config, env: MjxEnv, shapes) -> dict:
    """A rollout step's F-row arrays; the model buffer."""
    if not algorithms.get(cfg.algo).rollouts:
        return dict(working=0, buffers={})
    work = 4 * 8 * cfg.mbpo.rollout_batch_size * (2 * env.spec.obs_dim + env.spec.act_dim + 2)
    return dict(working=work, buffers={"model buffer": nbytes(shapes.model_buffer)})


def seconds(cfg: Config, obs_dim: int, act_dim: int, epochs: int, r: dict) -> float:
    """Real steps and SAC updates; model-based: model training at 30 passes (hopper's measured 16-92,
    capped by model.max_passes), the rollouts, and the adaptation at its measured iteration time."""
    row = algorithms.get(cfg.algo)
    lc = cfg.loop
    per_epoch = lc.epoch_length * (1.0 / env_rate(cfg, r) + lc.updates_per_step * sac.flops_per_update(
        obs_dim, act_dim, cfg.sac) / (r["sac_gflops"] * 1e9))
    total = per_epoch * epochs
    if row.model_based:
        d_in, d_out = obs_dim + act_dim, 2 * (obs_dim + 1)
        model = mlp_params((d_in, *cfg.model.hidden_sizes, d_out))
        policy = mlp_params((obs_dim, *cfg.sac.hidden_sizes, 2 * act_dim)) if row.rollouts else 0
        chunks = algorithms.chunks_per_epoch(cfg)
        mean_rows = lc.init_steps + lc.epoch_length * epochs / 2
        train = min(cfg.model.max_passes, 30) * mean_rows * cfg.model.ensemble_size * 6 * model
        ks = [algorithms.rollout_length(cfg, e) for e in range(epochs)]
        rollouts = cfg.mbpo.rollout_batch_size * sum(ks) * 2 * (model + policy)
        total += (train * epochs + rollouts) * chunks / (r["model_gflops"] * 1e9)
        steps = sum(algorithms.adapt_steps(cfg, e) for e in range(epochs) if algorithms.adapting(cfg, e))
        if steps:
            measured = r["adapt_iter_sizes"]  # hopper's, where adapt_iter_s_hopper was measured
            scale = (cfg.adapt.batch_size / measured["batch"]) * (cfg.model.ensemble_size / measured["members"]) * (
                mlp_params((d_in, *cfg.model.hidden_sizes)) / mlp_params((measured["in_dim"], *measured["hidden"])))
            total += steps * chunks * r["adapt_iter_s_hopper"] * scale
    return total


def doing(cfg: Config, phase: int) -> str:
    if phase != PHASE_MODEL:
        return "env steps, SAC updates"
    critic = ", adaptation" if cfg.adapts else ", W1 critic" if cfg.adaptation_phase else ""
    return "model training, rollouts" + critic


LEARNER = Learner(make=make, columns=columns, working_bytes=working_bytes, memory_hint="mbpo.rollout_batch_size",
                  seconds=seconds, cost_line=lambda cfg, env, epoch_s: None, doing=doing)
