"""Tests of the ensemble dynamics model (ampo_jax.dynamics), each named for the property it proves.

Most tests share one small config (4 x 32 hidden, batch 64) and one buffer shape, so the jitted
``train`` compiles once for the whole file; the paper-size network is covered by the shape test and
by the slow fit test.
"""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ampo_jax import dynamics as dyn
from ampo_jax import model_training as mt
from ampo_jax.buffers import Transition

OBS, ACT, N = 2, 1, 1024  # pendulum (theta, omega), torque; buffer capacity
CFG = dyn.DynamicsConfig(hidden_sizes=(32,) * 4, batch_size=64, max_passes=400, history_length=400)
TRAIN = jax.jit(mt.train, static_argnames="config")


def pendulum(n, seed=0):
    """Damped pendulum step map: w' = w + dt (-g sin th - b w + 2u), th' = th + dt w'; reward first."""
    rng = np.random.default_rng(seed)
    th, om, u = rng.uniform(-np.pi, np.pi, n), rng.uniform(-2, 2, n), rng.uniform(-1, 1, n)
    dt = 0.05
    om2 = om + dt * (-9.8 * np.sin(th) - 0.1 * om + 2.0 * u)
    th2 = th + dt * om2
    r = -(th**2 + 0.1 * om**2 + 0.01 * u**2)
    f = lambda x: jnp.asarray(x, jnp.float32)
    return Transition(obs=f(np.stack([th, om], 1)), act=f(u[:, None]), reward=f(r),
                      next_obs=f(np.stack([th2, om2], 1)), terminated=f(np.zeros(n)))


def run(state, data, size, seed, config=CFG):
    return TRAIN(state, data, jnp.int32(size), jax.random.PRNGKey(seed), config=config)


@pytest.fixture(scope="module")
def pendulum_run():
    state0 = dyn.init(jax.random.PRNGKey(0), OBS, ACT, CFG)
    data = pendulum(N)
    state, metrics = run(state0, data, N, 1)
    return state0, data, state, jax.device_get(metrics)


def replay_stop_rule(history, threshold, patience, max_passes):
    """The reference code's early-stopping rule, replayed in numpy on the per-pass holdout MSE."""
    ref = np.full(history.shape[1], np.inf)
    since = 0
    for p, mse in enumerate(history):
        improved = mse < (1 - threshold) * ref
        ref = np.where(improved, mse, ref)
        since = 0 if improved.any() else since + 1
        if since > patience or p + 1 == max_passes:
            return p + 1
    raise AssertionError("history ended before the rule stopped")


# ----- the paper's equations ------------------------------------------------------------------


def test_soft_bound_logvar_matches_formula_and_stays_in_bounds():
    raw = jnp.array([-1e6, -50.0, -10.0, -3.0, 0.0, 0.5, 2.0, 50.0, 1e6])
    lo, hi = jnp.float32(-10.0), jnp.float32(0.5)
    got = np.asarray(dyn.soft_bound_logvar(raw, lo, hi))
    sp = lambda z: np.logaddexp(0.0, z)
    r = np.asarray(raw, np.float64)
    want = -10.0 + sp((0.5 - sp(0.5 - r)) - (-10.0))
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    # exact range: (min, max + log1p(exp(min - max))); the upper excess is 2.75e-5 here.
    assert got.min() >= -10.0 and got.max() <= 0.5 + math.log1p(math.exp(-10.5)) + 1e-6
    assert np.all(np.diff(got) >= 0)  # monotone


def test_gaussian_nll_matches_numpy_formula():
    rng = np.random.default_rng(0)
    mu, lv, y = (rng.normal(size=(3, 5, 4)).astype(np.float32) for _ in range(3))
    got = dyn.gaussian_nll(jnp.asarray(mu), jnp.asarray(lv), jnp.asarray(y))
    chex.assert_shape(got, (3, 5, 4))
    np.testing.assert_allclose(got, (mu - y) ** 2 / np.exp(lv) + lv, rtol=1e-5, atol=1e-6)


