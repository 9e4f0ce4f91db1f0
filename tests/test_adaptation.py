"""AMPO's adaptation: the estimators against references, the critic against a known W1, and what each
variant may and may not change."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ampo_jax import adaptation as A
from ampo_jax import algorithms
from ampo_jax import dynamics as D
from ampo_jax import nets


def brute_force_mmd2(x, y, sigmas):
    """The unbiased MMD^2 by explicit double loops in NumPy (float64)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    k = lambda a, b: sum(np.exp(-np.sum((a - b) ** 2) / (2 * s * s)) for s in sigmas)
    n, m = len(x), len(y)
    kxx = sum(k(x[i], x[j]) for i in range(n) for j in range(n) if i != j) / (n * (n - 1))
    kyy = sum(k(y[i], y[j]) for i in range(m) for j in range(m) if i != j) / (m * (m - 1))
    kxy = sum(k(x[i], y[j]) for i in range(n) for j in range(m)) / (n * m)
    return kxx + kyy - 2 * kxy


def test_mmd2_unbiased_matches_brute_force_double_loop():
    kx, ky = jax.random.split(jax.random.PRNGKey(0))
    x = jax.random.normal(kx, (12, 3))
    y = jax.random.normal(ky, (9, 3)) * 0.7 + 0.4
    for sigmas in (A.MMD_SIGMAS, (0.5,), (1.0, 2.0)):
        got = float(A.mmd2_unbiased(x, y, sigmas))
        np.testing.assert_allclose(got, brute_force_mmd2(x, y, sigmas), rtol=1e-4, atol=1e-6)


def test_mmd2_near_zero_for_one_distribution_and_grows_with_shift():
    kx, ky = jax.random.split(jax.random.PRNGKey(1))
    x = jax.random.normal(kx, (400, 2))
    noise = jax.random.normal(ky, (400, 2))
    values = [float(A.mmd2_unbiased(x, noise + shift, (1.0, 5.0))) for shift in (0.0, 0.25, 0.5, 1.0, 2.0)]
    assert abs(values[0]) < 0.01  # unbiased: fluctuates around 0, may be slightly negative
    assert all(b > a for a, b in zip(values, values[1:])), values
    assert values[-1] > 50 * abs(values[0])


def test_gradient_penalty_zero_for_unit_norm_linear_critic_and_exact_otherwise():
    E, B, F = 3, 16, 5
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(2), 4)
    w = jax.random.normal(k1, (E, F))
    w = w / jnp.linalg.norm(w, axis=-1, keepdims=True)  # each member's critic h -> w_e . h, |w_e| = 1
    h_real, h_sim = jax.random.normal(k2, (E, B, F)), jax.random.normal(k3, (E, B, F)) + 3.0
    linear = lambda scale: (lambda h: scale * jnp.einsum("ebf,ef->eb", h, w))
    np.testing.assert_allclose(A.gradient_penalty(linear(1.0), h_real, h_sim, k4, "sample"), 0.0, atol=1e-5)
    # gradient norm 2 everywhere: (2 - 1)^2 = 1 for every sample
    np.testing.assert_allclose(A.gradient_penalty(linear(2.0), h_real, h_sim, k4, "sample"), 1.0, rtol=1e-5)
    # the batch-axis norm of the same critic, by hand: feature f's gradient is scale * w_ef for all B
    # interpolates, so its norm over the batch is scale * |w_ef| * sqrt(B)
    for scale in (1.0, 2.0):
        by_hand = np.mean((scale * np.abs(np.asarray(w)) * np.sqrt(B) - 1.0) ** 2, axis=-1)
        np.testing.assert_allclose(A.gradient_penalty(linear(scale), h_real, h_sim, k4, "batch"), by_hand, rtol=1e-5)


