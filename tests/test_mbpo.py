"""MBPO in the compiled epoch: the rollout schedule, what model rollouts store, the mixed SAC batch,
one compile per run, the NaN guard and the memory check."""

import csv
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import chex
import numpy as np
import pytest

from ampo_jax import algorithms, buffers, cli, cost, dynamics, exits, loop, model_phase, run
from ampo_jax import config as C
from ampo_jax import envs
from ampo_jax.buffers import Transition
from ampo_jax.trainer import Trainer
from smoke_runs import ARGS


def reference_rollout_length(schedule, epoch):
    a, b, x, y = schedule
    return int(x + min(1.0, max(0.0, (epoch - a) / (b - a))) * (y - x))


@pytest.mark.parametrize("schedule", [(5, 45, 1, 20), (1, 30, 1, 5), (20, 150, 1, 15), (0, 1, 1, 1),
                                      (10, 50, 1, 20), (20, 300, 1, 25), (0, 10, 7, 2)])
def test_rollout_schedule_matches_the_formula_everywhere(schedule):
    epochs = np.arange(0, 400)
    got = np.asarray(jax.jit(jax.vmap(lambda e: algorithms.schedule_value(schedule, e)))(epochs))
    np.testing.assert_array_equal(got, [reference_rollout_length(schedule, e) for e in epochs])


def test_rollout_schedule_at_its_ends_and_middle():
    hopper = (5, 45, 1, 20)
    assert [int(algorithms.schedule_value(hopper, e)) for e in (0, 5, 25, 44, 45, 299)] == [1, 1, 10, 19, 20, 20]
    cheetah = (1, 30, 1, 5)
    assert [int(algorithms.schedule_value(cheetah, e)) for e in (0, 1, 15, 30, 100)] == [1, 1, 2, 5, 5]


def test_model_buffer_is_sized_for_the_largest_k_and_the_window_for_the_current_one():
    cfg = C.resolve("hopper", "mbpo", "paper")
    assert algorithms.model_buffer_capacity(cfg) == 100_000 * 20 * 4  # F * k_max * (1000 / 250) * 1 epoch
    assert int(algorithms.model_window(cfg, 3)) == 100_000 * 3 * 4
    human = C.resolve("humanoid", "mbpo", "paper")
    assert algorithms.model_buffer_capacity(human) == 100_000 * 25 * 1 * 5


# ---------------------------------------------------------------------------------------------
# one seed's state, without stepping MJX (inverted pendulum: obs 4, act 1, |obs[1]| > 0.2 ends)
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ip():
    cfg = C.resolve("inverted_pendulum", "mbpo", "paper", {"mbpo.rollout_batch_size": "2000",
                                                           "mbpo.rollout_schedule": "0,1,3,3"})
    env = envs.make("inverted_pendulum")
    program = loop.make_train(cfg, env)
    ts = jax.jit(program.init)(jax.random.PRNGKey(0))
    n = 500
    obs = jax.random.uniform(jax.random.PRNGKey(1), (n, 4), minval=-0.15, maxval=0.15)
    real = Transition(obs=obs, act=jnp.zeros((n, 1)), reward=jnp.ones(n), next_obs=obs, terminated=jnp.zeros(n))
    ts = ts.replace(buffer=buffers.add(ts.buffer, real))
    return cfg, env, program, ts


def rollout(program, ts, k, key):
    """The model phase's k-step rollout from ts's buffers: (model buffer, stats, ok)."""
    run_k = lambda ts, key: program.model.rollout(ts.model, ts.agent, ts.buffer, ts.model_buffer, k, key)
    return jax.jit(run_k)(ts, key)


def test_terminated_rollout_samples_never_enter_the_model_buffer(ip):
    cfg, env, program, ts = ip
    k, F = 3, cfg.mbpo.rollout_batch_size
    # an untrained model: large random state changes, so many rollouts end at each step
    mb, stats, ok = rollout(program, ts, k, jax.random.PRNGKey(2))
    n = int(mb.size)
    d = jax.tree.map(lambda x: np.asarray(x[:n]), mb.data)
    term = np.asarray(env.termination_fn(d.next_obs))
    assert bool(ok) and int(stats["stored"]) == n
    assert 0.05 < term.mean() < 0.95, "the test needs both outcomes"
    # every stored transition starts from a live state, and carries the termination function's flag
    assert not np.asarray(env.termination_fn(d.obs)).any()
    np.testing.assert_array_equal(d.terminated.astype(bool), term)
    assert int(stats["terminal"]) == term.sum()
    # step i + 1 continues exactly the samples that did not terminate at step i, in order
    starts = [0, F]
    for _ in range(k - 1):
        alive = ~term[starts[-2]:starts[-1]]
        starts.append(starts[-1] + alive.sum())
        np.testing.assert_array_equal(d.obs[starts[-2]:starts[-1]], d.next_obs[starts[-3]:starts[-2]][alive])
    assert starts[-1] == n < k * F


