"""Tests of SAC (ampo_jax.sac), each named for the property it proves.

Most tests share one small config (2 x 32 hidden) so the jitted ``update`` compiles once per config;
the brute-force references are written in numpy, one critic at a time, independently of the
stacked-einsum code under test.
"""

import dataclasses
import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ampo_jax import sac
from ampo_jax.buffers import Transition

OBS, ACT, B = 3, 2, 64
CFG = sac.SACConfig(hidden_sizes=(32, 32), batch_size=B)
UPDATE = jax.jit(sac.update, static_argnames="config")
INIT = jax.jit(sac.init, static_argnums=(1, 2, 3))
# Jitted once each: eager calls would compile every primitive separately (slow on 2 shared cores).
CRITIC_TARGET, ACTOR_LOSS, SAMPLE = (jax.jit(f, static_argnames="config") for f in
                                     (sac.critic_target, sac.actor_loss, sac.sample_action))
CRITIC_LOSS = jax.jit(sac.critic_loss)


def random_batch(seed, n=B, obs_dim=OBS, act_dim=ACT, terminated=None):
    rng = np.random.default_rng(seed)
    f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
    term = (rng.uniform(size=n) < 0.2) if terminated is None else np.broadcast_to(terminated, (n,))
    return Transition(obs=f(n, obs_dim), act=jnp.asarray(rng.uniform(-1, 1, (n, act_dim)), jnp.float32),
                     reward=f(n), next_obs=f(n, obs_dim), terminated=jnp.asarray(term, jnp.float32))


# ----- numpy references (float64, one net at a time) ------------------------------------------


def np_mlp(layers, x):
    """ReLU MLP from a list of (w [in, out], b [out]); no activation after the last layer."""
    h = np.asarray(x, np.float64)
    for i, (w, b) in enumerate(layers):
        h = h @ np.asarray(w, np.float64) + np.asarray(b, np.float64)
        if i < len(layers) - 1:
            h = np.maximum(h, 0.0)
    return h


def np_actor(actor, obs):
    out = np_mlp([(l["w"], l["b"]) for l in actor], obs)
    mean, log_std = np.split(out, 2, axis=-1)
    return mean, np.clip(log_std, -20.0, 2.0)


def np_critic(critic, j, obs, act):
    """Critic j alone: slice j of every stacked leaf."""
    return np_mlp([(l["w"][j], l["b"][j]) for l in critic], np.concatenate([obs, act], -1))[:, 0]


def np_tanh_gaussian_log_prob(u, mean, log_std):
    """Brute-force change of variables: log N(u; mean, std) - sum log(1 - tanh(u)^2)."""
    u, mean, log_std = (np.asarray(x, np.float64) for x in (u, mean, log_std))
    std = np.exp(log_std)
    gauss = -0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    return np.sum(gauss, -1) - np.sum(np.log(1.0 - np.tanh(u) ** 2), -1)


@pytest.fixture(scope="module")
def state0():
    return INIT(jax.random.PRNGKey(0), OBS, ACT, CFG)


# ----- the equations --------------------------------------------------------------------------


