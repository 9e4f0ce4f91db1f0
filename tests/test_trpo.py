"""Tests of SLBO's TRPO (ampo_jax.trpo), each named for the property it proves.

References are independent of the code under test: numpy float64 loops (GAE, CG), the explicit
Hessian of the mean KL and the analytic Gaussian Fisher J^T diag(1/s^2, 2) J (the Fisher-vector
product), numerical quadrature (the limited entropy). Jitted functions are built once at module
level so each compiles once (2 shared cores).
"""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from ampo_jax import trpo

CFG = trpo.TRPOConfig()
UPDATE = jax.jit(trpo.update, static_argnames="cfg")
TRPO_STEP = jax.jit(trpo.trpo_step, static_argnames="cfg")
FIT_VALUE = jax.jit(trpo.fit_value, static_argnames="cfg")
CG = jax.jit(trpo.conjugate_gradient, static_argnums=(0, 2, 3))
INIT = jax.jit(trpo.init, static_argnums=(1, 2, 3))


def test_config_rejects_bad_values():
    for kw in (dict(max_kl=0.0), dict(cg_iters=0), dict(line_search_shrink=1.0), dict(kl_accept=0.5),
               dict(policy_hidden=()), dict(gamma=1.5), dict(lam=-0.1), dict(value_batch=0),
               dict(entropy_coef=-1.0)):
        with pytest.raises(ValueError):
            trpo.TRPOConfig(**kw)
    hash(CFG)  # a static jit argument


def test_init_is_slbos_normc_with_zero_log_std():
    state = INIT(jax.random.key(0), 5, 3, CFG)
    mean = state.policy["mean"]
    assert [l["w"].shape for l in mean] == [(5, 32), (32, 32), (32, 3)]
    np.testing.assert_allclose(np.linalg.norm(mean[-1]["w"], axis=0), 0.01, rtol=1e-5)  # output: normc(0.01)
    np.testing.assert_allclose(np.linalg.norm(mean[0]["w"], axis=0), 1.0, rtol=1e-5)  # hidden: normc(1)
    assert all(np.all(l["b"] == 0) for l in mean)
    np.testing.assert_array_equal(state.policy["log_std"], np.zeros(3))
    assert [l["w"].shape for l in state.value] == [(5, 64), (64, 64), (64, 1)]


# ----- conjugate gradient ---------------------------------------------------------------------


def spd(n, eigs, seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(n, n)))
    return (q * eigs) @ q.T


def test_conjugate_gradient_solves_a_random_spd_system():
    n = 20
    a = spd(n, np.geomspace(1.0, 100.0, n), 0)  # condition number 100
    b = np.random.default_rng(1).normal(size=n)
    x_star = np.linalg.solve(a, b)
    a32 = jnp.asarray(a, jnp.float32)
    res = CG(lambda v: a32 @ v, jnp.asarray(b, jnp.float32), 60, 0.0)
    assert np.linalg.norm(np.asarray(res.x) - x_star) / np.linalg.norm(x_star) < 1e-4
    # 10 iterations (SLBO's count) on this system: a partial solve, but strictly better than x = 0
    res10 = CG(lambda v: a32 @ v, jnp.asarray(b, jnp.float32), 10, 0.0)
    assert int(res10.iterations) == 10
    assert np.linalg.norm(a @ np.asarray(res10.x) - b) < 0.5 * np.linalg.norm(b)


def test_conjugate_gradient_stops_early_at_the_tolerance():
    # three distinct eigenvalues: exact CG converges in 3 iterations
    a = jnp.asarray(spd(20, np.repeat([1.0, 4.0, 9.0], [7, 7, 6]), 2), jnp.float32)
    b = jnp.asarray(np.random.default_rng(3).normal(size=20), jnp.float32)
    res = CG(lambda v: a @ v, b, 10, 1e-8)
    assert 3 <= int(res.iterations) <= 4  # not 10
    assert float(res.residual) < 1e-8
    r = np.asarray(b) - np.asarray(a) @ np.asarray(res.x)
    assert float(r @ r) < 1e-6
    zero = CG(lambda v: a @ v, jnp.zeros(20), 10, 1e-10)  # zero gradient: no iteration, x = 0
    assert int(zero.iterations) == 0 and np.all(np.asarray(zero.x) == 0)