def test_weight_decay_and_bound_penalty_match_per_layer_formula():
    cfg = dyn.DynamicsConfig()
    st = dyn.init(jax.random.PRNGKey(3), 11, 3, cfg)
    ws = [np.asarray(l["w"], np.float64) for l in st.params.features] + [np.asarray(st.params.decoder["w"])]
    want = sum(c * (w**2).sum() / 2 for c, w in zip((2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4), ws))
    np.testing.assert_allclose(dyn.weight_decay_loss(st.params, cfg), want, rtol=1e-5)
    np.testing.assert_allclose(dyn.logvar_bound_penalty(st.params, cfg), 0.01 * 12 * (0.5 + 10.0), rtol=1e-6)


# ----- architecture ---------------------------------------------------------------------------


def test_paper_architecture_shapes_and_model_is_decode_of_features():
    cfg = dyn.DynamicsConfig()  # 7 members, 4 x 200 swish, 5 elites
    st = dyn.init(jax.random.PRNGKey(0), 11, 3, cfg)
    chex.assert_shape([l["w"] for l in st.params.features], [(7, 14, 200)] + [(7, 200, 200)] * 3)
    chex.assert_shape(st.params.decoder["w"], (7, 200, 24))
    chex.assert_shape([st.params.decoder["max_logvar"], st.params.decoder["min_logvar"]], [(12,), (12,)])
    np.testing.assert_allclose(st.params.decoder["max_logvar"], 0.5)
    np.testing.assert_allclose(st.params.decoder["min_logvar"], -10.0)
    obs, act = jax.random.normal(jax.random.PRNGKey(1), (6, 11)), jnp.ones((6, 3))
    x = dyn.normalize(st.normalizer, dyn.model_inputs(obs, act))
    h = dyn.features(st.params.features, x)
    chex.assert_shape(h, (7, 6, 200))
    mean, logvar = dyn.decode(st.params.decoder, h)
    chex.assert_shape([mean, logvar], [(7, 6, 12)] * 2)
    m2, lv2 = dyn.predict_all(st, obs, act)
    chex.assert_trees_all_close((mean, logvar), (m2, lv2), rtol=1e-6, atol=1e-6)
    # per-member inputs [E, B, in] give member e exactly its own row of the shared-input result
    h_e = dyn.features(st.params.features, jnp.broadcast_to(x, (7,) + x.shape))
    chex.assert_trees_all_close(h, h_e, rtol=1e-5, atol=1e-6)
    chex.assert_shape(st.elites, (5,))


# ----- training -------------------------------------------------------------------------------


def test_fits_damped_pendulum_step_map_to_holdout_mse_below_1e_3(pendulum_run):
    _, data, state, m = pendulum_run
    y = np.asarray(dyn.model_targets(data.obs, data.reward, data.next_obs))
    baseline = y.var(0).mean()  # MSE of predicting the mean target: about 2.9
    assert baseline > 2.5 and m["elite_holdout_mse"] < 1e-3  # below 0.04% of the baseline
    # and on fresh transitions, through the public deterministic prediction (reward first in targets)
    fresh = pendulum(2000, seed=7)
    next_obs, reward = dyn.predict_mean(state, fresh.obs, fresh.act)
    chex.assert_shape([next_obs, reward], [(2000, OBS), (2000,)])
    assert float(jnp.mean((next_obs - fresh.next_obs) ** 2)) < 1e-4
    assert float(jnp.mean((reward - fresh.reward) ** 2)) < 3e-3


def test_early_stopping_follows_1pct_patience_rule_and_restores_best_pass(pendulum_run):
    _, _, _, m = pendulum_run
    passes = int(m["passes"])
    assert m["stopped_early"] and CFG.patience + 1 < passes < CFG.max_passes
    hist = m["holdout_mse_history"]
    assert np.all(np.isfinite(hist[:passes])) and np.all(np.isnan(hist[passes:]))
    assert replay_stop_rule(hist[:passes], 0.01, 5, CFG.max_passes) == passes
    # the returned weights are each member's best pass (the minimum seen), not the last pass
    np.testing.assert_allclose(m["holdout_mse"], hist[:passes].min(0), rtol=1e-5)
    assert np.all(m["holdout_mse"] < hist[passes - 1] + 1e-12)
    assert np.any(m["holdout_mse"] < hist[passes - 1])
    assert int(m["grad_steps"]) == passes * math.ceil(int(m["n_train"]) / 64)
    assert int(m["n_holdout"]) == int(0.2 * N) and int(m["n_train"]) == N - int(0.2 * N)