def test_non_finite_model_predictions_are_dropped_and_flagged(ip):
    cfg, env, program, ts = ip
    model = ts.model
    w = model.params.decoder["w"].at[:, 0, 1].set(jnp.nan)  # the first state delta of every member
    model = model.replace(params=model.params.replace(decoder=dict(model.params.decoder, w=w)))
    mb, stats, ok = rollout(program, ts.replace(model=model), 2, jax.random.PRNGKey(3))
    assert not bool(ok) and int(mb.size) == 0 and int(stats["stored"]) == 0


def test_the_sac_batch_mixes_real_and_model_data_at_real_ratio(ip):
    cfg, env, program, ts = ip
    assert algorithms.real_batch_size(cfg) == 12 and cfg.sac.batch_size == 256  # int(256 * 0.05)
    n = 3000
    model_data = Transition(obs=jnp.zeros((n, 4)), act=jnp.zeros((n, 1)), reward=-1.0 - jnp.arange(n, dtype=jnp.float32),
                            next_obs=jnp.zeros((n, 4)), terminated=jnp.zeros(n))
    ts = ts.replace(model_buffer=buffers.add(ts.model_buffer, model_data))
    batch = jax.jit(program.steps.sac_batch)(ts, 1000, jax.random.PRNGKey(4))
    reward = np.asarray(batch.reward)
    assert reward.shape == (256,)
    np.testing.assert_array_equal(reward[:12], 1.0)  # real
    assert np.all(reward[12:] < 0)  # model
    assert reward[12:].min() >= -n and reward[12:].max() <= -(n - 1000) - 1 + 1e-6  # newest 1000 only
    # an empty pool is filled with real data instead of zeros
    empty = ts.replace(model_buffer=buffers.init(10, jax.tree.map(lambda x: x[0], model_data)))
    np.testing.assert_array_equal(np.asarray(jax.jit(program.steps.sac_batch)(empty, 1000, jax.random.PRNGKey(5)).reward), 1.0)


# ---------------------------------------------------------------------------------------------
# whole epochs on the smoke preset
# ---------------------------------------------------------------------------------------------


def test_the_epoch_compiles_once_while_k_and_the_fill_levels_change(mbpo_run):
    cfg, trainer, states, metrics = mbpo_run  # 2 seeds, 4 epochs, k from 1 to 3 over epochs 0-2
    assert cfg.mbpo.rollout_schedule == (0, 2, 1, 3) and cfg.seeds == 2
    ks = [m["rollout_length"] for m in metrics]
    sizes = [m["model_buffer_size"] for m in metrics]
    real = [int(ts.buffer.size[0]) for ts in states[1:]]
    assert ks == [1.0, 2.0, 3.0, 3.0]
    assert mbpo_run.epoch_programs == 1
    assert real == [150, 200, 250, 300] and sizes[0] < sizes[1] < sizes[2]
    # the epoch's model trainings take the fill level from unbatched counts: it must be the buffer's
    assert real == [int(loop.real_rows(cfg, e + 1, 0)) for e in range(4)]
    chunk = cfg.mbpo.model_train_freq
    assert int(loop.real_rows(cfg, 1, chunk)) == 150 + chunk


def read_rows(path):
    with open(os.path.join(path, "metrics.csv")) as f:
        return list(csv.DictReader(f))


SMOKE = ["train", *ARGS, "--algo", "mbpo"]  # the shared smoke run: 2 seeds, 4 epochs


def test_smoke_preset_runs_end_to_end_for_two_seeds(tmp_path, capsys):
    out = str(tmp_path / "mbpo")
    assert cli.main(SMOKE + ["--out", out]) == 0
    text = capsys.readouterr().out
    assert "memory per seed: real buffer" in text and "2 seed(s):" in text
    rows = read_rows(out)
    assert [(int(r["seed"]), int(r["epoch"])) for r in rows] == [(s, e) for e in range(4) for s in range(2)]
    cfg = json.load(open(os.path.join(out, "config.json")))["config"]
    for r in rows:
        assert float(r["rollout_length"]) == algorithms.schedule_value(cfg["mbpo"]["rollout_schedule"], int(r["epoch"]))
        assert 1 <= float(r["model_passes"]) <= cfg["model"]["max_passes"]
        assert 0 < float(r["model_val_loss"]) < 1 and np.isfinite(float(r["model_train_loss"]))
        assert 0 < float(r["model_buffer_size"]) <= int(algorithms.model_window(C.resolve(
            "inverted_pendulum", "mbpo", "smoke"), float(r["rollout_length"])))
        assert 0 <= float(r["rollout_terminal_frac"]) <= 1
        assert np.isfinite(float(r["sac_q_loss"])) and float(r["sac_alpha"]) > 0
        assert r["compounding_error"] == "" or float(r["compounding_error"]) >= 0
    summary = json.load(open(os.path.join(out, "summary.json")))
    assert summary["stopped"] is None and summary["memory_bytes_total"] == 2 * summary["memory_bytes_per_seed"]