# ----- Fisher-vector product ------------------------------------------------------------------


def tiny_policy(seed=0):
    """obs 3, act 2, hidden (4,), with a non-trivial output layer and log_std."""
    cfg = dataclasses.replace(CFG, policy_hidden=(4,), policy_out_scale=1.0)
    state = INIT(jax.random.key(seed), 3, 2, cfg)
    policy = dict(state.policy, log_std=jnp.asarray([-0.3, 0.4], jnp.float32))
    obs = jnp.asarray(np.random.default_rng(seed).normal(size=(16, 3)), jnp.float32)
    return policy, obs


def test_fisher_vector_product_equals_the_explicit_fisher_times_v():
    policy, obs = tiny_policy()
    flat, unravel = ravel_pytree(policy)
    n = flat.size
    v = jnp.asarray(np.random.default_rng(4).normal(size=n), jnp.float32)
    fvp = np.asarray(jax.jit(trpo.fisher_vector_product)(policy, obs, v, 0.1))

    # (1) the Hessian of the mean KL, built explicitly on the flat params
    hess = np.asarray(jax.jit(jax.hessian(lambda f: trpo.mean_kl(policy, unravel(f), obs)))(flat), np.float64)
    # (2) the analytic Gaussian Fisher: mean_s J_s^T diag(1/s^2, 2) J_s, J_s = d(mean(s), log_std)/d params
    jac = jax.jit(jax.jacobian(lambda f: jnp.concatenate(
        [trpo.mean_action(unravel(f), obs), jnp.broadcast_to(unravel(f)["log_std"], (obs.shape[0], 2))], -1)))(flat)
    jac = np.asarray(jac, np.float64)  # [N, 4, n]
    m = np.concatenate([np.exp(-2.0 * np.asarray(policy["log_std"], np.float64)), [2.0, 2.0]])
    fisher = np.einsum("sio,i,sip->op", jac, m, jac) / obs.shape[0]
    np.testing.assert_allclose(hess, fisher, atol=1e-4)

    expected = fisher @ np.asarray(v, np.float64) + 0.1 * np.asarray(v, np.float64)
    np.testing.assert_allclose(fvp, expected, atol=1e-4 * np.abs(expected).max())
    np.testing.assert_allclose(fvp, hess @ np.asarray(v) + 0.1 * np.asarray(v), atol=1e-4 * np.abs(expected).max())


# ----- line search ----------------------------------------------------------------------------

LS = jax.jit(trpo.line_search, static_argnums=(0, 4))
C = jnp.asarray([1.0, -2.0, 0.5], jnp.float32)
P0 = jnp.asarray([0.3, 0.1, -0.2], jnp.float32)


def linear_objective(flat):
    """L = c . (flat - p0), KL = 0.5 |flat - p0|^2: increasing along +c, KL quadratic in the step."""
    d = flat - P0
    return jnp.dot(C, d), 0.5 * jnp.dot(d, d)


def test_line_search_shrinks_until_the_kl_limit_holds():
    # a full step of length 0.4 along +c: KL(f) = 0.5 (0.4 f)^2 = 0.08 f^2, so f = 1, 1/2, 1/4 give
    # 0.08, 0.02, 0.005; the limit 1.5 * 0.01 = 0.015 first holds at f = 1/4
    full = 0.4 * C / jnp.linalg.norm(C)
    res = LS(linear_objective, P0, full, jnp.zeros(()), CFG)
    assert float(res.accepted) == 1.0 and float(res.step_fraction) == 0.25
    np.testing.assert_allclose(res.params, P0 + 0.25 * full, rtol=1e-6)
    assert float(res.kl) <= CFG.kl_accept * CFG.max_kl
    assert float(linear_objective(P0 + 0.5 * full)[1]) > CFG.kl_accept * CFG.max_kl  # the try before broke it
    assert float(res.objective) > 0


def test_line_search_rejects_every_step_that_lowers_the_surrogate():
    full = -1e-3 * C  # tiny KL, but the objective drops at every fraction
    res = LS(linear_objective, P0, full, jnp.zeros(()), CFG)
    assert float(res.accepted) == 0.0 and float(res.step_fraction) == 0.0
    np.testing.assert_array_equal(res.params, P0)  # identical, not merely close
    # a non-finite objective is never accepted either
    res = LS(lambda f: (jnp.nan * jnp.sum(f), jnp.zeros(())), P0, 1e-3 * C, jnp.zeros(()), CFG)
    assert float(res.accepted) == 0.0
    np.testing.assert_array_equal(res.params, P0)


