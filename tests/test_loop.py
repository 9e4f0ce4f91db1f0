"""The training loop's data path: what the replay buffer holds after the initial exploration."""

import jax
import numpy as np

from ampo_jax import config as C
from ampo_jax import algorithms, envs, loop
from ampo_jax.trainer import Trainer
from smoke_runs import smoke_config


def test_exploration_stores_true_next_obs_and_terminal_flags():
    # the shared smoke run's exploration (SAC: 100 uniform random steps per seed, 2 seeds)
    cfg = smoke_config("sac")
    env = envs.from_config(cfg)
    ts = Trainer(cfg, env).start()
    assert cfg.loop.init_steps == 100 and cfg.seeds == 2
    for seed in range(cfg.seeds):
        buf = jax.tree.map(lambda x: np.asarray(x[seed]), ts.buffer.data)
        n = int(ts.buffer.size[seed])
        assert n == 100 and int(ts.env_steps[seed]) == 100
        term = buf.terminated[:n].astype(bool)
        assert term.sum() >= 3, "the random pendulum falls several times in 100 steps"
        # the stored next obs of a terminal step is the fallen state, not the reset one
        np.testing.assert_array_equal(np.asarray(env.termination_fn(buf.next_obs[:n])), term)
        # within an episode, transitions chain: obs[t + 1] == next_obs[t]; across a reset they do not
        chained = np.all(buf.obs[1:n] == buf.next_obs[: n - 1], axis=-1)
        assert np.all(chained[~term[: n - 1]])
        assert not np.any(chained[term[: n - 1]])
        assert np.all(np.abs(buf.act[:n]) <= 1.0) and buf.act[:n].std() > 0.5  # uniform in [-1, 1]
    assert not np.array_equal(np.asarray(ts.buffer.data.obs[0]), np.asarray(ts.buffer.data.obs[1]))  # own seeds


def test_replay_capacity_is_clipped_to_the_run_length():
    cfg = C.resolve("inverted_pendulum", "sac", "paper")
    assert algorithms.replay_capacity(cfg) == 300 + 80 * 250