@pytest.mark.parametrize("norm", A.GP_NORMS)
def test_gradient_penalty_matches_per_interpolate_gradients_of_a_tiny_critic(norm):
    """A 2-member critic 3 -> 4 ReLU -> 1 on 5 interpolates: each interpolate's gradient taken alone
    (jax.grad of the one-row critic), then both norms in NumPy, against ``gradient_penalty``."""
    E, B, F = 2, 5, 3
    critic = A.critic_init(jax.random.PRNGKey(12), E, F, 4)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(13), 3)
    h_real, h_sim = jax.random.normal(k1, (E, B, F)), jax.random.normal(k2, (E, B, F)) + 1.0
    u = np.asarray(jax.random.uniform(k3, (E, B, 1)))  # gradient_penalty's draw from k3
    h_hat = np.asarray(h_sim) + u * (np.asarray(h_real) - np.asarray(h_sim))
    one_row = lambda e, h: A.critic_apply(jax.tree.map(lambda x: x[e:e + 1], critic), h[None, None])[0, 0]
    g = np.array([[np.asarray(jax.grad(one_row, argnums=1)(e, h_hat[e, i])) for i in range(B)] for e in range(E)])
    if norm == "sample":
        expected = np.mean((np.sqrt(np.sum(g ** 2, axis=2)) - 1.0) ** 2, axis=1)  # over features, per sample
    else:
        expected = np.mean((np.sqrt(np.sum(g ** 2, axis=1)) - 1.0) ** 2, axis=1)  # over the batch, per feature
    got = A.gradient_penalty(lambda h: A.critic_apply(critic, h), h_real, h_sim, k3, norm)
    np.testing.assert_allclose(got, expected, rtol=1e-4)


def test_critic_init_truncated_normal_is_the_reference_one():
    """Weights within two std of 0, std 1 / (2 sqrt(fan_in)) before truncation (0.8796 of it after),
    biases 0, members drawn independently; Glorot's are U(-l, l), l = sqrt(6 / (fan_in + fan_out))."""
    glorot = A.critic_init(jax.random.PRNGKey(14), 7, 200, 100, "glorot")
    for layer, (fan_in, fan_out) in zip(glorot, ((200, 100), (100, 1))):
        lim = np.sqrt(6.0 / (fan_in + fan_out))
        w = np.asarray(layer["w"])
        assert np.abs(w).max() <= lim and np.abs(w).max() > 0.95 * lim
        np.testing.assert_allclose(w.std(), lim / np.sqrt(3.0), rtol=0.05)
    critic = A.critic_init(jax.random.PRNGKey(14), 7, 200, 100, "truncated_normal")
    for layer, fan_in in zip(critic, (200, 100)):
        w, std = np.asarray(layer["w"]), 1.0 / (2.0 * np.sqrt(fan_in))
        assert np.abs(w).max() <= 2 * std * (1 + 1e-6)
        np.testing.assert_allclose(w.std(), 0.8796 * std, rtol=0.05 if fan_in == 100 else 0.02)
        assert not np.any(np.asarray(layer["b"]))
    assert not np.array_equal(critic[0]["w"][0], critic[0]["w"][1])


def test_critic_loss_is_the_mean_over_members_plus_decay():
    cfg = A.AdaptConfig(critic_weight_decay=0.01)
    critic = A.critic_init(jax.random.PRNGKey(15), 3, 4, 5)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(16), 3)
    h_real, h_sim = jax.random.normal(k1, (3, 8, 4)), jax.random.normal(k2, (3, 8, 4)) - 0.5
    total, (l_wd, gp) = A.critic_loss(critic, h_real, h_sim, k3, cfg)
    per_member = cfg.gp_weight * np.asarray(gp) - np.asarray(l_wd)
    decay = 0.01 * 0.5 * sum(float(np.sum(np.asarray(layer["w"]) ** 2)) for layer in critic)
    np.testing.assert_allclose(float(total), per_member.mean() + decay, rtol=1e-5)


def test_bad_gp_norm_or_critic_init_is_refused():
    with pytest.raises(ValueError, match="adapt.gp_norm must be one of sample, batch, got 'l2'"):
        A.AdaptConfig(gp_norm="l2")
    with pytest.raises(ValueError, match="adapt.critic_init must be one of glorot, truncated_normal, got 'he'"):
        A.AdaptConfig(critic_init="he")