# ----- GAE ------------------------------------------------------------------------------------


def gae_loop(r, v, nv, term, tout, gamma, lam):
    """Brute force, one env and one step at a time, float64."""
    t_len, b_len = r.shape
    adv = np.zeros((t_len, b_len))
    for b in range(b_len):
        next_adv = 0.0
        for t in reversed(range(t_len)):
            if term[t, b]:
                delta = r[t, b] - v[t, b]
            else:
                delta = r[t, b] + gamma * nv[t, b] - v[t, b]  # timeouts bootstrap with V(s'), too
            if term[t, b] or tout[t, b]:
                next_adv = 0.0
            adv[t, b] = next_adv = delta + gamma * lam * next_adv
    return adv


def test_gae_matches_a_brute_force_loop_with_terminals_and_timeouts():
    rng = np.random.default_rng(5)
    t_len, b_len = 12, 6
    r, v, nv = (rng.normal(size=(t_len, b_len)) for _ in range(3))
    term = rng.uniform(size=(t_len, b_len)) < 0.15
    tout = rng.uniform(size=(t_len, b_len)) < 0.15
    tout[-1] = True  # the batch ends
    assert term.any() and tout[:-1].any()
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    adv, ret = jax.jit(trpo.gae, static_argnums=(5, 6))(f32(r), f32(v), f32(nv), f32(term), jnp.asarray(tout),
                                                         CFG.gamma, CFG.lam)
    expected = gae_loop(r, v, nv, term, tout, CFG.gamma, CFG.lam)
    np.testing.assert_allclose(adv, expected, atol=1e-5)
    np.testing.assert_allclose(ret, expected + v, atol=1e-5)


# ----- limited entropy ------------------------------------------------------------------------


def quad(fn, lo, hi, n=200_001):
    x = np.linspace(lo, hi, n)
    y = fn(x)
    return (x[1] - x[0]) * (y.sum() - 0.5 * (y[0] + y[-1]))


def gauss_pdf(x, m, s):
    return np.exp(-0.5 * ((x - m) / s) ** 2) / (s * math.sqrt(2 * math.pi))


def test_limited_entropy_is_slbos_formula_checked_by_quadrature():
    mus = np.asarray([0.0, 0.0, 0.5, -1.0, 1.0, 0.0, 3.0])
    sigmas = np.asarray([0.1, 1.0, 1.0, 0.5, 10.0, 100.0, 2.0])
    got = np.asarray(trpo.limited_entropy(jnp.asarray(mus, jnp.float32), jnp.asarray(np.log(sigmas), jnp.float32), 2.0))
    for g, m, s in zip(got, mus, sigmas):
        # SLBO's closed form integrates p(x) [log s + log(2 pi)/2 + (sqrt(pi)/2)(1 - z^2)] over [-2, 2]
        z = lambda x: (x - m) / s
        ref = quad(lambda x: gauss_pdf(x, m, s) * (math.log(s) + 0.5 * math.log(2 * math.pi)
                                                  + 0.5 * math.sqrt(math.pi) * (1 - z(x) ** 2)), -2.0, 2.0)
        assert abs(g - ref) < 1e-5, (m, s, g, ref)
    # narrow Gaussians: the full entropy minus 1/2 (a constant: same gradient as the entropy)
    np.testing.assert_allclose(got[0], 0.5 * math.log(2 * math.pi * math.e * 0.01) - 0.5, atol=1e-5)
    # it is NOT -int_{-2}^{2} p log p (SLBO's formula is kept as is): at s = 1 they differ by ~0.18
    true_trunc = quad(lambda x: -gauss_pdf(x, 0.0, 1.0) * np.log(gauss_pdf(x, 0.0, 1.0)), -2.0, 2.0)
    assert abs(got[1] - true_trunc) > 0.1


