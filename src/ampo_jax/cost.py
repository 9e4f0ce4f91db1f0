"""What a run costs before it runs: the memory one seed's state takes and what the machine holds
(``memory``, ``available_memory``), and a rough wall-clock time (``seconds``, the cost lines of the
planner and of SLBO's stages) from FLOP counts at rates measured on a 2-core CPU (``rates``: the
``cost_rates.toml`` beside this module, each rate with its date, machine and source). ``ampo
train`` prints the memory and the cost lines and refuses a run that cannot fit; ``ampo sweep``
plans with both.
"""

from __future__ import annotations

import os
import tomllib
from importlib import resources
from typing import Optional

import jax

from ampo_jax import algorithms, planner, rundir, sac, slbo
from ampo_jax.config import Config
from ampo_jax.envs import MjxEnv
from ampo_jax.loop import make_train

RATES_FILE = "cost_rates.toml"


def nbytes(tree) -> int:
    """Bytes of a pytree's arrays (or ``jax.ShapeDtypeStruct`` leaves)."""
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree)))


def memory(config: Config, env: MjxEnv) -> dict:
    """Bytes one seed needs: its training state (from the shapes ``init`` returns, nothing allocated)
    and the largest temporaries of the epoch (model training's standardized copy of the real data,
    its [E, N] bootstrap and shuffle indices, a rollout step's F-row arrays, or the planner's particle
    buffers: ``planner_buffers``, of the evaluation's episodes planned at once)."""
    shapes = jax.eval_shape(make_train(config, env).init, jax.random.PRNGKey(0))
    per_seed = dict(real_buffer=nbytes(shapes.buffer), model_buffer=nbytes(shapes.model_buffer),
                    state=nbytes(shapes))
    work = 0
    if algorithms.get(config.algo).model_based:
        n = algorithms.replay_capacity(config)
        d_in, d_out = env.spec.obs_dim + env.spec.act_dim, 1 + env.spec.obs_dim
        work += 4 * n * (2 * (d_in + d_out) + 4 * config.model.ensemble_size)
    if algorithms.get(config.algo).rollouts:
        work += 4 * 8 * config.mbpo.rollout_batch_size * (2 * env.spec.obs_dim + env.spec.act_dim + 2)
    per_seed["planner_buffers"] = 0
    if algorithms.get(config.algo).planner:
        per_seed["planner_buffers"] = planner.working_bytes(config.planner, config.model, env.spec.obs_dim,
                                                            env.spec.act_dim, max(1, config.loop.eval_episodes))
        work += per_seed["planner_buffers"]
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
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "host memory"


def rates() -> dict:
    """The parsed ``cost_rates.toml`` (a fresh dict each call)."""
    with resources.files(__package__).joinpath(RATES_FILE).open("rb") as f:
        return tomllib.load(f)


def _mlp_params(sizes) -> int:
    return sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))


