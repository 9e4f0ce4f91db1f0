"""The stages learner (slbo): an epoch is one SLBO stage (``slbo``): ``loop.epoch_length`` real
steps with the policy and OU noise, then ``slbo.iterations`` rounds of ``slbo.model_steps``
multi-step-loss Adam steps on all real data and ``slbo.policy_updates`` TRPO updates on virtual
rollouts from fresh start states. Progress points: the collection's start (PHASE_REAL) and the
rounds' (PHASE_MODEL)."""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from ampo_jax import dynamics, model_phase, model_training, rundir, slbo
from ampo_jax.config import Config
from ampo_jax.envs import MjxEnv
from ampo_jax.learners.base import EpochIndex, Learner, Pieces, RunState, env_rate, extend, real_rows, PHASE_MODEL
from ampo_jax.model_phase import finite
from ampo_jax.rundir import BASE_COLUMNS, STAGE_MODEL_METRICS, TRPO_METRICS


class StageState(RunState):
    """The dynamics model and SLBO's policy, value and OU noise."""

    model: dynamics.ModelState
    slbo: slbo.SLBOState


class Steps(NamedTuple):
    env_step: Callable


class Components(NamedTuple):
    model: model_phase.ModelPhase


def make(config: Config, env: MjxEnv, env_step: Callable) -> Pieces:
    sc, tc, lc = config.slbo, config.trpo, config.loop
    model = model_phase.make_model_phase(config.model, config.mbpo, config.loop.epoch_length, env, None)

    def init(base: RunState, agent_key, model_key) -> StageState:
        obs_dim, act_dim = env.spec.obs_dim, env.spec.act_dim
        return extend(base, StageState, model=dynamics.init(model_key, obs_dim, act_dim, config.model),
                      slbo=slbo.init(agent_key, obs_dim, act_dim, tc))

    def act(ts: StageState, sched):
        key, k_act = jax.random.split(ts.key)
        action, ou = slbo.explore_action(ts.slbo, ts.env_state.obs, k_act, sc)
        return ts.replace(key=key, slbo=ts.slbo.replace(ou=ou)), action, None

    def after(ts: StageState, sched: EpochIndex, aux):
        """The stage's rounds of model steps and TRPO updates, after its real steps."""
        rows = real_rows(config, sched.epoch, lc.epoch_length)
        key, k_starts, k_prepare, k_rounds = jax.random.split(ts.key, 4)
        starts = jax.vmap(env.reset)(jax.random.split(k_starts, sc.start_states)).obs  # [S, obs_dim]
        data = model_training.prepare(ts.buffer.data, rows, model_training.training_keys(k_prepare)[0], config.model)
        entropy_coef = slbo.entropy_coefficient(sched.epoch, sc, tc)

        def update(carry, k):
            state, model_state = carry
            state, stats, ok = slbo.policy_update(model_state, state, starts, env.termination_fn, entropy_coef, k, sc, tc)
            return (state, model_state), (jnp.stack([stats[name] for name in TRPO_METRICS]), ok)

        def round_(carry, k):
            model_state, state = carry
            k_model, k_policy = jax.random.split(k)
            model_state, model_stats = model_training.steps_on(model_state, data, sc.model_steps, k_model, config.model)
            state = slbo.with_model_statistics(state, model_state)
            (state, _), (stats, ok) = jax.lax.scan(update, (state, model_state), jax.random.split(k_policy, sc.policy_updates))
            return (model_state, state), (model_stats, stats.mean(axis=0), jnp.all(ok))

        (model_state, state), (model_stats, stats, rollout_ok) = jax.lax.scan(
            round_, (ts.model, ts.slbo), jax.random.split(k_rounds, sc.iterations))
        train_loss = (model_stats["multistep_loss"][-1] if config.model.multistep
                      else jnp.mean(model_stats["train_nll"][-1][model_state.elites]))
        out = dict(train_loss=train_loss, val_loss=model_stats["elite_holdout_mse"][-1],
                   train_mse=model_stats["elite_train_mse"][-1], trpo=stats.mean(axis=0),
                   rollout_ok=jnp.all(rollout_ok))
        return ts.replace(key=key, model=model_state, slbo=state), aux, out, {}

    def metrics(ts: StageState, sums, stats, aux, sched):
        last = {name: value[-1] for name, value in stats.items()}  # the epoch is one chunk
        trpo_means = last["trpo"]
        ok = dict(model=finite((ts.model.params, last["val_loss"])), rollout=last["rollout_ok"],
                  trpo=finite((ts.slbo.trpo, trpo_means)))
        out = dict(model_train_loss=last["train_loss"], model_val_loss=last["val_loss"],
                   model_train_mse=last["train_mse"], compounding_error=model.compounding_error(ts.model, ts.buffer),
                   **{f"trpo_{name}": trpo_means[i] for i, name in enumerate(TRPO_METRICS)})
        return out, ok

    return Pieces(init=init, chunks=1, schedule=EpochIndex, act=act, learn=lambda ts, done, carry, sched: (ts, {}),
                  sums0={}, metrics=metrics, policy=(slbo.act_deterministic, None),
                  policy_state=lambda ts: ts.slbo, steps=Steps(env_step), components=Components(model), after=after)


def columns(cfg: Config) -> tuple:
    """TRPO's means over the stage's updates, then the model's losses and compounding error."""
    return BASE_COLUMNS + tuple(f"trpo_{m}" for m in TRPO_METRICS) + STAGE_MODEL_METRICS


def seconds(cfg: Config, obs_dim: int, act_dim: int, epochs: int, r: dict) -> float:
    """Real steps, then the stage's model steps, virtual rollouts and TRPO updates."""
    f = slbo.flops_per_stage(cfg.slbo, cfg.trpo, cfg.model, obs_dim, act_dim)
    return epochs * (cfg.loop.epoch_length / env_rate(cfg, r) + (f["model"] + f["rollouts"]) / (r["model_gflops"] * 1e9)
                     + f["trpo"] / (r["sac_gflops"] * 1e9))


def _gflop(flops: float) -> str:
    g = flops / 1e9
    return f"{g:,.0f}" if g >= 100 else f"{g:.3g}"


def cost_line(cfg: Config, env: MjxEnv, epoch_s: float) -> str:
    """A stage's real steps, model steps, virtual rollout steps and TRPO updates, their FLOPs, and a
    rough time per stage on 2 CPU cores."""
    s, m = cfg.slbo, cfg.model
    f = slbo.flops_per_stage(s, cfg.trpo, m, env.spec.obs_dim, env.spec.act_dim)
    return (f"slbo: a stage is {cfg.loop.epoch_length:,} real steps, then {s.iterations} rounds of {s.model_steps} model "
            f"steps ({m.batch_size} windows of {m.multistep_h}) and {s.policy_updates} TRPO updates on "
            f"{s.virtual_envs} x {s.rollout_steps} virtual steps: {slbo.rollout_passes(s):,} virtual steps and "
            f"{' + '.join(_gflop(f[part]) for part in ('model', 'rollouts', 'trpo'))} GFLOP (model training, "
            f"rollouts, TRPO) per stage; about {rundir.format_duration(epoch_s)} per stage for "
            f"{cfg.seeds} seed(s) on 2 CPU cores (a rough estimate)")


LEARNER = Learner(make=make, columns=columns, working_bytes=lambda cfg, env, shapes: dict(working=0, buffers={}),
                  memory_hint="slbo.virtual_envs", seconds=seconds, cost_line=cost_line,
                  doing=lambda cfg, phase: ("model steps, TRPO on model rollouts" if phase == PHASE_MODEL
                                            else "env steps, policy + OU noise"))