def test_critic_target_is_reward_when_terminated_and_bootstraps_through_truncation(state0):
    # Rows: 0, 1 terminated (target must be r exactly); 2 an ordinary step; 3 a time-limit truncated
    # step (stored with terminated = 0 and its true next_obs, so it bootstraps like row 2).
    obs = jnp.asarray([[0.1, -0.2, 0.3], [1.0, 0.5, -1.0], [0.0, 0.2, 0.4], [-0.7, 0.9, 0.1]], jnp.float32)
    next_obs = jnp.asarray([[0.2, -0.1, 0.2], [0.9, 0.6, -1.2], [0.3, 0.1, 0.5], [-0.6, 1.1, 0.0]], jnp.float32)
    reward = jnp.asarray([1.5, -2.0, 0.7, 0.3], jnp.float32)
    terminated = jnp.asarray([True, True, False, False])
    log_alpha = jnp.asarray(math.log(0.3), jnp.float32)
    # A target different from the critic, so a test cannot pass by using the wrong tree.
    target = jax.tree.map(lambda x: x * 1.5 + 0.01, state0.critic)
    key = jax.random.PRNGKey(7)
    y = np.asarray(CRITIC_TARGET(state0.actor, target, log_alpha, reward, next_obs, terminated, key, CFG))

    np.testing.assert_array_equal(y[:2], np.asarray(reward[:2]))  # y = r exactly when terminated

    # By hand: a' = tanh(mean + std * eps) with eps = normal(key) (sample_action's documented draw).
    mean, log_std = np_actor(state0.actor, next_obs)
    eps = np.asarray(jax.random.normal(key, mean.shape), np.float64)
    u = mean + np.exp(log_std) * eps
    log_pi = np_tanh_gaussian_log_prob(u, mean, log_std)
    q1, q2 = (np_critic(target, j, np.asarray(next_obs), np.tanh(u)) for j in (0, 1))
    expect = np.asarray(reward) + 0.99 * (np.minimum(q1, q2) - 0.3 * log_pi)
    np.testing.assert_allclose(y[2:], expect[2:], rtol=1e-5, atol=1e-5)
    assert abs(y[3] - reward[3]) > 1e-2  # the truncated row really bootstrapped


def test_critic_loss_is_sum_over_critics_of_half_mse(state0):
    b = random_batch(1)
    y = jnp.asarray(np.random.default_rng(2).normal(size=B), jnp.float32)
    loss, q = CRITIC_LOSS(state0.critic, b.obs, b.act, y)
    chex.assert_shape(q, (2, B))
    qs = [np_critic(state0.critic, j, np.asarray(b.obs), np.asarray(b.act)) for j in (0, 1)]
    expect = sum(0.5 * np.mean((qj - np.asarray(y)) ** 2) for qj in qs)
    np.testing.assert_allclose(float(loss), expect, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(q), np.stack(qs), rtol=1e-5, atol=1e-5)


def test_tanh_gaussian_log_prob_matches_bruteforce_change_of_variables():
    rng = np.random.default_rng(3)
    u, mean = rng.normal(size=(2, 50, 4)) * 2.0
    log_std = rng.uniform(-3, 1.5, size=(50, 4))
    got = sac.tanh_gaussian_log_prob(*(jnp.asarray(x, jnp.float32) for x in (u, mean, log_std)))
    chex.assert_shape(got, (50,))
    np.testing.assert_allclose(np.asarray(got), np_tanh_gaussian_log_prob(u, mean, log_std), rtol=1e-4, atol=1e-4)
    # Stable where the naive float32 formula gives log(0) = -inf: |u| = 20, log(1 - tanh^2) ~ 2(log 2 - |u|).
    big = sac.tanh_gaussian_log_prob(jnp.asarray([[20.0], [-20.0]]), jnp.zeros((2, 1)), jnp.zeros((2, 1)))
    gauss = -0.5 * 400.0 - 0.5 * math.log(2 * math.pi)
    np.testing.assert_allclose(np.asarray(big), gauss - 2 * (math.log(2) - 20.0), rtol=1e-6)
    assert np.float32(1.0) - np.tanh(np.float32(20.0)) ** 2 == 0.0  # the naive log would be -inf


def test_log_std_is_clipped_into_minus20_2(state0):
    actor = list(state0.actor)
    last = dict(actor[-1])
    last["b"] = jnp.asarray([0.0, 0.0, 50.0, -50.0], jnp.float32)  # [mean (2), log_std (2)]
    last["w"] = jnp.zeros_like(last["w"])
    actor[-1] = last
    obs = jnp.ones((5, OBS))
    mean, log_std = sac.actor_forward(tuple(actor), obs, CFG)
    np.testing.assert_array_equal(np.asarray(log_std), np.tile([2.0, -20.0], (5, 1)))
    _, log_std_free = sac.actor_forward(state0.actor, jnp.asarray(np.random.default_rng(4).normal(size=(100, OBS))), CFG)
    assert float(log_std_free.min()) >= -20.0 and float(log_std_free.max()) <= 2.0