def seconds(cfg: Config, obs_dim: int, act_dim: int, epochs: Optional[int] = None, points: int = 1) -> float:
    """A rough (about 2x either way) wall-clock estimate of ``epochs`` epochs of ``cfg`` on a
    2-core CPU, from FLOP counts at the ``rates()``, plus a compile. Model training is counted at 30
    passes (hopper's measured 16-92, capped by model.max_passes). ``points``: a vmapped study's
    values, each costing as much as a cell of its own but for the one compile they share."""
    r = rates()
    env_rate = r["env_steps_per_s" if cfg.env_model == "fast" else "gym_env_steps_per_s"][cfg.env]
    epochs = cfg.epochs if epochs is None else epochs
    lc, seeds = cfg.loop, cfg.seeds
    row = algorithms.get(cfg.algo)
    if row.stages:  # real steps, then the stage's model steps, virtual rollouts and TRPO updates
        f = slbo.flops_per_stage(cfg.slbo, cfg.trpo, cfg.model, obs_dim, act_dim)
        per_epoch = (lc.epoch_length / env_rate + (f["model"] + f["rollouts"]) / (r["model_gflops"] * 1e9)
                     + f["trpo"] / (r["sac_gflops"] * 1e9))
    elif row.planner:  # a plan per real step, and per step of every eval episode
        plan_s = planner.flops_per_step(cfg.planner, cfg.model, obs_dim, act_dim) / (r["planner_gflops"] * 1e9)
        per_epoch = lc.epoch_length * (1.0 / env_rate + plan_s) + lc.eval_max_steps * lc.eval_episodes * plan_s
    else:
        per_epoch = lc.epoch_length * (1.0 / env_rate + lc.updates_per_step * sac.flops_per_update(
            obs_dim, act_dim, cfg.sac) / (r["sac_gflops"] * 1e9))
    per_epoch += lc.eval_max_steps * lc.eval_episodes ** 0.5 / env_rate
    total = per_epoch * epochs
    if row.model_based and not row.stages:
        d_in, d_out = obs_dim + act_dim, 2 * (obs_dim + 1)
        model = _mlp_params((d_in, *cfg.model.hidden_sizes, d_out))
        policy = _mlp_params((obs_dim, *cfg.sac.hidden_sizes, 2 * act_dim)) if row.rollouts else 0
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
                _mlp_params((d_in, *cfg.model.hidden_sizes)) / _mlp_params((measured["in_dim"], *measured["hidden"])))
            total += steps * chunks * r["adapt_iter_s_hopper"] * scale
    return r["compile_s"] + total * seeds * points


def epoch_seconds(cfg: Config, env: MjxEnv) -> float:
    """``seconds`` of one epoch of ``cfg``, without its compile."""
    return seconds(cfg, env.spec.obs_dim, env.spec.act_dim, 1) - rates()["compile_s"]


def planner_line(cfg: Config, env: MjxEnv) -> str:
    """The planner's cost line: member forward passes and FLOPs per real step, and a rough time per
    epoch (its real steps and its evaluation episodes each plan at every step) on 2 CPU cores."""
    p = cfg.planner
    flops = planner.flops_per_step(p, cfg.model, env.spec.obs_dim, env.spec.act_dim)
    return (f"planner: ({p.iterations} x {p.population} + 1) sequences x {p.particles} particles x {p.horizon} "
            f"steps = {planner.forward_passes(p):,} member forward passes ({flops / 1e9:.2g} GFLOP) per real step; "
            f"{cfg.loop.epoch_length} real steps and {cfg.loop.eval_episodes} eval episodes of up to "
            f"{cfg.loop.eval_max_steps} steps per epoch: about {rundir.format_duration(epoch_seconds(cfg, env))} "
            f"per epoch for {cfg.seeds} seed(s) on 2 CPU cores (a rough estimate)")


def _gflop(flops: float) -> str:
    g = flops / 1e9
    return f"{g:,.0f}" if g >= 100 else f"{g:.3g}"


def stage_line(cfg: Config, env: MjxEnv) -> str:
    """SLBO's cost line: a stage's real steps, model steps, virtual rollout steps and TRPO updates,
    their FLOPs, and a rough time per stage on 2 CPU cores."""
    s, m = cfg.slbo, cfg.model
    f = slbo.flops_per_stage(s, cfg.trpo, m, env.spec.obs_dim, env.spec.act_dim)
    return (f"slbo: a stage is {cfg.loop.epoch_length:,} real steps, then {s.iterations} rounds of {s.model_steps} model "
            f"steps ({m.batch_size} windows of {m.multistep_h}) and {s.policy_updates} TRPO updates on "
            f"{s.virtual_envs} x {s.rollout_steps} virtual steps: {slbo.rollout_passes(s):,} virtual steps and "
            f"{' + '.join(_gflop(f[part]) for part in ('model', 'rollouts', 'trpo'))} GFLOP (model training, "
            f"rollouts, TRPO) per stage; about {rundir.format_duration(epoch_seconds(cfg, env))} per stage for "
            f"{cfg.seeds} seed(s) on 2 CPU cores (a rough estimate)")