@pytest.mark.parametrize("norm", A.GP_NORMS)
def test_critic_estimates_w1_between_shifted_gaussians_within_10_percent(norm):
    """Three members, each its own pair of 1-d Gaussians N(d, 1) vs N(0, 1) with d = 0.5, 1, 2:
    W1 = d. Each member's critic must find its own d: with the paper's per-sample norm the estimate
    is d; the reference code's batch-axis norm holds the gradient's norm over the B = 256
    interpolates to 1, so its critic's slope is 1 / sqrt(B) and its estimate d / 16."""
    d = jnp.array([0.5, 1.0, 2.0])
    cfg = A.AdaptConfig(learning_rate=1e-3, gp_norm=norm)
    critic = A.critic_init(jax.random.PRNGKey(3), 3, 1, 100)
    state = A.AdaptState(critic=critic, critic_opt=optax.adam(cfg.learning_rate).init(critic), real_opt=(), sim_opt=())

    def sample(key, n):
        k_r, k_s = jax.random.split(key)
        return (jax.random.normal(k_r, (3, n, 1)) + d[:, None, None], jax.random.normal(k_s, (3, n, 1)))

    @jax.jit
    def train(state, key):
        def body(state, k):
            k_data, k_gp = jax.random.split(k)
            h_r, h_s = sample(k_data, 256)
            return A.critic_step(state, h_r, h_s, k_gp, cfg)[0], None
        return jax.lax.scan(body, state, jax.random.split(key, 3000))[0]

    state = train(state, jax.random.PRNGKey(4))
    h_r, h_s = sample(jax.random.PRNGKey(5), 20000)
    w1 = A.wasserstein_loss(A.critic_apply(state.critic, h_r), A.critic_apply(state.critic, h_s))
    np.testing.assert_allclose(w1, d if norm == "sample" else d / 16.0, rtol=0.10)


# ----------------------------------------------------------------------------------------------
# adapt(): the extractors, on a small model and synthetic shifted inputs
# ----------------------------------------------------------------------------------------------

DC = D.DynamicsConfig(hidden_sizes=(16, 16), weight_decays=(0.0, 0.0, 0.0), ensemble_size=3, num_elites=2)
# the paper's per-sample norm and Glorot weights, not the defaults (the reference code's): in this
# synthetic setting the reference choices make the extractors raise W1 (docs/design.md, "The
# gradient penalty's norm"), so the mechanism tests below pin the choices under which it works here
CFG = A.AdaptConfig(batch_size=64, critic_hidden=32, learning_rate=1e-3, mmd_learning_rate=1e-3,
                    gp_norm="sample", critic_init="glorot")
# the instrument that measures W1 before and after an adaptation: a fresh critic with the paper's
# per-sample norm, whose estimate is W1 itself (the batch-axis norm's is W1 / sqrt(B))
MEASURE = CFG


def _samplers(shift):
    def sample_real(key):
        return jax.random.normal(key, (3, 64, 5))

    def sample_sim(key):
        return jax.random.normal(key, (3, 64, 5)) + shift

    return sample_real, sample_sim


@functools.lru_cache(maxsize=None)
def _adapt_program(loss, extractors):
    """One compiled adaptation per variant: the step count is an argument (traced, as in the epoch)."""
    model = D.init(jax.random.PRNGKey(6), 3, 2, DC)
    variant = algorithms.Variant(loss, extractors)
    sample_real, sample_sim = _samplers(2.0)
    run = jax.jit(lambda state, steps, key: A.adapt(state, model.params, sample_real, sample_sim, steps, key, CFG,
                                                    variant, DC.weight_decays))
    return model, variant, run


@functools.lru_cache(maxsize=None)
def _adapted(loss, extractors, steps):
    model, variant, run = _adapt_program(loss, extractors)
    state = A.init(jax.random.PRNGKey(7), model.params, CFG, variant)
    return model, state, run(state, jnp.int32(steps), jax.random.PRNGKey(8))


def _same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@functools.partial(jax.jit, static_argnums=3)
def _fresh_critic(real, sim, state, n_steps):
    """``n_steps`` critic steps from ``state`` on fixed extractors ``real`` and ``sim`` (arguments, so
    one compile serves every pair of extractors)."""
    sample_real, sample_sim = _samplers(2.0)

    def body(state, k):
        k_r, k_s, k_gp = jax.random.split(k, 3)
        h_real, h_sim = D.features(real, sample_real(k_r)), D.features(sim, sample_sim(k_s))
        return A.critic_step(state, h_real, h_sim, k_gp, MEASURE)[0], None

    return jax.lax.scan(body, state, jax.random.split(jax.random.PRNGKey(10), n_steps))[0]