def test_actor_loss_and_alpha_loss_equations(state0):
    b = random_batch(5)
    key, log_alpha = jax.random.PRNGKey(3), jnp.asarray(math.log(0.5), jnp.float32)
    loss, log_pi = ACTOR_LOSS(state0.actor, state0.critic, log_alpha, b.obs, key, CFG)
    a, log_pi2 = SAMPLE(state0.actor, b.obs, key, CFG)
    q = np.minimum(*(np_critic(state0.critic, j, np.asarray(b.obs), np.asarray(a)) for j in (0, 1)))
    np.testing.assert_allclose(float(loss), np.mean(0.5 * np.asarray(log_pi2) - q), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(log_pi), np.asarray(log_pi2), rtol=1e-6)
    # log_alpha parametrization: d J_alpha / d log_alpha = entropy - target_entropy, log pi stopped.
    g_alpha, g_logpi = jax.grad(sac.alpha_loss, argnums=(0, 1))(log_alpha, log_pi, -2.0)
    np.testing.assert_allclose(float(g_alpha), -float(jnp.mean(log_pi)) + 2.0, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(g_logpi), 0.0)
    # The actor's gradient does not reach the critics or alpha.
    g_c, g_la = jax.jit(jax.grad(lambda c, la: sac.actor_loss(state0.actor, c, la, b.obs, key, CFG)[0], argnums=(0, 1)))(
        state0.critic, log_alpha)
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(g_c)) and float(g_la) == 0.0


# ----- the update -----------------------------------------------------------------------------


def test_act_shapes_bounds_and_deterministic_is_tanh_mean(state0):
    obs = jnp.asarray(np.random.default_rng(6).normal(size=(4, 7, OBS)) * 5, jnp.float32)
    a = sac.act(state0, obs, jax.random.PRNGKey(0), deterministic=False, config=CFG)
    chex.assert_shape(a, (4, 7, ACT))
    assert float(jnp.abs(a).max()) <= 1.0
    det = sac.act(state0.actor, obs, None, deterministic=True, config=CFG)
    mean, _ = sac.actor_forward(state0.actor, obs, CFG)
    np.testing.assert_allclose(np.asarray(det), np.tanh(np.asarray(mean)), rtol=1e-6)
    # A traced `deterministic` selects between the two.
    f = jax.jit(lambda d: sac.act(state0, obs, jax.random.PRNGKey(0), deterministic=d, config=CFG))
    np.testing.assert_allclose(np.asarray(f(True)), np.asarray(det), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(f(False)), np.asarray(a), rtol=1e-6, atol=1e-6)


def test_polyak_target_after_one_update_is_exact_average(state0):
    old_target = jax.tree.map(lambda x: x + 0.05, state0.critic)  # differ from the critic
    state = state0.replace(target_critic=old_target)
    new, metrics = UPDATE(state, random_batch(7), jax.random.PRNGKey(1), config=CFG)
    tau = np.float32(CFG.tau)
    for t_old, c_new, t_new in zip(jax.tree.leaves(old_target), jax.tree.leaves(new.critic),
                                   jax.tree.leaves(new.target_critic)):
        expect = (np.float32(1.0) - tau) * np.asarray(t_old) + tau * np.asarray(c_new)
        np.testing.assert_allclose(np.asarray(t_new), expect, rtol=0, atol=2e-7)
    # init: the target starts as a copy of the critics; the update moved the critics.
    chex.assert_trees_all_equal(state0.target_critic, state0.critic)
    assert float(jnp.abs(new.critic[0]["w"] - state0.critic[0]["w"]).max()) > 1e-5
    assert int(new.step) == 1 and set(metrics) == {"q_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean"}
    chex.assert_rank(list(metrics.values()), 0)