def test_limited_entropy_is_bounded_as_std_grows():
    log_std = jnp.linspace(-1.0, 12.0, 500)
    h = np.asarray(trpo.limited_entropy(jnp.zeros(()), log_std, 2.0))
    assert np.all(np.isfinite(h)) and h.max() < 1.54  # max ~1.532 near s = 1.9
    assert h[-1] < 1e-3  # s = e^12: nothing
    grad = jax.grad(lambda ls: trpo.limited_entropy(jnp.zeros(()), ls, 2.0))(jnp.log(10.0))
    assert float(grad) < 0  # a wide policy's bonus pushes its std down


# ----- TRPO on a bandit -----------------------------------------------------------------------

TARGET = jnp.asarray([0.5, -0.3], jnp.float32)
OBS, ACT, NB = 3, 2, 512


def bandit_batch(policy, key):
    """One-step episodes (T = 1, B = NB, all terminated): reward = -|a - target|^2."""
    k_obs, k_act = jax.random.split(key)
    obs = jax.random.normal(k_obs, (1, NB, OBS))
    a = trpo.act(policy, obs, k_act)
    reward = -jnp.sum(jnp.square(a - TARGET), -1)
    ones = jnp.ones((1, NB))
    return trpo.Rollout(obs=obs, act=a, reward=reward, next_obs=obs, terminated=ones, timeout=ones)


@jax.jit
def bandit_batch_jit(policy, key):
    return bandit_batch(policy, key)


def bandit_run(state, key, n_updates):
    """n_updates TRPO updates, each on a fresh batch from the current policy: (state, stats [n])."""
    all_stats = []
    for k in jax.random.split(key, n_updates):
        k_batch, k_up = jax.random.split(k)
        state, stats = UPDATE(state, bandit_batch_jit(state.policy, k_batch), jnp.float32(CFG.entropy_coef), k_up, CFG)
        all_stats.append(stats)
    return state, {k: np.stack([np.asarray(s[k]) for s in all_stats]) for k in all_stats[0]}


def mean_distance(policy):
    obs = jax.random.normal(jax.random.key(99), (256, OBS))
    return float(jnp.mean(jnp.linalg.norm(trpo.mean_action(policy, obs) - TARGET, axis=-1)))


def test_one_update_raises_the_surrogate_within_the_trust_region():
    state = INIT(jax.random.key(1), OBS, ACT, CFG)
    batch = bandit_batch_jit(state.policy, jax.random.key(2))
    new, stats = UPDATE(state, batch, jnp.float32(CFG.entropy_coef), jax.random.key(3), CFG)
    assert float(stats["accepted"]) == 1.0
    assert float(stats["surrogate_gain"]) > 0
    assert 0 < float(stats["kl"]) <= CFG.kl_accept * CFG.max_kl
    # independently: the surrogate at the new params is above the old, the KL as reported
    obs, act = batch.obs[0], batch.act[0]
    v = trpo.value_apply(state.value, obs)
    adv = trpo.standardize(batch.reward[0] - v, CFG.adv_std_min)  # T = 1, terminated: A = r - V(s)
    surr = lambda p: float(trpo.surrogate_loss(p, state.policy, obs, act, adv, CFG.entropy_coef, 2.0)[0])
    np.testing.assert_allclose(surr(new.policy) - surr(state.policy), stats["surrogate_gain"], rtol=1e-3)
    np.testing.assert_allclose(trpo.mean_kl(state.policy, new.policy, obs), stats["kl"], rtol=1e-4)
    assert int(new.step) == 1
    # the entropy coefficient is traced: another value reuses the compiled update
    UPDATE(state, batch, jnp.float32(0.0), jax.random.key(3), CFG)
    assert UPDATE._cache_size() == 1


def test_updates_move_the_mean_action_toward_the_target():
    state = INIT(jax.random.key(1), OBS, ACT, CFG)
    before = mean_distance(state.policy)
    state, stats = bandit_run(state, jax.random.key(4), 15)
    after = mean_distance(state.policy)
    assert before > 0.55  # |target| = 0.58, the initial mean ~0
    assert after < 0.2, (before, after)  # 0.58 -> ~0.1 in 15 updates
    assert np.all(np.asarray(stats["kl"]) <= CFG.kl_accept * CFG.max_kl)
    assert np.asarray(stats["accepted"]).mean() > 0.8


