"""SLBO's multi-step model loss as an option of the dynamics ensemble (``DynamicsConfig.loss``):
the loss against a brute-force unroll, which rows continue, that it trains what it should, that
the default "nll" trains exactly as before, ``train_steps``, and the CLI's refusal of a bad value."""

import csv
import dataclasses
import hashlib
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ampo_jax import cli
from ampo_jax import dynamics as dyn
from ampo_jax import model_training as mt
from ampo_jax.buffers import Transition

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "golden"))
import record  # noqa: E402
import smoke_runs  # noqa: E402

OBS, ACT, H = 3, 1, 3
TINY = dyn.DynamicsConfig(ensemble_size=2, num_elites=1, hidden_sizes=(8, 8), weight_decays=(1e-4,) * 3,
                          batch_size=4, holdout_ratio=0.0, loss="multistep", multistep_h=H)
PREPARE = jax.jit(mt.prepare, static_argnames="config")
WINDOWS = jax.jit(mt.windows, static_argnames="config")


def f32(x):
    return jnp.asarray(np.asarray(x, np.float32))


def episodes_buffer(seed=0):
    """12 rows: episode A rows 0-3 (row 3 terminal), B rows 4-7 (row 7 cut by the time limit:
    terminated 0, its true next_obs, then a reset), C rows 8-10; row 11 is an empty slot (NaN)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(12, OBS))
    next_obs = np.roll(obs, -1, axis=0)  # within an episode row i ends where row i+1 starts
    next_obs[3] = rng.normal(size=OBS)  # the terminal state; row 4 is a reset
    next_obs[7] = rng.normal(size=OBS)  # the time-limit cut's true next state; row 8 is a reset
    term = np.zeros(12)
    term[3] = 1
    data = dict(obs=obs, act=rng.normal(size=(12, ACT)), reward=rng.normal(size=12), next_obs=next_obs,
                terminated=term)
    for v in data.values():
        v[11] = np.nan
    return {k: f32(v) for k, v in data.items()}, 11


def brute_force_loss(layers, dec_w, dec_b, data, size, starts, valid):
    """The multi-step loss by its definition in float64 NumPy, one member, window and step at a time.
    Continuation and the normalizers are read off the raw buffer here, not from dynamics."""
    d = {k: np.asarray(v, np.float64) for k, v in data.items()}
    x_raw = np.concatenate([d["obs"], d["act"]], -1)[:size]
    y = np.concatenate([d["reward"][:, None], d["next_obs"] - d["obs"]], -1)[:size]
    n_mean, n_std = x_raw.mean(0), x_raw.std(0)
    n_std = np.where(n_std < 1e-6, 1.0, n_std)
    t_std = y.std(0)
    t_std = np.where(t_std < 1e-6, 1.0, t_std)

    def continues(i):
        return i + 1 < size and d["terminated"][i] == 0 and np.all(d["obs"][i + 1] == d["next_obs"][i])

    def mean_prediction(m, s, a):
        h = (np.concatenate([s, a]) - n_mean) / n_std
        for layer in layers:
            z = h @ layer["w"][m] + layer["b"][m]
            h = z / (1 + np.exp(-z))  # swish
        return (h @ dec_w[m] + dec_b[m])[:1 + OBS]

    per_member = []
    for m, member_starts in enumerate(starts):
        windows = []
        for i, ok in zip(member_starts, valid):
            if not ok:
                continue
            s, steps = d["obs"][i], []
            for j in range(H):
                row = i + j
                if row >= size:
                    break
                mu = mean_prediction(m, s, d["act"][row])
                steps.append(np.sqrt(np.mean(np.square((mu - y[row]) / t_std))))
                s = s + mu[1:] if continues(row) else d["obs"][row + 1]
            windows.append(sum(steps) / len(steps))
        per_member.append(sum(windows) / len(windows))
    return np.stack(per_member)


def test_continues_on_a_hand_built_buffer_stops_at_terminal_time_limit_and_last_row():
    data, size = episodes_buffer()
    cont = np.asarray(dyn.continues(data, jnp.int32(size)))
    want = np.ones(12, bool)
    want[[3, 7, 10, 11]] = False  # terminal, time-limit cut (terminated 0), the last filled row, empty
    np.testing.assert_array_equal(cont, want)
    assert float(data["terminated"][7]) == 0  # the cut is caught by the chaining test alone
    # a full buffer's last row never continues (no wrap-around)
    full = {k: v[:8] for k, v in data.items()}
    assert not bool(dyn.continues(full, jnp.int32(8))[7])


def test_multistep_loss_and_its_gradient_equal_a_float64_brute_force_unroll_and_its_finite_differences():
    data, size = episodes_buffer()
    state = dyn.init(jax.random.PRNGKey(3), OBS, ACT, TINY)
    d = PREPARE(data, jnp.int32(size), tuple(jax.random.split(jax.random.PRNGKey(4))), config=TINY)
    # member 0: across the terminal, across the time-limit cut, past the last row, plain (masked out)
    starts = np.array([[2, 6, 9, 0], [5, 1, 8, 3]])
    valid = np.array([True, True, True, False])
    win = WINDOWS(d, jnp.asarray(starts, jnp.int32), jnp.asarray(valid), config=TINY)
    assert win[0].shape == (2, 4, H, OBS) and win[4].shape == (2, 4, H)

    def ours(params):
        return dyn.multistep_loss(params, d.normalizer, *win, d.target_std)

    got, grad = jax.jit(lambda prm: (ours(prm), jax.grad(lambda q: jnp.sum(ours(q)))(prm)))(state.params)
    p64 = jax.tree.map(lambda a: np.asarray(a, np.float64), state.params)
    leaves, treedef = jax.tree.flatten(p64)

    def brute(leaves):
        p = jax.tree.unflatten(treedef, leaves)
        return brute_force_loss(p.features, p.decoder["w"], p.decoder["b"], data, size, starts, valid)

    np.testing.assert_allclose(np.asarray(got), brute(leaves), rtol=1e-5)
    # central finite differences of the float64 brute force, every parameter: d(sum_e L_e)/d theta
    eps = 1e-6
    for leaf, g in zip(range(len(leaves)), jax.tree.leaves(grad)):
        fd = np.zeros(leaves[leaf].size)
        for k in range(fd.size):
            shifted = []
            for sign in (1, -1):
                moved = [a.copy() for a in leaves]
                moved[leaf].reshape(-1)[k] += sign * eps
                shifted.append(np.sum(brute(moved)))
            fd[k] = (shifted[0] - shifted[1]) / (2 * eps)
        np.testing.assert_allclose(np.asarray(g).reshape(-1), fd, rtol=1e-3, atol=1e-5)
    assert np.abs(np.asarray(grad.features[0]["w"])).max() > 0
    np.testing.assert_array_equal(np.asarray(grad.decoder["max_logvar"]), 0.0)  # the means only


def test_multistep_only_trains_the_means_by_the_multistep_loss_and_the_variance_by_the_nll():
    data, size = episodes_buffer()
    state = dyn.init(jax.random.PRNGKey(3), OBS, ACT, TINY)
    d = PREPARE(data, jnp.int32(size), tuple(jax.random.split(jax.random.PRNGKey(4))), config=TINY)
    rows = jnp.asarray([[0, 1, 4, 8], [2, 5, 6, 9]], jnp.int32)
    mask = jnp.ones(4, bool)
    win = WINDOWS(d, rows, mask, config=TINY)
    args = (*mt.batch(d, rows), mask, win, d.normalizer, d.target_std)
    D = 1 + OBS

    def grads(config):
        return jax.grad(lambda p: dyn.multistep_training_loss(p, *args, config)[0])

    def ms_and_decay(p):
        return jnp.sum(dyn.multistep_loss(p, d.normalizer, *win, d.target_std)) + dyn.weight_decay_loss(p, TINY)

    only, both, reference = jax.jit(lambda p: (grads(TINY)(p), grads(dataclasses.replace(TINY, loss="nll+multistep"))(p),
                                               jax.grad(ms_and_decay)(p)))(state.params)
    # "multistep": the decoder's mean columns get exactly the multi-step loss's (and decay's) gradient
    np.testing.assert_allclose(only.decoder["w"][..., :D], reference.decoder["w"][..., :D], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(only.decoder["b"][..., :D], reference.decoder["b"][..., :D], rtol=1e-6, atol=1e-9)
    assert np.abs(np.asarray(only.decoder["w"][..., D:])).max() > 0  # the variance head still learns
    assert np.abs(np.asarray(both.decoder["w"][..., :D] - only.decoder["w"][..., :D])).max() > 1e-4
    # "nll+multistep": total = model_loss's total + the summed multi-step loss
    total, (nll, ms) = dyn.multistep_training_loss(state.params, *args, dataclasses.replace(TINY, loss="nll+multistep"))
    base, base_nll = dyn.model_loss(state.params, *mt.batch(d, rows), mask, TINY)
    np.testing.assert_allclose(total, base + jnp.sum(ms), rtol=1e-6)
    np.testing.assert_array_equal(nll, base_nll)
    # the training loss reuses its one-step pass as the windows' step 0: the same loss as recomputing it
    np.testing.assert_array_equal(ms, dyn.multistep_loss(state.params, d.normalizer, *win, d.target_std))


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------

LIN = dyn.DynamicsConfig(ensemble_size=3, num_elites=2, hidden_sizes=(16, 16), weight_decays=(1e-5,) * 3,
                         batch_size=32, multistep_h=2)
TRAIN_STEPS = jax.jit(mt.train_steps, static_argnames="config")


def linear_system(n=400, episode=20, seed=0):
    """s' = A s + B a (a slow rotation), reward = s_0; a fresh random start every ``episode`` steps
    (a time-limit cut: terminated 0)."""
    rng = np.random.default_rng(seed)
    c, s = np.cos(0.3), np.sin(0.3)
    A = 0.98 * np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    B = np.array([[0.0], [0.5], [0.2]])
    obs, act, nxt = np.zeros((n, OBS)), rng.uniform(-1, 1, (n, ACT)), np.zeros((n, OBS))
    for i in range(n):
        obs[i] = rng.normal(size=OBS) if i % episode == 0 else nxt[i - 1]
        nxt[i] = A @ obs[i] + B @ act[i]
    return Transition(obs=f32(obs), act=f32(act), reward=f32(obs[:, 0]), next_obs=f32(nxt), terminated=f32(np.zeros(n)))


def test_nll_plus_multistep_lowers_the_two_step_open_loop_error_below_nll_alone():
    data, size, key = linear_system(), jnp.int32(400), jax.random.PRNGKey(1)
    state = dyn.init(jax.random.PRNGKey(0), OBS, ACT, LIN)
    both = dataclasses.replace(LIN, loss="nll+multistep")
    d = PREPARE(data, size, mt.training_keys(key)[0], config=both)
    rows = jnp.broadcast_to(jnp.arange(0, 398, dtype=jnp.int32), (3, 398))  # every 2-step window
    win = WINDOWS(d, rows, jnp.ones(398, bool), config=both)
    error = jax.jit(lambda params, normalizer: jnp.mean(dyn.multistep_loss(params, normalizer, *win, d.target_std)))

    def two_step_error(s):
        return float(error(s.params, s.normalizer))

    before = two_step_error(dyn.init(jax.random.PRNGKey(0), OBS, ACT, LIN).replace(normalizer=d.normalizer))
    with_nll, m_nll = TRAIN_STEPS(state, data, size, jnp.int32(300), key, config=LIN)
    with_ms, m_ms = TRAIN_STEPS(state, data, size, jnp.int32(300), key, config=both)
    e_nll, e_ms = two_step_error(with_nll), two_step_error(with_ms)
    print(f"2-step error: init {before:.4f}, nll {e_nll:.4f}, nll+multistep {e_ms:.4f}")
    assert np.isnan(float(m_nll["multistep_loss"])) and np.isfinite(float(m_ms["multistep_loss"]))
    assert e_ms < 0.2 * before and e_ms < 0.8 * e_nll
    # the normalizer and split are train's: both trainings saw the same prepared data
    np.testing.assert_array_equal(with_nll.normalizer.mean, with_ms.normalizer.mean)


def test_train_steps_takes_exactly_n_adam_steps_across_passes_without_recompiling():
    data, size = linear_system(), jnp.int32(400)
    state = dyn.init(jax.random.PRNGKey(0), OBS, ACT, LIN)
    per_pass = -(-(400 - 80) // 32)  # n_train = 320 rows in minibatches of 32: 10 steps per pass
    cache = []
    for n in (7, 25):
        new, m = TRAIN_STEPS(state, data, size, jnp.int32(n), jax.random.PRNGKey(1), config=LIN)
        count = int(jax.tree.leaves(new.opt_state[0].count)[0])
        assert count == n == int(m["grad_steps"]) and int(m["passes"]) == -(-n // per_pass)
        assert np.all(np.isfinite(np.asarray(m["train_nll"]))) and np.all(np.isfinite(np.asarray(m["holdout_mse"])))
        assert set(m) >= {"train_nll", "elite_holdout_mse", "passes", "multistep_loss", "elites"}
        cache.append(TRAIN_STEPS._cache_size())
    assert cache[0] == cache[1]  # a traced step count: the second count adds no entry
    # its first pass is train's first pass: the same preparation and shuffle
    d = PREPARE(data, size, mt.training_keys(jax.random.PRNGKey(1))[0], config=LIN)
    k_pass = jax.random.split(mt.training_keys(jax.random.PRNGKey(1))[1])[1]
    p, _, _, _ = jax.jit(lambda p, o, d: mt.train_pass(p, o, d, k_pass, LIN))(state.params, state.opt_state, d)
    new, _ = TRAIN_STEPS(state, data, size, jnp.int32(per_pass), jax.random.PRNGKey(1), config=LIN)
    for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(new.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# The trained state's sha256 with the nll loss (the multi-step option off), recorded with the golden
# files (their versions and CPU kind, tests/golden/versions.json) when the model training's data set-up
# last moved its random streams (the split and bootstraps by keyed hashes, 2026-12-24); before that it
# had stayed the same from the commit before the option (db6a27c). Compared only where the goldens are.
NLL_FINGERPRINT = "d2aba1030afe3c09304185344f78f0ede0f5d056c4a173944d7ef6b998ce75e0"

_DIFF = record.version_differences()


@pytest.mark.skipif(bool(_DIFF), reason=f"fingerprint recorded with other versions or CPU kind: {_DIFF}")
def test_default_nll_loss_trains_bit_for_bit_as_before_the_option():
    cfg = dyn.DynamicsConfig(ensemble_size=3, num_elites=2, hidden_sizes=(8, 8), weight_decays=(1e-4,) * 3,
                             batch_size=32, max_passes=20)
    assert cfg.loss == "nll" and not cfg.multistep
    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(300, 3)).astype(np.float32), rng.normal(size=(300, 1)).astype(np.float32)
    nxt = (0.9 * obs + 0.1 * act).astype(np.float32)
    data = Transition(obs=jnp.asarray(obs), act=jnp.asarray(act), reward=jnp.asarray(obs[:, 0]),
                      next_obs=jnp.asarray(nxt), terminated=jnp.zeros(300))
    state = dyn.init(jax.random.PRNGKey(1), 3, 1, cfg)
    new, m = jax.jit(mt.train, static_argnames="config")(state, data, jnp.int32(250), jax.random.PRNGKey(2),
                                                          config=cfg)
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(new):
        h.update(np.asarray(leaf).tobytes())
    assert h.hexdigest() == NLL_FINGERPRINT
    assert np.isnan(float(m["multistep_loss"]))


# ----------------------------------------------------------------------------------------------
# Config and CLI
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("override, message", [
    ("model.loss=mse", "--set model.loss=mse: model loss 'mse' is not one of nll, multistep, nll+multistep"),
    ("model.multistep_h=0", "--set model.multistep_h=0: multistep_h must be an integer >= 1, got 0"),
])
def test_bad_model_loss_is_refused_by_ampo_train_in_one_line_and_nothing_written(override, message, tmp_path,
                                                                                 capsys):
    err = smoke_runs.refusal("mbpo", ["--set", override], tmp_path / "run", capsys)
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.slow  # compiles MBPO's epoch with the multi-step loss: about a minute on 2 CPU cores
def test_smoke_mbpo_run_with_nll_plus_multistep_completes(tmp_path):
    out = tmp_path / "run"
    assert cli.main(["train", "--algo", "mbpo", "--set", "model.loss=nll+multistep", "--out", str(out)] + smoke_runs.ARGS
                    + ["--progress", "off"]) == 0
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 4 and all(np.isfinite(float(r["model_val_loss"])) for r in rows)
