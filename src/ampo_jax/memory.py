"""What a run's state takes in memory, per seed, and whether the machine can hold it."""

from __future__ import annotations

import os

import jax

from ampo_jax import algorithms, planner
from ampo_jax.config import Config
from ampo_jax.envs import MjxEnv
from ampo_jax.loop import make_train


def nbytes(tree) -> int:
    """Bytes of a pytree's arrays (or ``jax.ShapeDtypeStruct`` leaves)."""
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree)))


def estimate(config: Config, env: MjxEnv) -> dict:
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


def available() -> tuple[int, str]:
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