def test_a_step_too_large_or_against_the_gradient_is_handled_on_a_policy():
    state = INIT(jax.random.key(1), OBS, ACT, CFG)
    batch = bandit_batch_jit(state.policy, jax.random.key(2))
    obs, act = batch.obs[0], batch.act[0]
    adv = trpo.standardize(batch.reward[0], CFG.adv_std_min)
    flat0, unravel = ravel_pytree(state.policy)
    objective_and_kl = lambda f: (trpo.surrogate_loss(unravel(f), state.policy, obs, act, adv, 0.0, 2.0)[0],
                                  trpo.mean_kl(state.policy, unravel(f), obs))
    grad = jax.jit(jax.grad(lambda f: objective_and_kl(f)[0]))(flat0)
    ls = jax.jit(trpo.line_search, static_argnums=(0, 4))
    objective_and_kl = jax.jit(objective_and_kl)
    # 1. far too large: the first tries break the KL limit, the accepted one does not
    res = ls(objective_and_kl, flat0, 0.1 * grad / jnp.linalg.norm(grad) * 50.0, objective_and_kl(flat0)[0], CFG)
    assert float(res.accepted) == 1.0 and float(res.step_fraction) < 1.0
    assert float(objective_and_kl(res.params)[1]) <= CFG.kl_accept * CFG.max_kl
    previous_try = flat0 + (res.params - flat0) / CFG.line_search_shrink
    assert float(objective_and_kl(previous_try)[1]) > CFG.kl_accept * CFG.max_kl
    assert float(res.objective) >= float(objective_and_kl(flat0)[0])
    # 2. against the gradient: nothing accepted, params bitwise unchanged
    res = ls(objective_and_kl, flat0, -1e-2 * grad / jnp.linalg.norm(grad), objective_and_kl(flat0)[0], CFG)
    assert float(res.accepted) == 0.0
    np.testing.assert_array_equal(res.params, flat0)


# ----- value function -------------------------------------------------------------------------


def test_value_fit_lowers_the_value_loss_on_a_fixed_target():
    state = INIT(jax.random.key(0), OBS, ACT, CFG)
    rng = np.random.default_rng(6)
    obs = jnp.asarray(rng.normal(size=(640, OBS)), jnp.float32)
    target = jnp.sin(obs[:, 0]) + 0.5 * obs[:, 1] - 0.3 * obs[:, 2] ** 2
    before = float(trpo.value_loss(state.value, obs, target))
    value, opt_state, loss1 = FIT_VALUE(state.value, state.value_opt_state, obs, target, jax.random.key(1), CFG)
    value, opt_state, loss2 = FIT_VALUE(value, opt_state, obs, target, jax.random.key(2), CFG)
    assert float(loss1) < before and float(loss2) < float(loss1)
    assert float(loss2) < 0.5 * before, (before, float(loss1), float(loss2))
    np.testing.assert_allclose(loss2, trpo.value_loss(value, obs, target), rtol=1e-6)
    with pytest.raises(ValueError):
        trpo.fit_value(state.value, state.value_opt_state, obs[:10], target[:10], jax.random.key(0), CFG)


def test_update_vmaps_over_seeds_as_the_slbo_loop_calls_it():
    """Two seeds, each its own state, batch, entropy coefficient and key, in one vmapped update: the
    same numbers as two separate updates."""
    keys = jax.random.split(jax.random.key(7), 2)
    states = [INIT(k, OBS, ACT, CFG) for k in keys]
    batches = [bandit_batch_jit(s.policy, jax.random.fold_in(k, 1)) for s, k in zip(states, keys)]
    coefs = jnp.asarray([CFG.entropy_coef, 0.0], jnp.float32)
    up_keys = jax.random.split(jax.random.key(8), 2)
    stack = lambda xs: jax.tree.map(lambda *l: jnp.stack(l), *xs)
    vmapped = jax.jit(jax.vmap(functools.partial(trpo.update, cfg=CFG)))
    new, stats = vmapped(stack(states), stack(batches), coefs, up_keys)
    for i in range(2):
        one, one_stats = UPDATE(states[i], batches[i], coefs[i], up_keys[i], CFG)
        chex_close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
        jax.tree.map(chex_close, jax.tree.map(lambda x: x[i], new.policy), one.policy)
        for k in ("kl", "surrogate_gain", "accepted", "step_fraction", "value_loss"):
            chex_close(stats[k][i], one_stats[k])
