"""The training loop's data path: what the replay buffer holds after the initial exploration."""

import jax
import numpy as np

from ampo_jax import config as C
from ampo_jax import algorithms, envs, loop


def test_exploration_stores_true_next_obs_and_terminal_flags():
    cfg = C.resolve("hopper", "sac", "smoke", {"loop.init_steps": "300"})
    env = envs.make("hopper")
    program = loop.make_train(cfg, env)
    init, explore = program.init, program.explore
    ts = jax.jit(lambda k: explore(init(k)))(jax.random.PRNGKey(0))
    buf = jax.tree.map(np.asarray, ts.buffer.data)
    n = int(ts.buffer.size)
    assert n == 300 and int(ts.env_steps) == 300
    term = buf.terminated[:n].astype(bool)
    assert term.sum() >= 3, "random hopper falls several times in 300 steps"
    # the stored next obs of a terminal step is the fallen state, not the reset one
    np.testing.assert_array_equal(np.asarray(env.termination_fn(buf.next_obs[:n])), term)
    # within an episode, transitions chain: obs[t + 1] == next_obs[t]; across a reset they do not
    chained = np.all(buf.obs[1:n] == buf.next_obs[: n - 1], axis=-1)
    assert np.all(chained[~term[: n - 1]])
    assert not np.any(chained[term[: n - 1]])
    assert np.all(np.abs(buf.act[:n]) <= 1.0) and buf.act[:n].std() > 0.5  # uniform in [-1, 1]


def test_replay_capacity_is_clipped_to_the_run_length():
    cfg = C.resolve("inverted_pendulum", "sac", "paper")
    assert algorithms.replay_capacity(cfg) == 300 + 80 * 250