def test_elites_are_the_members_with_lowest_holdout_mse(pendulum_run):
    _, _, state, m = pendulum_run
    want = np.argsort(m["holdout_mse"])[:5]
    np.testing.assert_array_equal(m["elites"], want)
    np.testing.assert_array_equal(state.elites, want)
    np.testing.assert_allclose(m["elite_holdout_mse"], np.sort(m["holdout_mse"])[:5].mean(), rtol=1e-6)


def test_train_and_holdout_mse_equal_a_numpy_mean_over_the_split_rows(pendulum_run):
    """train_mse is each member's mean-prediction MSE over the training set (the rows of the split
    that are not holdout: order[n_hold:size], each once, not the bootstraps), holdout_mse over the
    holdout; both recomputed here in numpy from the state's own predictions."""
    _, data, state, m = pendulum_run
    d = mt.prepare(data, jnp.int32(N), mt.training_keys(jax.random.PRNGKey(1))[0], CFG)
    order, n_hold = np.asarray(d.order)[:N], int(d.n_hold)
    assert sorted(order.tolist()) == list(range(N)) and n_hold == int(m["n_holdout"])
    mean, _ = dyn.predict_all(state, data.obs, data.act)  # [E, N, D] targets' means
    y = np.asarray(dyn.model_targets(data.obs, data.reward, data.next_obs), np.float64)
    err = ((np.asarray(mean, np.float64) - y) ** 2).mean(-1)  # [E, N]
    np.testing.assert_allclose(m["train_mse"], err[:, order[n_hold:]].mean(1), rtol=1e-4)
    np.testing.assert_allclose(m["holdout_mse"], err[:, order[:n_hold]].mean(1), rtol=1e-4)
    np.testing.assert_allclose(m["elite_train_mse"], np.asarray(m["train_mse"])[m["elites"]].mean(), rtol=1e-6)
    assert np.all(np.asarray(m["train_mse"]) < 1e-3)  # the fit of the first test, on its own rows


def test_train_mse_is_over_a_holdout_sized_random_sample_of_the_training_rows():
    """With more training rows than holdout slots, train_mse is the MSE over the first H of them in
    the split's order (order[n_hold : n_hold + H]), a fixed cost however full the buffer is."""
    cfg = dyn.DynamicsConfig(hidden_sizes=(8,), weight_decays=(1e-4, 1e-4), max_holdout=50)
    data, state = pendulum(N), dyn.init(jax.random.PRNGKey(3), OBS, ACT, cfg)
    key = jax.random.PRNGKey(4)
    new, m = jax.jit(mt.train_steps, static_argnames="config")(state, data, jnp.int32(N), jnp.int32(0), key, config=cfg)
    d = mt.prepare(data, jnp.int32(N), mt.training_keys(key)[0], cfg)
    assert int(d.n_hold) == 50 and int(d.n_train) == N - 50
    mean, _ = dyn.predict_all(new, data.obs, data.act)
    y = np.asarray(dyn.model_targets(data.obs, data.reward, data.next_obs), np.float64)
    err = ((np.asarray(mean, np.float64) - y) ** 2).mean(-1)
    np.testing.assert_allclose(m["train_mse"], err[:, np.asarray(d.order)[50:100]].mean(1), rtol=1e-4)