def test_update_uses_pre_update_parameters_for_all_three_losses(state0):
    b, key = random_batch(8), jax.random.PRNGKey(2)
    new, m = UPDATE(state0, b, key, config=CFG)
    k_target, k_actor = jax.random.split(key)
    y = CRITIC_TARGET(state0.actor, state0.target_critic, state0.log_alpha, b.reward, b.next_obs,
                          b.terminated, k_target, CFG)
    q_loss, q = CRITIC_LOSS(state0.critic, b.obs, b.act, y)
    pi_loss, log_pi = ACTOR_LOSS(state0.actor, state0.critic, state0.log_alpha, b.obs, k_actor, CFG)
    np.testing.assert_allclose(float(m["q_loss"]), float(q_loss), rtol=1e-5)
    np.testing.assert_allclose(float(m["actor_loss"]), float(pi_loss), rtol=1e-5)
    np.testing.assert_allclose(float(m["entropy"]), -float(jnp.mean(log_pi)), rtol=1e-5)
    np.testing.assert_allclose(float(m["q_mean"]), float(jnp.mean(q)), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(m["alpha"]), float(jnp.exp(new.log_alpha)), rtol=1e-6)


@pytest.mark.parametrize("log_std_bias, direction", [(0.0, -1), (-4.0, +1)])
def test_temperature_moves_toward_target_entropy(state0, log_std_bias, direction):
    # target_entropy = -1 (CFG). The initial policy (std ~ 1) has entropy above it: alpha must fall.
    # With the actor's log-std bias at -4 (std ~ 0.02) the entropy is about 2 * (-4 + 1.4) = -5,
    # below it: alpha must rise. (The entropy is moved rather than the target, so one compile serves.)
    last = dict(state0.actor[-1], b=state0.actor[-1]["b"].at[ACT:].set(log_std_bias))
    state = state0.replace(actor=state0.actor[:-1] + (last,))
    alphas, entropies = [], []
    for i in range(20):
        state, m = UPDATE(state, random_batch(100 + i), jax.random.PRNGKey(i), config=CFG)
        alphas.append(float(m["alpha"]))
        entropies.append(float(m["entropy"]))
    assert all((e - CFG.target_entropy) * direction < 0 for e in entropies), entropies
    steps = np.diff([1.0] + alphas)
    assert np.all(steps * direction > 0), alphas  # monotone every update
    # Adam with a gradient of constant sign moves log_alpha by about lr per step.
    np.testing.assert_allclose(math.log(alphas[-1]), direction * 20 * CFG.alpha_lr, rtol=0.1)


def test_twin_critics_differ_and_target_uses_their_minimum(state0):
    c = state0.critic
    for layer in c:  # independent draws (biases start at 0 in both, as in the reference)
        w = np.asarray(layer["w"])
        assert np.mean(np.abs(w[0] - w[1])) > 0.3 * np.mean(np.abs(w[0])), "critics share weights"
    b, key = random_batch(9, terminated=0.0), jax.random.PRNGKey(4)
    q = sac.critic_apply(c, b.obs, b.act)
    assert float(jnp.abs(q[0] - q[1]).mean()) > 1e-3
    target_fn = lambda t: CRITIC_TARGET(state0.actor, t, state0.log_alpha, b.reward, b.next_obs,
                                            b.terminated, key, CFG)
    only = lambda j: jax.tree.map(lambda x: jnp.stack([x[j], x[j]]), c)  # both slots = critic j
    for j in (0, 1):
        t = c[:-1] + ({"w": c[-1]["w"], "b": c[-1]["b"].at[j].add(10.0)},)  # critic j is 10 higher
        np.testing.assert_allclose(np.asarray(target_fn(t)), np.asarray(target_fn(only(1 - j))), rtol=1e-6, atol=1e-6)
    # And without the shift the target is strictly below what either critic alone gives on some rows.
    y, y0, y1 = target_fn(c), target_fn(only(0)), target_fn(only(1))
    np.testing.assert_allclose(np.asarray(y), np.minimum(np.asarray(y0), np.asarray(y1)), rtol=1e-6, atol=1e-6)
    assert bool(jnp.any(y < y0 - 1e-4)) and bool(jnp.any(y < y1 - 1e-4))