def fresh_critic_estimates(real, sim, steps=300):
    """(W1, MMD^2) between real inputs through extractor ``real`` and simulated inputs through
    ``sim``, the W1 from a critic trained from scratch for ``steps`` x critic_steps steps on these
    fixed extractors (so that before/after comparisons do not depend on the adaptation's critic)."""
    sample_real, sample_sim = _samplers(2.0)
    critic = A.critic_init(jax.random.PRNGKey(9), 3, DC.hidden_sizes[-1], CFG.critic_hidden, MEASURE.critic_init)
    state = A.AdaptState(critic=critic, critic_opt=optax.adam(CFG.learning_rate).init(critic), real_opt=(), sim_opt=())
    state = _fresh_critic(real, sim, state, steps * CFG.critic_steps)
    k_r, k_s = jax.random.split(jax.random.PRNGKey(11))
    hr, hs = D.features(real, sample_real(k_r)), D.features(sim, sample_sim(k_s))
    w1 = float(jnp.mean(A.wasserstein_loss(A.critic_apply(state.critic, hr), A.critic_apply(state.critic, hs))))
    return w1, float(jnp.mean(A.mmd_members(hr, hs, CFG.mmd_sigmas)))


@pytest.mark.parametrize("extractors", ["two", "frozen_real"])
def test_wgan_adaptation_lowers_w1_between_shifted_inputs(extractors):
    """Inputs shifted by 2 in every dim: a fresh critic's W1 estimate between the features falls
    from 0.43 to 0.20 (two extractors) or 0.16 (real one frozen) after 300 adaptation iterations."""
    model, _, (_, (real, sim), _, m) = _adapted("wgan", extractors, 300)
    start = model.params.features
    w1_before, _ = fresh_critic_estimates(start, start)
    w1_after, _ = fresh_critic_estimates(real, sim)
    assert w1_before > 0.3
    assert w1_after < 0.6 * w1_before, (w1_before, w1_after)
    assert float(m["adapt_steps"]) == 300 and np.isfinite(float(m["critic_loss"]))


def test_mmd_adaptation_lowers_mmd():
    """The same shifted inputs: MMD^2 between the features falls from 0.38 to 0.003."""
    model, _, (_, (real, sim), _, m) = _adapted("mmd", "two", 300)
    start = model.params.features
    _, mmd_before = fresh_critic_estimates(start, start, steps=1)
    _, mmd_after = fresh_critic_estimates(real, sim, steps=1)
    assert mmd_before > 0.3
    assert mmd_after < 0.1 * mmd_before, (mmd_before, mmd_after)
    assert np.isnan(float(m["wasserstein"])) and np.isnan(float(m["critic_loss"]))
    assert np.isfinite(float(m["extractor_loss"]))


@pytest.mark.parametrize("loss,extractors", [("wgan", "two"), ("wgan", "shared"), ("wgan", "frozen_real"),
                                             ("mmd", "two"), ("monitor", "two")])
def test_variants_move_only_the_extractors_they_own(loss, extractors):
    model, state, (new_state, (real, sim), decoder, m) = _adapted(loss, extractors, 20)
    start = model.params.features
    if loss == "monitor":
        assert _same(real, start) and _same(sim, start)
        assert float(m["adapt_steps"]) == 0 and np.isnan(float(m["extractor_loss"]))
    else:
        assert not _same(sim, start)
        assert float(m["adapt_steps"]) == 20
    if extractors == "frozen_real":
        assert _same(real, start)
    elif extractors == "shared":
        assert _same(real, sim)
    elif loss != "monitor":
        assert not _same(real, start) and not _same(real, sim)
    critic_moved = not _same(new_state.critic, state.critic)
    assert critic_moved == (loss != "mmd")  # the MMD variant has no critic to train


def test_zero_steps_changes_nothing():
    model, state, (new_state, (real, sim), decoder, m) = _adapted("wgan", "two", 0)
    assert _same(real, model.params.features) and _same(sim, model.params.features)
    assert _same(new_state.critic, state.critic)
    assert float(m["adapt_steps"]) == 0


