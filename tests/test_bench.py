"""`ampo bench`: its three timing modes run the same unit, its units are the epoch's (the components'
public functions, driven one call at a time, reproduce what the compiled phases compute), its
targets and reference data, its CLI, and the quick bench end to end (valid JSON, no timing asserts)."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ampo_jax import adaptation, algorithms, config as config_lib, dynamics, envs, loop
from ampo_jax.bench import epochs, harness, reference, report, units


def _toy_step(c, i, w):
    x, total = c
    x = jnp.tanh(x @ w + 0.01 * i)
    return x, total + jnp.sum(x)


def _toy_start():
    return (jnp.ones((4, 8)), jnp.zeros(())), (jnp.eye(8) * 0.5,)


def test_three_modes_compute_the_same_units():
    """eager, per-step jit and compiled run the same unit: after the same number of units from the same
    carry (each helper does one warm-up unit or call first) they agree; the donated copies leave the
    caller's carry valid."""
    carry, consts = _toy_start()
    ref = carry
    for i in range(6):  # per_step: warm-up unit 0, then units 1..5
        ref = _toy_step(ref, jnp.int32(i), *consts)
    _, s, flops, out = harness.per_step_rate(_toy_step, carry, consts, 5)
    assert s > 0 and flops > 0
    np.testing.assert_allclose(out[1], ref[1], rtol=1e-6)
    eager_s, out_eager = harness.eager_rate(_toy_step, carry, consts, 5)
    assert eager_s > 0
    np.testing.assert_allclose(out_eager[1], ref[1], rtol=1e-6)
    assert harness.eager_rate(_toy_step, carry, consts, 0) == (None, carry)

    def three(c, w):
        return jax.lax.fori_loop(0, 3, lambda i, c: _toy_step(c, i, w), c)

    _, per_unit, out_c = harness.compiled_rate(three, carry, consts, units=3, repeats=2)  # 1 + 2 calls
    ref = carry
    for _ in range(3):
        for i in range(3):
            ref = _toy_step(ref, jnp.int32(i), *consts)
    np.testing.assert_allclose(out_c[1], ref[1], rtol=1e-6)
    assert per_unit > 0
    assert float(carry[1]) == 0.0  # still readable: only copies were donated
    out, seconds = harness.call_timed(lambda: three(carry, *consts))
    np.testing.assert_allclose(out[1], jax.jit(three)(carry, *consts)[1], rtol=1e-6)
    assert seconds > 0 and len(harness.time_calls(lambda: three(carry, *consts), 2)) == 2


def _explored(algo):
    cfg = config_lib.resolve("inverted_pendulum", algo, "smoke", {})
    program = loop.make_train(cfg, envs.make(cfg.env))
    ts = jax.jit(lambda k: program.explore(program.init(k)))(jax.random.PRNGKey(0))
    return cfg, program, ts


