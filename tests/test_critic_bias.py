"""experiments/critic_bias.py's return estimator against a brute-force sum."""

import importlib.util
import os

import numpy as np

_PATH = os.path.join(os.path.dirname(__file__), os.pardir, "experiments", "critic_bias.py")
_spec = importlib.util.spec_from_file_location("critic_bias", _PATH)
critic_bias = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(critic_bias)


def brute_force(reward, terminated, chained, gamma):
    """Each transition's discounted return, summed forward to its episode's end."""
    n = len(reward)
    ret, ends = np.zeros(n), np.zeros(n, bool)
    for i in range(n):
        total, j = 0.0, i
        while True:
            total += gamma ** (j - i) * reward[j]
            if terminated[j]:
                ends[i] = True
                break
            if j == n - 1 or not chained[j]:
                break
            j += 1
        ret[i] = total
    return ret, ends


def test_episode_returns_match_brute_force():
    rng = np.random.default_rng(0)
    n = 200
    reward = rng.normal(size=n)
    terminated = rng.random(n) < 0.05
    # an episode continues unless it terminated, or (rarely) a time limit cut it
    chained = ~terminated[:-1] & (rng.random(n - 1) > 0.02)
    ret, ends = critic_bias.episode_returns(reward, terminated, chained, 0.9)
    want_ret, want_ends = brute_force(reward, terminated, chained, 0.9)
    np.testing.assert_allclose(ret, want_ret, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(ends, want_ends)
    assert ends.any() and not ends.all()  # both kinds occur, so the flags are tested


def test_a_span_that_ends_mid_episode_has_no_complete_return():
    reward = np.ones(5)
    terminated = np.array([False, True, False, False, False])
    chained = np.array([True, False, True, True])
    ret, ends = critic_bias.episode_returns(reward, terminated, chained, 0.5)
    np.testing.assert_allclose(ret[:2], [1.5, 1.0])
    np.testing.assert_array_equal(ends, [True, True, False, False, False])