def stack(*trees):
    return jax.tree.map(lambda *x: np.stack(x), *jax.device_get(trees))


def row(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def test_vmapped_update_over_two_seeds_equals_separate_updates():
    keys = jax.random.split(jax.random.PRNGKey(11), 2)
    inits = [INIT(k, OBS, ACT, CFG) for k in keys]
    batches = [random_batch(12), random_batch(13)]
    ukeys = jax.random.split(jax.random.PRNGKey(14), 2)
    vnew, vm = jax.device_get(jax.jit(jax.vmap(functools.partial(sac.update, config=CFG)))(
        stack(*inits), stack(*batches), ukeys))
    for i in range(2):
        new_i, m_i = jax.device_get(UPDATE(inits[i], batches[i], ukeys[i], config=CFG))
        chex.assert_trees_all_close(row(vnew, i), new_i, rtol=1e-5, atol=1e-6)
        chex.assert_trees_all_close(row(vm, i), m_i, rtol=1e-5, atol=1e-6)
    assert float(np.abs(vnew.critic[0]["w"][0] - vnew.critic[0]["w"][1]).max()) > 1e-2  # seeds differ


@pytest.mark.slow
def test_vmapped_init_equals_separate_inits():
    keys = jax.random.split(jax.random.PRNGKey(11), 2)
    states = jax.device_get(jax.jit(jax.vmap(lambda k: sac.init(k, OBS, ACT, CFG)))(keys))
    for i in range(2):
        chex.assert_trees_all_close(row(states, i), jax.device_get(INIT(keys[i], OBS, ACT, CFG)))


def test_learns_one_step_bandit_optimum(seed=0):
    # reward = -|a - 0.5|^2 (2-d action), every step terminal: Q(s, a) = r(a), optimal action 0.5.
    # Paper learning rates and network shapes of CFG (so the compiled UPDATE is reused), but alpha
    # starts at 0.1: with alpha = 1 the soft optimum pi ~ exp(r / alpha) is so broad on [-1, 1] that
    # tanh(mean) settles well short of 0.5 (about 0.36 in a 1-d run). Seeds 1-3 pass too.
    state = INIT(jax.random.PRNGKey(seed), OBS, ACT, CFG)
    state = state.replace(log_alpha=jnp.asarray(math.log(0.1), jnp.float32))
    rng = np.random.default_rng(seed)
    obs = np.ones((B, OBS), np.float32)
    q_losses = []
    for i in range(1500):
        a = rng.uniform(-1.0, 1.0, (B, ACT)).astype(np.float32)  # uniform replay data
        batch = Transition(obs=obs, act=a, reward=-np.sum(np.square(a - 0.5), -1), next_obs=obs,
                          terminated=np.ones(B, np.float32))
        state, m = UPDATE(state, batch, jax.random.PRNGKey(1000 + i), config=CFG)
        q_losses.append(m["q_loss"])
    a_det = np.asarray(sac.act(state, jnp.ones((OBS,)), None, deterministic=True, config=CFG))
    assert np.all(np.abs(a_det - 0.5) < 0.1), a_det
    q_losses = np.asarray(jax.device_get(q_losses))
    q_first, q_last = q_losses[:10].mean(), q_losses[-10:].mean()
    assert q_last < 0.01 * q_first, (q_first, q_last)
