"""The planning learner (pets): no policy, the dynamics ensemble trained at every chunk's start and
a CEM plan through it (``planner``) at every real step, its first action executed; no rollouts, no
model pool."""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from ampo_jax import algorithms, dynamics, model_phase, planner, rundir
from ampo_jax.config import Config
from ampo_jax.envs import MjxEnv
from ampo_jax.learners.base import EpochIndex, Learner, Pieces, RunState, env_rate, extend, real_rows, PHASE_MODEL
from ampo_jax.rundir import BASE_COLUMNS, MODEL_METRICS, PLAN_METRICS, PLAN_REWARD_COLUMN, ROLLOUT_METRICS


class PlanningState(RunState):
    """The dynamics model and the planner's warm start for the next real step ([H, act_dim])."""

    model: dynamics.ModelState
    plan: jax.Array


class Steps(NamedTuple):
    """env_step(ts, action) -> (ts, done, return so far, finite); plan_step(ts) -> (ts, done, return
    so far, finite, action, plan metrics [len(PLAN_METRICS)]): a real step with the planner's action."""

    env_step: Callable
    plan_step: Callable


class Components(NamedTuple):
    model: model_phase.ModelPhase
    plan: Callable  # (model, obs, warm, key) -> (action, warm, metrics)


def make(config: Config, env: MjxEnv, env_step: Callable) -> Pieces:
    act_dim = env.spec.act_dim
    model = model_phase.make_model_phase(config.model, config.mbpo, config.loop.epoch_length, env, None)
    plan = planner.make_plan(config.planner, env, config.model.num_elites)
    fresh = lambda: planner.initial_plan(config.planner, act_dim)  # noqa: E731
    chunks = algorithms.chunks_per_epoch(config)
    chunk_len = config.loop.epoch_length // chunks

    def init(base: RunState, agent_key, model_key) -> PlanningState:
        return extend(base, PlanningState, model=dynamics.init(model_key, env.spec.obs_dim, act_dim, config.model),
                      plan=fresh())

    def before(ts: PlanningState, sched: EpochIndex, c, aux):
        key, k_model, _ = jax.random.split(ts.key, 3)
        trained, stats, model_ok = model.train(ts.model, ts.buffer, real_rows(config, sched.epoch, c * chunk_len),
                                               k_model)
        return ts.replace(key=key, model=trained), aux, dict(stats), dict(model_ok=model_ok)

    def act(ts: PlanningState, sched):
        key, k_plan = jax.random.split(ts.key)
        action, warm, m = plan(ts.model, ts.env_state.obs, ts.plan, k_plan)
        return ts.replace(key=key), action, (action, warm, jnp.stack([m[name] for name in PLAN_METRICS]))

    def learn(ts: PlanningState, done, carry, sched):
        """A new episode starts from a fresh warm start."""
        action, warm, m = carry
        return ts.replace(plan=jnp.where(done, fresh(), warm)), dict(plan=m, plan_ok=jnp.all(jnp.isfinite(action)))

    def plan_step(ts: PlanningState):
        ts, action, carry = act(ts, None)
        ts, done, ret, env_ok = env_step(ts, action)
        ts, sums = learn(ts, done, carry, None)
        return ts, done, ret, env_ok, action, sums["plan"]

    yes = jnp.asarray(True)
    sums0 = dict(plan=jnp.zeros(len(PLAN_METRICS)), plan_ok=yes, model_ok=yes)

    def metrics(ts: PlanningState, sums, stats, aux, sched):
        means = sums["plan"] / config.loop.epoch_length
        out = {name: means[i] for i, name in enumerate(PLAN_METRICS)}
        out[PLAN_REWARD_COLUMN] = jnp.float32(config.planner.reward == "known")
        out.update(model_phase.epoch_metrics(stats, None, None, None, rollouts=False),
                   compounding_error=model.compounding_error(ts.model, ts.buffer))
        return out, dict(model=sums["model_ok"], plan=sums["plan_ok"])

    memory = lambda n: jnp.stack([fresh()] * n)  # noqa: E731  each eval episode with its own warm start
    return Pieces(init=init, chunks=chunks, schedule=EpochIndex, act=act, learn=learn, sums0=sums0,
                  metrics=metrics, policy=(planner.batched(plan), memory), policy_state=lambda ts: ts.model,
                  steps=Steps(env_step, plan_step), components=Components(model, plan), before=before)


def columns(cfg: Config) -> tuple:
    """The planner's per-step means and reward column, then the model's but the rollout ones."""
    return BASE_COLUMNS + PLAN_METRICS + (PLAN_REWARD_COLUMN,) + tuple(m for m in MODEL_METRICS if m not in ROLLOUT_METRICS)


def working_bytes(cfg: Config, env: MjxEnv, shapes) -> dict:
    """The particle buffers of the evaluation's episodes planned at once."""
    work = planner.working_bytes(cfg.planner, cfg.model, env.spec.obs_dim, env.spec.act_dim,
                                 max(1, cfg.loop.eval_episodes))
    return dict(working=work, buffers={"planner buffers": work})


def seconds(cfg: Config, obs_dim: int, act_dim: int, epochs: int, r: dict) -> float:
    """A plan per real step, and per step of every eval episode."""
    lc = cfg.loop
    plan_s = planner.flops_per_step(cfg.planner, cfg.model, obs_dim, act_dim) / (r["planner_gflops"] * 1e9)
    return epochs * (lc.epoch_length * (1.0 / env_rate(cfg, r) + plan_s) + lc.eval_max_steps * lc.eval_episodes * plan_s)


def cost_line(cfg: Config, env: MjxEnv, epoch_s: float) -> str:
    """Member forward passes and FLOPs per real step, and a rough time per epoch (its real steps and
    its evaluation episodes each plan at every step) on 2 CPU cores."""
    p = cfg.planner
    flops = planner.flops_per_step(p, cfg.model, env.spec.obs_dim, env.spec.act_dim)
    return (f"planner: ({p.iterations} x {p.population} + 1) sequences x {p.particles} particles x {p.horizon} "
            f"steps = {planner.forward_passes(p):,} member forward passes ({flops / 1e9:.2g} GFLOP) per real step; "
            f"{cfg.loop.epoch_length} real steps and {cfg.loop.eval_episodes} eval episodes of up to "
            f"{cfg.loop.eval_max_steps} steps per epoch: about {rundir.format_duration(epoch_s)} "
            f"per epoch for {cfg.seeds} seed(s) on 2 CPU cores (a rough estimate)")


LEARNER = Learner(make=make, columns=columns, working_bytes=working_bytes,
                  memory_hint="planner.population=..., loop.eval_episodes", seconds=seconds, cost_line=cost_line,
                  doing=lambda cfg, phase: "model training" if phase == PHASE_MODEL else "env steps, planning")