def test_nan_guard_stops_after_the_epoch_and_names_seed_phase_epoch(tmp_path, monkeypatch, capsys):
    start = Trainer.start

    def poisoned_start(self):  # seed 1's model weights become NaN before the first epoch
        ts = start(self)
        w = ts.model.params.features[0]["w"]
        features = (dict(ts.model.params.features[0], w=w.at[1].set(jnp.nan)),) + ts.model.params.features[1:]
        return ts.replace(model=ts.model.replace(params=ts.model.params.replace(features=features)))

    monkeypatch.setattr(Trainer, "start", poisoned_start)
    out = str(tmp_path / "nan")
    assert cli.main(SMOKE + ["--out", out]) == exits.NONFINITE
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "seed 1," in err and "phase model" in err and "epoch 0" in err and "seed 0" not in err
    assert read_rows(out) == []  # nothing non-finite written as a result
    summary = json.load(open(os.path.join(out, "summary.json")))
    assert summary["stopped"] == err.removeprefix("ampo: error: ") and summary["final_eval_return"] == {}


def test_a_run_that_cannot_fit_in_memory_is_refused_before_anything_is_written(tmp_path, capsys):
    out = str(tmp_path / "huge")
    with pytest.raises(SystemExit) as exit_:
        cli.main(["train", "--env", "hopper", "--algo", "mbpo", "--seeds", "200", "--out", out])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "200 seed(s) of mbpo on hopper need" in err and "at most" in err
    assert not os.path.exists(out)
    est = cost.memory(C.resolve("hopper", "mbpo", "paper"), envs.make("hopper"))
    assert est["buffers"]["model buffer"] == 100_000 * 20 * 4 * (11 + 3 + 1 + 11 + 1) * 4 + 8  # float32 rows, ptr, size


def test_vmapped_model_training_runs_each_seed_alone_and_equals_it(monkeypatch):
    """On CPU a vmapped model training runs its seeds one after another (``sequential_vmap``), each
    to its own early stop, instead of every seed until the slowest stops; both ways give each seed
    what its own unbatched training gives, a study's traced learning rate included."""
    assert model_phase.one_seed_at_a_time()  # this suite runs on CPU
    cfg = C.resolve("inverted_pendulum", "mbpo", "smoke", {"model.max_passes": "40"})
    n, seeds = 400, 3
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    # learning rates that stop the seeds at different passes (24, 15, 13 here); at 1e-2 (batch 32)
    # the training is chaotic: the two programs' rounding, 1e-7 relative after a pass, grew to 60% in
    # a member's last-pass NLL by pass 22 (2026-12-24), so that rate compared noise, not the programs
    lrs = jnp.array([1e-3, 3e-3, 5e-3])

    def one(key, lr):
        k_data, k_init, k_train = jax.random.split(key, 3)
        obs = jax.random.normal(k_data, (n, 4))
        act = jax.random.uniform(k_init, (n, 1), minval=-1.0, maxval=1.0)
        noise = jax.random.normal(k_train, (n, 4))  # half unpredictable: the holdout MSE soon stalls
        data = Transition(obs=obs, act=act, reward=jnp.sum(obs, -1), next_obs=0.9 * obs + 0.1 * act + noise,
                          terminated=jnp.zeros(n))
        real = buffers.add(buffers.init(n, jax.tree.map(lambda x: x[0], data)), data)
        traced = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, learning_rate=lr))
        model = dynamics.init(k_init, 4, 1, traced.model)
        return model_phase.train(traced.model, model, real, jnp.int32(n), k_train)

    alone = [jax.device_get(jax.jit(one)(keys[i], lrs[i])) for i in range(seeds)]
    passes = [int(a[1]["passes"]) for a in alone]
    assert len(set(passes)) > 1 and max(passes) < 40, f"the seeds must stop at different passes: {passes}"
    for sequential in (True, False):
        monkeypatch.setattr(model_phase, "one_seed_at_a_time", lambda: sequential)
        batched = jax.device_get(jax.jit(jax.vmap(one))(keys, lrs))
        for i in range(seeds):
            mine = jax.tree.map(lambda x: x[i], batched)
            assert int(mine[1]["passes"]) == passes[i]
            (model, stats, ok), (model_1, stats_1, ok_1) = mine, alone[i]
            assert bool(ok) and bool(ok_1)
            np.testing.assert_array_equal(model.elites, model_1.elites)
            chex.assert_trees_all_close(stats, stats_1, rtol=1e-2)
            # rounding differs between the programs and grows over 10-30 passes (most at lr 5e-3):
            # each leaf within 0.5% of its largest entry; Adam's moments, which follow the last
            # minibatches' gradients, within 5%
            for frac, tree, tree_1 in ((5e-3, (model.params, model.normalizer), (model_1.params, model_1.normalizer)),
                                       (5e-2, model.opt_state, model_1.opt_state)):
                for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(tree_1)):
                    assert np.max(np.abs(a - b), initial=0) <= frac * np.max(np.abs(b), initial=0)
