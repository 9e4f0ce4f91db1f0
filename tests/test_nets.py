"""nets.map_blocks: a row-wise function computed in blocks gives the numbers of one call, bit for bit,
and the big-batch callers that use it (the policy's actions, the model step) are unchanged by it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ampo_jax import dynamics, nets, sac


def _mlp(key, sizes):
    return nets.mlp_init(key, sizes, nets.glorot_uniform)


@pytest.mark.parametrize("n, block, axis", [(1000, 128, 0), (1000, 1000, 0), (999, 1000, 0), (300, 64, 1), (1000, 100, 1)])
def test_map_blocks_equals_one_call(n, block, axis):
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    layers = _mlp(k1, (6, 32, 32, 4))
    shape = (n, 6) if axis == 0 else (3, n, 6)
    x, noise = jax.random.normal(k2, shape), jax.random.normal(k3, shape[:-1] + (2,))

    def fn(x, noise):  # row-wise, two outputs
        out = nets.mlp_apply(layers, x, jax.nn.swish)
        return out[..., :2] + noise, jnp.tanh(out[..., 2:])

    want = jax.jit(fn)(x, noise)
    got = jax.jit(lambda x, noise: nets.map_blocks(fn, (x, noise), block, axis))(x, noise)
    for w, g in zip(want, got):
        assert g.shape == w.shape
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))


def test_blocked_callers_match_unblocked(monkeypatch):
    """The policy's actions and the model step at more rows than their blocks equal the same calls
    with blocking switched off (block sizes raised above the batch)."""
    obs_dim, act_dim, F = 5, 2, 3000
    key = jax.random.PRNGKey(1)
    cfg = sac.SACConfig(hidden_sizes=(32, 32))
    agent = sac.init(key, obs_dim, act_dim, cfg)
    dc = dynamics.DynamicsConfig(hidden_sizes=(16, 16), weight_decays=(1e-4,) * 3)
    model = dynamics.init(key, obs_dim, act_dim, dc)
    obs = jax.random.normal(key, (F, obs_dim))

    def run():
        act = jax.jit(lambda o, k: sac.act(agent, o, k, config=cfg))(obs, key)
        return (act,) + jax.jit(dynamics.step)(model, obs, act, key)

    monkeypatch.setattr(sac, "ACT_BLOCK", 256)
    monkeypatch.setattr(dynamics, "STEP_BLOCK", 128)
    blocked = run()
    monkeypatch.setattr(sac, "ACT_BLOCK", 10 * F)
    monkeypatch.setattr(dynamics, "STEP_BLOCK", 10 * F)
    whole = run()
    for b, w in zip(blocked, whole):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(w))