def test_adapt_config_rejects_bad_values():
    with pytest.raises(ValueError, match="adapt.steps"):
        A.AdaptConfig(steps=(1, 2))
    with pytest.raises(ValueError, match="adapt.steps"):
        A.AdaptConfig(steps=(30, 0, 100, 1000))
    with pytest.raises(ValueError, match="adapt.batch_size"):
        A.AdaptConfig(batch_size=1)
    assert A.AdaptConfig(steps=(7,)).schedule == (0, 1, 7, 7)
    assert A.AdaptConfig(steps=(0, 30, 100, 1000)).schedule == (0, 30, 100, 1000)


@pytest.mark.parametrize("loss", ["wgan", "mmd"])
def test_the_extractor_step_reuses_the_last_critic_minibatch(loss):
    """Each sampler runs once per WGAN iteration (the critic steps' stacked draw, whose last minibatch
    the extractor step then uses, as the reference code) and once per MMD iteration."""
    calls = {"real": 0, "sim": 0}
    sample_real, sample_sim = _samplers(2.0)

    def counted(name, sampler):
        def sample(key):
            calls[name] += 1  # at trace time: one call site per draw in the iteration
            return sampler(key)
        return sample

    model = D.init(jax.random.PRNGKey(6), 3, 2, DC)
    variant = algorithms.Variant(loss, "two")
    state = A.init(jax.random.PRNGKey(7), model.params, CFG, variant)
    iteration = A.make_iteration(model.params, counted("real", sample_real), counted("sim", sample_sim),
                                 jax.random.PRNGKey(8), CFG, variant, DC.weight_decays)
    jax.eval_shape(lambda c: iteration(0, c), A.iteration_start(state, model.params))
    assert calls == {"real": 1, "sim": 1}


def _recomputed_wgan_iteration(i, c, variant, sample_real, sample_sim, key):
    """One WGAN iteration written out plainly: the critic steps one by one on features taken per
    minibatch, then the extractor step's loss recomputed from its inputs and differentiated whole."""
    state, real, sim = c.state, c.real, c.sim
    k_r, k_s, k_gp = jax.random.split(jax.random.split(jax.random.fold_in(key, i), 3)[0], 3)
    n = CFG.critic_steps
    x_r, x_s = jax.vmap(sample_real)(jax.random.split(k_r, n)), jax.vmap(sample_sim)(jax.random.split(k_s, n))
    for j, k in enumerate(jax.random.split(k_gp, n)):
        state, _ = A.critic_step(state, D.features(real, x_r[j]), D.features(sim, x_s[j]), k, CFG)

    def loss(params):
        r, s = params
        r = s if variant.extractors == "shared" else r
        c_r, c_s = A.critic_apply(state.critic, D.features(r, x_r[-1])), A.critic_apply(state.critic, D.features(s, x_s[-1]))
        return jnp.mean(A.wasserstein_loss(c_r, c_s))

    e_loss, (g_real, g_sim) = jax.value_and_grad(loss)((real, sim))
    adam = optax.adam(CFG.learning_rate)
    sim, sim_opt = nets.apply_gradients(adam, g_sim, state.sim_opt, sim)
    if variant.extractors == "two":
        real, real_opt = nets.apply_gradients(adam, g_real, state.real_opt, real)
        state = state.replace(real_opt=real_opt)
    elif variant.extractors == "shared":
        real = sim
    return c._replace(state=state.replace(sim_opt=sim_opt), real=real, sim=sim, extractor_loss=e_loss)