def test_rows_mse_over_a_window_of_an_index_array_matches_numpy():
    """rows_mse(fetch, rows, start, n) reads rows[start:start + n], in blocks whose last one is partial."""
    state = dyn.init(jax.random.PRNGKey(3), OBS, ACT, CFG)
    x = jax.random.normal(jax.random.PRNGKey(4), (1203, OBS + ACT))
    y = jax.random.normal(jax.random.PRNGKey(5), (1203, OBS + 1))
    rows = jax.random.permutation(jax.random.PRNGKey(6), 1203)
    mean, _ = dyn.apply(state.params, x)
    err = ((np.asarray(mean, np.float64) - np.asarray(y)[None]) ** 2).mean(-1)
    for start, n in [(0, 1203), (17, 1100), (700, 503), (1202, 1), (5, 0)]:
        got = dyn.rows_mse(state.params, lambda i: (x[i], y[i]), rows, jnp.int32(start), jnp.int32(n))
        want = err[:, np.asarray(rows)[start:start + n]].mean(1) if n else np.zeros(err.shape[0])
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)


def test_warm_start_continues_from_trained_params_and_refits_normalizer(pendulum_run):
    _, data, state, m1 = pendulum_run
    _, m2 = run(state, data, N, 2)
    # first pass of the second training is already near the first training's end, not at its start
    first2, first1 = m2["holdout_mse_history"][0], m1["holdout_mse_history"][0]
    assert np.all(first2 < 0.05 * first1)
    assert int(m2["passes"]) < int(m1["passes"])
    # normalizer: refit on the (shifted) training inputs; a constant input dim gets std 1
    shifted = data._replace(obs=data.obs + 5.0, next_obs=data.next_obs + 5.0, act=jnp.full_like(data.act, 0.3))
    state3, _ = run(state, shifted, N, 3)
    x = np.asarray(dyn.model_inputs(shifted.obs, shifted.act))
    np.testing.assert_allclose(state3.normalizer.mean[:2], x[:, :2].mean(0), atol=0.15)
    np.testing.assert_allclose(state3.normalizer.std[:2], x[:, :2].std(0), rtol=0.05)
    np.testing.assert_allclose(state3.normalizer.mean[2], 0.3, rtol=1e-6)
    assert float(state3.normalizer.std[2]) == 1.0