def test_rollout_units_are_the_epochs_rollout():
    """k calls of the rollout unit from ``rollout_start`` give the model buffer that
    ``ModelPhase.rollout`` writes (the per-step bench unit is the epoch's loop body)."""
    cfg, program, ts = _explored("mbpo")
    model, key, k = program.model, jax.random.PRNGKey(1), 3
    whole = jax.jit(lambda ts: model.rollout(ts.model, ts.agent, ts.buffer, ts.model_buffer, jnp.int32(k), key)[0])(ts)
    step = jax.jit(units.make_units(cfg, program, algorithms.model_window(cfg, k)).rollout_step)
    c = model.rollout_start(ts.buffer, ts.model_buffer, key)
    for i in range(k):
        c = step(c, jnp.int32(i), ts.model, ts.agent)
    assert int(c.buffer.size) == int(whole.size) > 0
    for a, b in zip(jax.tree.leaves(c.buffer), jax.tree.leaves(whole)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_adaptation_iterations_are_adapts_loop():
    """G2 calls of the adaptation unit (``Adaptation.iteration``) reproduce ``Steps.adapt``'s extractor."""
    cfg, program, ts = _explored("ampo")
    window, key, g2 = algorithms.model_window(cfg, 1), jax.random.PRNGKey(2), 3
    adapted = jax.jit(lambda ts: program.steps.adapt(ts, jnp.int32(g2), window, key)[0])(ts)
    k_iterations = jax.random.split(key)[0]  # adapt keeps the second half for its closing check
    it = jax.jit(units.make_units(cfg, program, window).adapt_iteration)
    c = adaptation.iteration_start(ts.adapt, ts.model.params)
    for i in range(g2):
        c = it(c, jnp.int32(i), ts, k_iterations)
    for a, b in zip(jax.tree.leaves(c.sim), jax.tree.leaves(adapted.model.params.features)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_model_training_units_are_dynamics_train():
    """A one-pass training driven unit by unit (``training_data``, ``dynamics.pass_rows``, the minibatch
    unit x ``num_minibatches``, ``dynamics.trained_state``) gives ``dynamics.train``'s model (one pass: the best pass
    is the last one)."""
    cfg = config_lib.resolve("inverted_pendulum", "ampo", "smoke", {"model.max_passes": "1"})
    _, program, ts = _explored("ampo")
    dc, key, size = cfg.model, jax.random.PRNGKey(3), jnp.int32(int(ts.buffer.size))
    trained, m = jax.jit(lambda ts: dynamics.train(ts.model, ts.buffer.data, size, key, dc))(ts)
    assert int(m["passes"]) == 1
    d = jax.jit(lambda data: units.training_data(data, size, key, dc))(ts.buffer.data)
    k_shuffle = jax.random.split(dynamics.training_keys(key)[1])[1]
    rows = jax.jit(lambda d: dynamics.pass_rows(d, k_shuffle, dc))(d)
    step = jax.jit(units.make_units(cfg, program, 0).model_step)
    c = (ts.model.params, ts.model.opt_state)
    for b in range(int(dynamics.num_minibatches(d, dc))):
        c = step(c, jnp.int32(b), d.x, d.y, rows, d.n_train)
    mine = jax.jit(lambda c, d: dynamics.trained_state(*c, d, dc)[0])(c, d)
    for a, b in zip(jax.tree.leaves((mine.params, mine.normalizer)), jax.tree.leaves((trained.params,
                                                                                       trained.normalizer))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.sort(np.asarray(mine.elites)), np.sort(np.asarray(trained.elites)))


def test_per_step_epoch_uses_the_algorithms_schedules():
    """The per-step epoch's k, G2 and chunks are ``algorithms``' at its epoch index (the smoke preset
    adapts in epoch 0 only, with k rising from 1)."""
    cfg = epochs.epoch_config("inverted_pendulum", 1)
    env = envs.make(cfg.env)
    for e in (0, 1, 5):
        p = epochs.PerStepEpoch(cfg, env, e)
        assert p.k == algorithms.rollout_length(cfg, e) and p.window == algorithms.model_window(cfg, p.k)
        assert p.g2 == (algorithms.adapt_steps(cfg, e) if algorithms.adapting(cfg, e) else 0)
        assert p.chunks == algorithms.chunks_per_epoch(cfg)
    assert epochs.PerStepEpoch(cfg, env, 0).g2 > 0 and epochs.PerStepEpoch(cfg, env, 1).g2 == 0
    assert cfg.model.patience == cfg.model.max_passes  # every training runs its cap on both sides


@pytest.mark.slow
def test_per_step_epoch_runs():
    cfg = epochs.epoch_config("inverted_pendulum", 1)
    env = envs.make(cfg.env)
    program = loop.make_train(cfg, env)
    ts = jax.jit(lambda k: program.explore(program.init(k)))(jax.random.PRNGKey(0))
    r = epochs.per_step_epoch(cfg, env, ts, 0)
    assert r["seconds"] > 0 and r["first_with_compiles_s"] > r["seconds"]
    assert (r["k"], r["chunks"], r["model_passes"]) == (1, 2, cfg.model.max_passes) and r["g2"] > 0


def _result():
    ph = {name: dict(compiled_over_per_step=5.0, compiled_gflops=60.0) for name in report.PHASES}
    ph["rollout_step"]["members"] = dict(step_member_passes=1.02, all_members_passes=7.1)
    return dict(phases=dict(phases=ph), matmul=dict(large=dict(gflops=80.0)),
                epochs=dict(compiled_over_per_step=2.0, seeds=[dict(seeds=1, epoch_over_one_seed=1.0),
                                                               dict(seeds=4, epoch_over_one_seed=3.5)]))


def test_targets_report_met_and_missed():
    met = {t["target"]: t["met"] for t in report.targets(_result())}
    assert all(met.values()) and len(met) == 6
    assert "SAC phase >= 60% of the large-matmul GFLOP/s" in met and "4 vmapped seeds <= 4x one seed" in met
    r = _result()
    r["phases"]["phases"]["sac_update"]["compiled_gflops"] = 47.0  # 59% of 80
    r["phases"]["phases"]["rollout_step"]["compiled_over_per_step"] = 1.03
    r["epochs"]["seeds"][1]["epoch_over_one_seed"] = 4.2
    missed = [t["target"] for t in report.targets(r) if not t["met"]]
    assert len(missed) == 3
    assert any("SAC" in t for t in missed) and any("rollout step" in t for t in missed)
    assert any("4 vmapped seeds" in t for t in missed)


def test_targets_come_from_the_reference_file():
    limits = reference.section("targets")
    limits["sac_matmul_share_min"] = 0.9
    rows = {t["target"]: t["met"] for t in report.targets(_result(), limits)}
    assert rows["SAC phase >= 90% of the large-matmul GFLOP/s"] is False
    assert sum(rows.values()) == 5
    assert reference.section("targets")["sac_matmul_share_min"] == 0.6  # load() hands out fresh copies


def test_reference_file_is_light_and_dated():
    """``ampo_jax.bench.reference`` loads without the measuring modules (nor flax, optax, mujoco);
    every section says when and where its numbers come from; the sweep calibration covers every env."""
    code = ("import sys; from ampo_jax.bench import reference; reference.load(); "
            "print(sorted(m for m in sys.modules if m.startswith(('ampo_jax', 'flax', 'optax', 'mujoco'))))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["['ampo_jax',", "'ampo_jax.bench',", "'ampo_jax.bench.reference']"]
    data = reference.load()
    assert {"pytorch_mbpo_hopper", "targets", "sweep_estimate"} <= set(data)
    for name, table in data.items():
        assert table["date"] and table["machine"] and table["source"], name
    sweep = data["sweep_estimate"]
    assert set(sweep["env_steps_per_s"]) == set(envs.ENV_NAMES)
    assert all(sweep[k] > 0 for k in ("sac_gflops", "model_gflops", "adapt_iter_s_hopper", "compile_s"))
    assert data["pytorch_mbpo_hopper"]["seconds_per_1000_steps"] == 181.5
    with pytest.raises(KeyError, match="sections"):
        reference.section("nope")


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "ampo_jax", "bench", *args], capture_output=True, text=True,
                          cwd=cwd)


def test_bad_input_is_one_line_and_writes_nothing(tmp_path):
    out = tmp_path / "b"
    p = _cli("--env", "nope", "--out", str(out))
    assert p.returncode == 2 and "unknown env 'nope'" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not out.exists()
    out.mkdir()
    (out / "bench.json").write_text("{}")
    p = _cli("--quick", "--out", str(out))
    assert p.returncode == 2 and "--overwrite" in p.stderr and "Traceback" not in p.stderr
    assert (out / "bench.json").read_text() == "{}"
    p = _cli("--quick")
    assert p.returncode == 2 and "--out" in p.stderr


@pytest.mark.slow
def test_quick_bench_writes_valid_json_and_a_table(tmp_path):
    """The CI smoke test of ``ampo bench --quick``: it runs and writes what it says (no timing asserts)."""
    out = tmp_path / "bench"
    p = _cli("--quick", "--out", str(out))
    assert p.returncode == 0, p.stderr[-2000:]
    result = json.loads((out / "bench.json").read_text())
    assert result["quick"] is True
    assert set(result["phases"]["phases"]) == set(report.PHASES)
    for row in result["phases"]["phases"].values():
        assert row["per_step_s"] > 0 and row["compiled_s"] > 0 and row["flops"] > 0
        assert row["eager_s"] is None  # --quick leaves eager out
    assert [r["seeds"] for r in result["epochs"]["seeds"]] == [1, 2]
    assert all(r["peak_rss_with_compile_bytes"] >= (r["peak_rss_bytes"] or 0) > 0 for r in result["epochs"]["seeds"])
    assert result["epochs"]["compile_cold_s"] > 0 and result["epochs"]["per_step_epoch_s"] > 0
    ps = result["epochs"]["per_step_detail"]
    cfg = epochs.epoch_config("inverted_pendulum", 1)
    assert (ps["k"], ps["chunks"]) == (algorithms.rollout_length(cfg, 0), algorithms.chunks_per_epoch(cfg))
    assert result["machine"]["versions"]["jax"] == jax.__version__
    assert len(result["targets"]) == 5  # no 4-seed point in --quick
    table = (out / "bench.md").read_text()
    assert "| SAC update |" in table and "## Targets" in table
    assert f"{reference.section('pytorch_mbpo_hopper')['seconds_per_1000_steps']} s per 1000 steps" in table
    assert not [name for name in os.listdir(out) if name.endswith(".tmp")]
