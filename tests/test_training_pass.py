"""model_training.train_pass computes each minibatch's rows from the affine shuffle on the fly; it must
train exactly as the listed order (``pass_rows``) walked by ``minibatch_step``, bit for bit."""

import jax
import jax.numpy as jnp
import numpy as np

from ampo_jax import dynamics, model_training


def test_train_pass_equals_minibatch_steps_over_pass_rows():
    obs_dim, act_dim, N, size = 4, 2, 3000, 1234
    dc = dynamics.DynamicsConfig(ensemble_size=3, num_elites=2, hidden_sizes=(16, 16), weight_decays=(1e-4,) * 3,
                                 batch_size=64)
    k = jax.random.split(jax.random.PRNGKey(0), 6)
    data = dict(obs=jax.random.normal(k[0], (N, obs_dim)), act=jax.random.normal(k[1], (N, act_dim)),
                reward=jax.random.normal(k[2], (N,)), next_obs=jax.random.normal(k[3], (N, obs_dim)))
    state = dynamics.init(k[4], obs_dim, act_dim, dc)
    d = model_training.prepare(data, jnp.int32(size), jax.random.split(k[5]), dc)
    key = jax.random.PRNGKey(7)

    got = jax.jit(lambda p, o, d: model_training.train_pass(p, o, d, key, dc)[:3])(state.params, state.opt_state, d)

    def reference(params, opt_state, d):
        rows = model_training.pass_rows(d, key, dc)
        n = model_training.num_minibatches(d, dc)

        def body(b, c):
            params, opt_state, total = c
            params, opt_state, nll = model_training.minibatch_step(params, opt_state, d, rows, b, dc)
            return params, opt_state, total + nll

        params, opt_state, total = jax.lax.fori_loop(0, n, body, (params, opt_state, jnp.zeros((3,))))
        return params, opt_state, total / n

    want = jax.jit(reference)(state.params, state.opt_state, d)
    assert int(model_training.num_minibatches(d, dc)) == -(-int(d.n_train) // 64) > 1
    for w, g in zip(jax.tree.leaves(want), jax.tree.leaves(got)):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    # and the order is a permutation of each member's bootstrap sample
    rows = np.asarray(model_training.pass_rows(d, key, dc))[:, :int(d.n_train)]
    boot = np.asarray(model_training.draw_rows(d, jnp.arange(int(d.n_train))[None, :]))
    assert all(sorted(r) == sorted(b) for r, b in zip(rows, boot))
