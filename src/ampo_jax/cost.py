"""What a run costs before it runs: the memory one seed's state takes and what the machine holds
(``memory``, ``available_memory``), and a rough wall-clock time (``seconds``, the learner's cost
line) from FLOP counts at rates measured on a 2-core CPU (``rates``: the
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

from ampo_jax import algorithms, learners
from ampo_jax.config import Config
from ampo_jax.envs import MjxEnv
from ampo_jax.learners.base import env_rate, nbytes
from ampo_jax.loop import make_train

RATES_FILE = "cost_rates.toml"


def memory(config: Config, env: MjxEnv) -> dict:
    """Bytes one seed needs: its training state (from the shapes ``init`` returns, nothing allocated)
    and the largest temporaries of the epoch (model training's standardized copy of the real data and
    its [E, N] bootstrap and shuffle indices, and the learner's: a rollout step's F-row arrays, the
    planner's particle buffers of the evaluation's episodes planned at once). ``buffers``: the
    learner's buffers by name, as the memory line prints them."""
    shapes = jax.eval_shape(make_train(config, env).init, jax.random.PRNGKey(0))
    extra = learners.get(config.algo).working_bytes(config, env, shapes)
    work = extra["working"]
    if config.model_based:
        n = algorithms.replay_capacity(config)
        d_in, d_out = env.spec.obs_dim + env.spec.act_dim, 1 + env.spec.obs_dim
        work += 4 * n * (2 * (d_in + d_out) + 4 * config.model.ensemble_size)
    state = nbytes(shapes)
    return dict(real_buffer=nbytes(shapes.buffer), buffers=extra["buffers"], state=state, working=work,
                total=state + work)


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


def seconds(cfg: Config, obs_dim: int, act_dim: int, epochs: Optional[int] = None, points: int = 1) -> float:
    """A rough (about 2x either way) wall-clock estimate of ``epochs`` epochs of ``cfg`` on a
    2-core CPU, from FLOP counts at the ``rates()`` (the learner's ``seconds``: its real steps and
    training), the evaluation's env steps, plus a compile. ``points``: a vmapped study's values, each
    costing as much as a cell of its own but for the one compile they share."""
    r = rates()
    epochs = cfg.epochs if epochs is None else epochs
    return r["compile_s"] + _run_seconds(cfg, obs_dim, act_dim, epochs, r) * points


def _run_seconds(cfg: Config, obs_dim: int, act_dim: int, epochs: int, r: dict) -> float:
    """``epochs`` epochs of all seeds, without the compile."""
    lc = cfg.loop
    one_seed = (learners.get(cfg.algo).seconds(cfg, obs_dim, act_dim, epochs, r)
                + epochs * lc.eval_max_steps * lc.eval_episodes ** 0.5 / env_rate(cfg, r))
    return one_seed * cfg.seeds


def epoch_seconds(cfg: Config, env: MjxEnv) -> float:
    """``seconds`` of one epoch of ``cfg``, without its compile."""
    return _run_seconds(cfg, env.spec.obs_dim, env.spec.act_dim, 1, rates())


def cost_line(cfg: Config, env: MjxEnv) -> Optional[str]:
    """The learner's line of what an epoch costs (a planner's forward passes, a stage's model steps
    and TRPO updates) with a rough time per epoch on 2 CPU cores; None where it has none."""
    return learners.get(cfg.algo).cost_line(cfg, env, epoch_seconds(cfg, env))