def test_bootstrap_samples_with_replacement_uniformly_and_differently_per_member():
    seeds = jax.random.bits(jax.random.PRNGKey(0), (2, 7), jnp.uint32)
    idx = np.asarray(mt.bootstrap_positions(seeds, jnp.int32(3000), jnp.arange(3000)[None, :]))
    assert idx.shape == (7, 3000) and idx.min() >= 0 and idx.max() < 3000
    uniq = np.array([len(np.unique(r)) for r in idx]) / 3000
    np.testing.assert_allclose(uniq, 1 - math.exp(-1), atol=0.02)  # with replacement: ~63% distinct
    assert all(not np.array_equal(idx[i], idx[j]) for i in range(7) for j in range(i))
    # uniform: a chi-square over 30 equal bins of the 21,000 draws (29 dof; 5e-4 upper tail at 60)
    counts = np.bincount(idx.reshape(-1) // 100, minlength=30)
    assert ((counts - 700) ** 2 / 700).sum() < 60
    # independent of the draw number and of the other members: correlations near 0 (sd ~ 0.018)
    corr = np.corrcoef(np.vstack([idx, np.arange(3000)]))
    assert np.abs(corr[np.triu_indices(8, 1)]).max() < 0.08
    # the t-th draw does not depend on how many draws are listed (any one costs O(1))
    some = mt.bootstrap_positions(seeds, jnp.int32(3000), jnp.asarray([[5, 2999, 17]]))
    np.testing.assert_array_equal(some, idx[:, [5, 2999, 17]])


@pytest.mark.parametrize("n", [1, 2, 3, 5, 17, 1000, 4096, 4097, 65_537, 300_001])
def test_random_permutation_is_a_bijection_of_0_n_that_looks_uniform(n):
    keys = jax.random.bits(jax.random.PRNGKey(n), (4,), jnp.uint32)
    perm = np.asarray(jax.jit(mt.random_permutation)(keys, jnp.int32(n), jnp.arange(n, dtype=jnp.int32)))
    np.testing.assert_array_equal(np.sort(perm), np.arange(n))
    if n >= 1000:
        head = perm[:n // 5]  # a holdout: its rows spread evenly over [0, n) (chi-square, 9 dof, 1e-4 tail)
        counts = np.bincount(head * 10 // n, minlength=10)
        assert ((counts - len(head) / 10) ** 2 / (len(head) / 10)).sum() < 33.7
        assert abs(np.corrcoef(perm, np.arange(n))[0, 1]) < 0.1  # position does not predict the row
        other = jax.random.bits(jax.random.PRNGKey(n + 1), (4,), jnp.uint32)
        again = np.asarray(mt.random_permutation(other, jnp.int32(n), jnp.arange(n, dtype=jnp.int32)))
        assert np.mean(again == perm) < 0.01


def test_prepare_splits_the_filled_rows_and_refits_the_normalizer_on_the_training_rows_alone():
    """On a partly filled buffer (garbage past size): order[:size] is a permutation of the filled
    rows, the holdout its first n_hold, and the normalizer (and multi-step target std) equal NumPy's
    moments over the training rows order[n_hold:size]; the holdout arrays are those rows standardized."""
    data = pendulum(3000)
    data = data._replace(obs=data.obs.at[1234:].set(jnp.nan))
    cfg = dyn.DynamicsConfig(hidden_sizes=(8,), weight_decays=(1e-4, 1e-4), loss="nll+multistep")
    d = jax.jit(mt.prepare, static_argnames="config")(data, jnp.int32(1234), mt.training_keys(jax.random.PRNGKey(2))[0],
                                                      config=cfg)
    order, n_hold = np.asarray(d.order)[:1234], int(d.n_hold)
    np.testing.assert_array_equal(np.sort(order), np.arange(1234))
    assert n_hold == 246 and int(d.n_train) == 1234 - 246
    x = np.asarray(dyn.model_inputs(data.obs, data.act), np.float64)
    y = np.asarray(dyn.model_targets(data.obs, data.reward, data.next_obs), np.float64)
    rows = order[n_hold:]
    np.testing.assert_allclose(d.normalizer.mean, x[rows].mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(d.normalizer.std, x[rows].std(0), rtol=1e-5)
    np.testing.assert_allclose(d.target_std, y[rows].std(0), rtol=1e-5)
    np.testing.assert_allclose(d.xh[:n_hold], (x[order[:n_hold]] - x[rows].mean(0)) / x[rows].std(0), rtol=1e-4,
                               atol=1e-5)
    np.testing.assert_allclose(d.yh[:n_hold], y[order[:n_hold]], rtol=1e-6)


def test_a_training_costs_what_its_fill_needs_no_sort_and_no_capacity_sized_table():
    """Below 2^20 rows nothing in ``train`` sorts more than the members (the elites), and no value it computes has E x capacity entries
    (the old bootstrap table) or is a float array as long as the buffer (the old standardized copy):
    the set-up's loops and the passes run over the filled rows only."""
    cap = 50_000
    data = pendulum(cap)
    state = dyn.init(jax.random.PRNGKey(0), OBS, ACT, CFG)
    jaxpr = jax.make_jaxpr(lambda s, d, n: mt.train(s, d, n, jax.random.PRNGKey(0), CFG))(state, data, jnp.int32(7))
    shapes, sorted_sizes = [], []

    def walk(jp):
        for eqn in jp.eqns:
            if eqn.primitive.name == "sort":
                sorted_sizes.append(math.prod(eqn.invars[0].aval.shape))
            shapes.extend((tuple(v.aval.shape), str(v.aval.dtype)) for v in eqn.outvars if hasattr(v.aval, "shape"))
            for p in eqn.params.values():
                for sub in (p if isinstance(p, (list, tuple)) else [p]):
                    if hasattr(sub, "jaxpr"):
                        walk(sub.jaxpr if hasattr(sub.jaxpr, "eqns") else sub.jaxpr.jaxpr)

    walk(jaxpr.jaxpr)
    assert sorted_sizes and max(sorted_sizes) == CFG.ensemble_size
    assert not [s for s in shapes if math.prod(s[0]) >= CFG.ensemble_size * cap]
    assert not [s for s in shapes if s[0] and s[0][0] >= cap and s[1].startswith("float")]


def test_identically_initialized_members_differ_after_training_on_their_bootstraps():
    st = dyn.init(jax.random.PRNGKey(0), OBS, ACT, CFG)
    clone = lambda a: jnp.broadcast_to(a[:1], a.shape)
    feats = jax.tree.map(clone, st.params.features)
    dec = dict(st.params.decoder, w=clone(st.params.decoder["w"]), b=clone(st.params.decoder["b"]))
    st = st.replace(params=st.params.replace(features=feats, decoder=dec))
    st2, m = run(st, pendulum(N), 500, 4)
    w = np.asarray(st2.params.features[1]["w"]).reshape(7, -1)
    d = np.array([np.linalg.norm(w[i] - w[j]) for i in range(7) for j in range(i)])
    assert d.min() > 1e-2 * np.linalg.norm(w[0])
    assert len(np.unique(np.round(m["holdout_mse"], 9))) == 7


def test_half_full_buffer_ignores_garbage_and_nan_in_empty_slots():
    data = pendulum(N)
    half = N // 2
    def fill(x, value):
        return x.at[half:].set(value)
    nan_buf = jax.tree.map(lambda x: fill(x, jnp.nan), data)
    big_buf = jax.tree.map(lambda x: fill(x, 1e30), data)
    st = dyn.init(jax.random.PRNGKey(0), OBS, ACT, CFG)
    out_nan = jax.device_get(run(st, nan_buf, half, 5))
    out_big = jax.device_get(run(st, big_buf, half, 5))
    chex.assert_trees_all_equal(out_nan, out_big)
    assert np.all(np.isfinite(out_nan[1]["holdout_mse"])) and int(out_nan[1]["n_train"]) == half - 102


def noise_buffer(n, seed=0):
    """Targets independent of the inputs: little to learn, so training stops after a few passes."""
    rng = np.random.default_rng(seed)
    f = lambda *shape: jnp.asarray(rng.normal(size=shape), jnp.float32)
    return Transition(obs=f(n, OBS), act=f(n, ACT), reward=f(n), next_obs=f(n, OBS), terminated=jnp.zeros((n,)))


def test_train_jit_compiles_once_across_buffer_sizes():
    st = dyn.init(jax.random.PRNGKey(0), OBS, ACT, CFG)
    data = noise_buffer(N)
    cache = []
    for size in (100, 700, N):
        st, m = run(st, data, size, size)
        assert int(m["n_train"]) == size - int(0.2 * size) and int(m["passes"]) < CFG.max_passes
        cache.append(TRAIN._cache_size())
    assert cache[0] >= 1 and cache[1] == cache[2] == cache[0]  # later sizes add no entry


@pytest.mark.slow  # the vmapped while-loop program takes 10-20 s to compile on 2 CPU cores
def test_train_vmapped_over_seeds_equals_separate_runs():
    cfg = dyn.DynamicsConfig(hidden_sizes=(8,) * 4, batch_size=32, max_passes=4, patience=1)
    data = pendulum(N)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    sizes = jnp.array([300, 900], jnp.int32)  # seeds may even differ in fill level
    def one_seed(k, n):
        return mt.train(dyn.init(k, OBS, ACT, cfg), data, n, k, cfg)
    batched = jax.device_get(jax.jit(jax.vmap(one_seed))(keys, sizes))
    single = jax.jit(one_seed)
    for i in range(2):
        one = jax.device_get(single(keys[i], sizes[i]))
        chex.assert_trees_all_close(jax.tree.map(lambda a: a[i], batched), one, rtol=1e-5, atol=1e-6)


def test_logvar_stays_in_bounds_and_loss_finite_on_huge_outliers():
    data = pendulum(N)
    out = np.zeros(N, bool)
    out[::20] = True  # 5% of rows: reward off by 1e6, next state off by 1e4
    data = data._replace(reward=jnp.where(out, 1e6, data.reward),
                         next_obs=jnp.where(out[:, None], data.next_obs + 1e4, data.next_obs))
    st = dyn.init(jax.random.PRNGKey(0), OBS, ACT, CFG)
    st, m = run(st, data, N, 6)
    assert all(np.all(np.isfinite(l)) for l in jax.tree.leaves(st.params))
    assert np.all(np.isfinite(m["train_nll"])) and np.all(np.isfinite(m["holdout_mse"]))
    _, logvar = dyn.predict_all(st, data.obs, data.act)
    lo, hi = st.params.decoder["min_logvar"], st.params.decoder["max_logvar"]
    assert bool(jnp.all(logvar >= lo)) and bool(jnp.all(logvar <= hi + jnp.log1p(jnp.exp(lo - hi)) + 1e-6))
    assert float(jnp.max(hi - lo)) < 1e3  # the bound penalty keeps the learned bounds finite


# ----- model steps ----------------------------------------------------------------------------


def constant_model(member_means, member_raw_logvar, elites, obs_dim=OBS, act_dim=ACT):
    """A state whose member e outputs mean = member_means[e] (a [D] row) for every input: all weights 0."""
    st = dyn.init(jax.random.PRNGKey(0), obs_dim, act_dim, CFG)
    zero = lambda t: jax.tree.map(jnp.zeros_like, t)
    means = jnp.asarray(member_means, jnp.float32)
    raw = jnp.full_like(means, member_raw_logvar)
    dec = dict(st.params.decoder, w=zero(st.params.decoder["w"]), b=jnp.concatenate([means, raw], -1))
    return st.replace(params=dyn.ModelParams(features=zero(st.params.features), decoder=dec),
                      elites=jnp.asarray(elites, jnp.int32))


def test_grouped_step_gives_each_elite_exactly_its_share_and_never_a_non_elite():
    elites = [6, 0, 3, 2, 5]
    # member e predicts reward 10 e; logvar at its floor (std 0.0067) so the reward names the member
    st = constant_model([[10.0 * e, 0.0, 0.0] for e in range(7)], -1e3, elites)
    B = 10_000
    obs = jnp.zeros((B, OBS))
    next_obs, reward = jax.jit(dyn.step)(st, obs, jnp.zeros((B, ACT)), jax.random.PRNGKey(0))
    chex.assert_shape([next_obs, reward], [(B, OBS), (B,)])
    member = np.rint(np.asarray(reward) / 10).astype(int)
    assert np.abs(np.asarray(reward) - 10 * member).max() < 0.05
    np.testing.assert_array_equal(np.bincount(member, minlength=7), [B // 5 if e in elites else 0 for e in range(7)])
    # the assignment is random: different keys give different members to the same sample
    _, reward2 = jax.jit(dyn.step)(st, obs, jnp.zeros((B, ACT)), jax.random.PRNGKey(1))
    assert np.mean(np.rint(np.asarray(reward2) / 10) != member) > 0.7
    # a batch not divisible by 5 is padded: still only elites, shares within the pad of each other
    _, r3 = jax.jit(dyn.step)(st, obs[:1003], jnp.zeros((1003, ACT)), jax.random.PRNGKey(2))
    c = np.bincount(np.rint(np.asarray(r3) / 10).astype(int), minlength=7)[elites]
    assert c.sum() == 1003 and c.max() - c.min() <= 2


def test_grouped_step_matches_per_sample_elite_selection_in_distribution():
    # random network (members differ) plus member-specific offsets: a 5-mode mixture per sample
    st = dyn.init(jax.random.PRNGKey(1), OBS, ACT, CFG)
    dec = dict(st.params.decoder)
    dec["b"] = dec["b"].at[:, :3].set(jnp.arange(7.0)[:, None] * jnp.array([1.0, 0.5, -0.3]))
    st = st.replace(params=st.params.replace(decoder=dec), elites=jnp.array([1, 2, 4, 5, 6], jnp.int32))
    B = 100_000
    obs = jnp.tile(jnp.array([[0.3, -0.5], [1.0, 2.0]]), (B // 2, 1))
    act = jnp.tile(jnp.array([[0.1], [-0.7]]), (B // 2, 1))
    grouped = jax.jit(dyn.step)(st, obs, act, jax.random.PRNGKey(10))
    per_sample = jax.jit(dyn.step_all_members)(st, obs, act, jax.random.PRNGKey(11))
    for row in (0, 1):  # the two distinct inputs
        g = np.concatenate([grouped[0][row::2], grouped[1][row::2, None]], 1)
        p = np.concatenate([per_sample[0][row::2], per_sample[1][row::2, None]], 1)
        n = g.shape[0]
        se = np.sqrt((g.var(0) + p.var(0)) / n)
        assert np.all(np.abs(g.mean(0) - p.mean(0)) < 5 * se)  # means within 5 standard errors
        np.testing.assert_allclose(g.var(0), p.var(0), rtol=0.04)  # variances within 4%
        for q in (0.1, 0.5, 0.9):
            tol = 0.03 * np.sqrt(p.var(0))  # 3% of a standard deviation
            assert np.all(np.abs(np.quantile(g, q, 0) - np.quantile(p, q, 0)) < tol)


def test_compounding_error_equals_hand_computed_value():
    # elites 0 and 2 predict deltas (1, 0) and (0, 2): the mean over elites moves s by c = (0.5, 1) per step
    st = constant_model([[0, 1, 0], [9, 9, 9], [0, 0, 2]] + [[0, 0, 0]] * 4, -3.0, [0, 2, 1, 3, 4])
    st = st.replace(elites=jnp.array([0, 2], jnp.int32))  # a 2-elite view for the hand computation
    obs = jnp.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0], [2.0, 3.0]])
    act = jnp.zeros((3, ACT))
    # s_hat = (0.5, 1), (1, 2), (1.5, 3); errors 0.25 + 1 = 1.25, 0 + 0 = 0, 0.25 + 0 = 0.25
    np.testing.assert_allclose(dyn.compounding_error(st, obs, act, 3), (1.25 + 0 + 0.25) / 3, rtol=1e-6)
    np.testing.assert_allclose(dyn.compounding_error(st, obs, act, 1), 1.25, rtol=1e-6)
    batched = dyn.compounding_error(st, jnp.stack([obs, obs + 1]), jnp.stack([act, act]), 3)
    np.testing.assert_allclose(batched, [0.5, 0.5], rtol=1e-6)


def test_compounding_error_feeds_real_actions_through_the_mean_model():
    st = dyn.init(jax.random.PRNGKey(2), OBS, ACT, CFG)
    k1, k2 = jax.random.split(jax.random.PRNGKey(3))
    obs, act = jax.random.normal(k1, (3, 5, OBS)), jax.random.normal(k2, (3, 4, ACT))
    s_hat, want = obs[:, 0], 0.0
    for i in range(4):
        s_hat, _ = dyn.predict_mean(st, s_hat, act[:, i])
        want = want + jnp.sum((s_hat - obs[:, i + 1]) ** 2, -1) / 4
    np.testing.assert_allclose(dyn.compounding_error(st, obs, act, 4), want, rtol=1e-5)


@pytest.mark.slow
def test_paper_size_model_fits_pendulum_to_holdout_mse_below_2e_4():
    cfg = dyn.DynamicsConfig(history_length=0)
    st = dyn.init(jax.random.PRNGKey(0), OBS, ACT, cfg)
    data = pendulum(8192)
    st, m = jax.jit(mt.train, static_argnames="config")(st, data, jnp.int32(8192), jax.random.PRNGKey(1), config=cfg)
    assert bool(m["stopped_early"]) and float(m["elite_holdout_mse"]) < 2e-4


@pytest.mark.parametrize("n", [1, 2, 7, 1000, 1024, 4096, 65_521, 100_000, 305_000])
def test_shuffle_order_is_a_fresh_permutation_of_the_used_rows(n):
    capacity = max(n, 1000) + 17
    orders = np.asarray(mt.shuffle_order(jax.random.PRNGKey(n), 7, capacity, jnp.int32(n)))
    assert orders.shape == (7, capacity) and orders.min() >= 0 and orders.max() < n
    for member in orders:
        np.testing.assert_array_equal(np.sort(member[:n]), np.arange(n))
    if n >= 1000:  # members and passes walk their rows in different orders
        assert len({tuple(o[:50]) for o in orders}) == 7
        again = np.asarray(mt.shuffle_order(jax.random.PRNGKey(n + 1), 7, capacity, jnp.int32(n)))
        assert not np.array_equal(again[:, :n], orders[:, :n])