@pytest.mark.parametrize("extractors", ["two", "shared", "frozen_real"])
def test_a_wgan_iteration_equals_the_one_that_recomputes_the_extractor_steps_forward_pass(extractors):
    """The extractor step runs the pullback of the last critic step's forward pass (``jax.vjp``)
    instead of a second forward pass: three iterations give the extractors, the critic and the loss
    that recomputing gives, to float rounding."""
    model = D.init(jax.random.PRNGKey(6), 3, 2, DC)
    variant = algorithms.Variant("wgan", extractors)
    sample_real, sample_sim = _samplers(2.0)
    key = jax.random.PRNGKey(8)
    iteration = A.make_iteration(model.params, sample_real, sample_sim, key, CFG, variant, DC.weight_decays)
    ours = theirs = A.iteration_start(A.init(jax.random.PRNGKey(7), model.params, CFG, variant), model.params)
    for i in range(3):
        ours = jax.jit(iteration)(i, ours)
        theirs = jax.jit(functools.partial(_recomputed_wgan_iteration, variant=variant, sample_real=sample_real,
                                           sample_sim=sample_sim, key=key))(i, theirs)
    assert not _same(ours.sim, model.params.features)
    for name in ("real", "sim", "extractor_loss"):
        for a, b in zip(jax.tree.leaves(getattr(ours, name)), jax.tree.leaves(getattr(theirs, name))):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=name)
    for a, b in zip(jax.tree.leaves(ours.state), jax.tree.leaves(theirs.state)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


DECAYING = D.DynamicsConfig(hidden_sizes=(16, 16), weight_decays=(0.1, 0.2, 0.3), ensemble_size=3, num_elites=2)


def test_copy_decay_is_the_models_weight_decay_with_gradient_c_times_w():
    p = D.init(jax.random.PRNGKey(12), 3, 2, DECAYING).params
    decays = DECAYING.weight_decays
    value = A.copy_decay(p.features, p.decoder["w"], decays)
    ws = [layer["w"] for layer in p.features] + [p.decoder["w"]]
    brute = sum(c * 0.5 * np.sum(np.asarray(w, np.float64) ** 2) for c, w in zip(decays, ws))
    np.testing.assert_allclose(float(value), brute, rtol=1e-5)
    np.testing.assert_allclose(float(value), float(D.weight_decay_loss(p, DECAYING)), rtol=1e-6)
    g_features, g_decoder = jax.grad(A.copy_decay, argnums=(0, 1))(p.features, p.decoder["w"], decays)
    for layer, g, c in zip(p.features, g_features, decays):
        np.testing.assert_allclose(g["w"], c * layer["w"], rtol=1e-6)
        assert not np.any(g["b"])  # weights only, as the model's own decay
    np.testing.assert_allclose(g_decoder, decays[-1] * p.decoder["w"], rtol=1e-6)
    with pytest.raises(ValueError, match="adapt.mmd_decay needs one decay coefficient per model layer"):
        A.copy_decay(p.features, p.decoder["w"], decays[:1])


@pytest.mark.parametrize("mmd_decay", [True, False])
def test_mmd_decay_moves_the_decoder_weights_by_adam_steps_and_nothing_else(mmd_decay):
    """With the reference code's decay the decoder's only gradient is c * W, so Adam's first step moves
    every decoder weight by the learning rate towards 0 (m / sqrt(v) = sign(g)); 300 steps shrink the
    decoder, and its biases and log-variance bounds never move. Without it the decoder is untouched."""
    model = D.init(jax.random.PRNGKey(13), 3, 2, DECAYING)
    cfg, variant = dataclasses.replace(CFG, mmd_decay=mmd_decay), algorithms.Variant("mmd", "two")
    state = A.init(jax.random.PRNGKey(14), model.params, cfg, variant)
    assert (state.decoder_opt is not None) == mmd_decay
    run = jax.jit(lambda state, steps: A.adapt(state, model.params, *_samplers(2.0), steps, jax.random.PRNGKey(15),
                                               cfg, variant, DECAYING.weight_decays))
    w = np.asarray(model.params.decoder["w"], np.float64)
    (_, _, one, _), (_, _, many, _) = run(state, jnp.int32(1)), run(state, jnp.int32(300))
    for decoder in (one, many):
        for name in ("b", "max_logvar", "min_logvar"):
            assert np.array_equal(decoder[name], model.params.decoder[name]), name
    if mmd_decay:
        g = DECAYING.weight_decays[-1] * w
        np.testing.assert_allclose(one["w"], w - cfg.mmd_learning_rate * g / (np.abs(g) + 1e-8), rtol=1e-5, atol=1e-8)
        ratio = np.linalg.norm(many["w"]) / np.linalg.norm(w)
        assert ratio < 0.5, ratio  # lr 1e-3 x 300 steps against weights of std ~0.1
    else:
        assert np.array_equal(one["w"], w) and np.array_equal(many["w"], w)
