"""`ampo bench`: its three timing modes run the same unit, its units are the epoch's, its report
and its CLI (the quick bench end to end: valid JSON, no timing asserts)."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

from ampo_jax import adaptation, bench, config as config_lib, envs, loop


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
    _, s, flops, out = bench.per_step_rate(_toy_step, carry, consts, 5)
    assert s > 0 and flops > 0
    np.testing.assert_allclose(out[1], ref[1], rtol=1e-6)
    eager_s, out_eager = bench.eager_rate(_toy_step, carry, consts, 5)
    assert eager_s > 0
    np.testing.assert_allclose(out_eager[1], ref[1], rtol=1e-6)
    assert bench.eager_rate(_toy_step, carry, consts, 0) == (None, carry)

    def three(c, w):
        return jax.lax.fori_loop(0, 3, lambda i, c: _toy_step(c, i, w), c)

    _, per_unit, out_c = bench.compiled_rate(three, carry, consts, units=3, repeats=2)  # 1 + 2 calls
    ref = carry
    for _ in range(3):
        for i in range(3):
            ref = _toy_step(ref, jnp.int32(i), *consts)
    np.testing.assert_allclose(out_c[1], ref[1], rtol=1e-6)
    assert per_unit > 0
    assert float(carry[1]) == 0.0  # still readable: only copies were donated


def test_rollout_units_are_the_epochs_rollout():
    """k calls of the exposed rollout step from the exposed start state give the model buffer that the
    epoch's rollout phase writes (the per-step bench unit is the epoch's loop body)."""
    cfg = config_lib.resolve("inverted_pendulum", "mbpo", "smoke", {})
    env = envs.make(cfg.env)
    prog = loop.make_train(cfg, env)
    ts = jax.jit(lambda k: prog.explore(prog.init(k)))(jax.random.PRNGKey(0))
    parts, key, k = prog.parts, jax.random.PRNGKey(1), 3
    whole = jax.jit(lambda ts: parts["rollout"](ts, jnp.int32(k), key)[0].model_buffer)(ts)
    c = parts["rollout_start"](ts, key)
    step = jax.jit(lambda c, ts: parts["rollout_step"](ts, c))
    for _ in range(k):
        c = step(c, ts)
    assert int(c[2].size) == int(whole.size) > 0
    for a, b in zip(jax.tree.leaves(c[2]), jax.tree.leaves(whole)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_adaptation_iterations_are_adapts_loop():
    """G2 calls of ``make_iteration`` (the bench's unit) reproduce ``adapt``'s extractor exactly."""
    cfg = config_lib.resolve("inverted_pendulum", "ampo", "smoke", {})
    env = envs.make(cfg.env)
    prog = loop.make_train(cfg, env)
    ts = jax.jit(lambda k: prog.explore(prog.init(k)))(jax.random.PRNGKey(0))
    parts, window, key, g2 = prog.parts, loop.model_window(cfg, 1), jax.random.PRNGKey(2), 3
    variant = adaptation.VARIANTS["ampo"]
    samplers = parts["adapt_samplers"](ts, window)
    _, (_, sim), _ = jax.jit(lambda ts: adaptation.adapt(ts.adapt, ts.model.params, *parts["adapt_samplers"](
        ts, window), jnp.int32(g2), key, cfg.adapt, variant))(ts)
    k_iterations = jax.random.split(key)[0]  # adapt keeps the second half for its closing check
    it = jax.jit(adaptation.make_iteration(ts.model.params, *samplers, k_iterations, cfg.adapt, variant))
    nan = jnp.full((), jnp.nan)
    c = (ts.adapt, ts.model.params.features, ts.model.params.features, nan, nan, nan)
    for i in range(g2):
        c = it(jnp.int32(i), c)
    for a, b in zip(jax.tree.leaves(c[2]), jax.tree.leaves(sim)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def _result(**over):
    ph = {name: dict(compiled_over_per_step=5.0, compiled_gflops=60.0) for name in bench.PHASES}
    ph["rollout_step"]["members"] = dict(step_member_passes=1.02, all_members_passes=7.1)
    r = dict(phases=dict(phases=ph), matmul=dict(large=dict(gflops=80.0)),
             epochs=dict(compiled_over_per_step=2.0, seeds=[dict(seeds=1, epoch_over_one_seed=1.0),
                                                            dict(seeds=4, epoch_over_one_seed=3.5)]))
    for path, value in over.items():
        *head, last = path.split(".")
        d = r
        for h in head:
            d = d[h]
        d[last] = value
    return r


def test_targets_report_met_and_missed():
    met = {t["target"]: t["met"] for t in bench.targets(_result())}
    assert all(met.values()) and len(met) == 6
    r = _result()
    r["phases"]["phases"]["sac_update"]["compiled_gflops"] = 47.0  # 59% of 80
    r["phases"]["phases"]["rollout_step"]["compiled_over_per_step"] = 1.03
    r["epochs"]["seeds"][1]["epoch_over_one_seed"] = 4.2
    missed = [t["target"] for t in bench.targets(r) if not t["met"]]
    assert len(missed) == 3
    assert any("SAC" in t for t in missed) and any("rollout step" in t for t in missed)
    assert any("4 vmapped seeds" in t for t in missed)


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


def test_quick_bench_writes_valid_json_and_a_table(tmp_path):
    """The CI smoke test of ``ampo bench --quick``: it runs and writes what it says (no timing asserts)."""
    out = tmp_path / "bench"
    p = _cli("--quick", "--out", str(out))
    assert p.returncode == 0, p.stderr[-2000:]
    result = json.loads((out / "bench.json").read_text())
    assert result["quick"] is True
    assert set(result["phases"]["phases"]) == set(bench.PHASES)
    for row in result["phases"]["phases"].values():
        assert row["per_step_s"] > 0 and row["compiled_s"] > 0 and row["flops"] > 0
        assert row["eager_s"] is None  # --quick leaves eager out
    assert [r["seeds"] for r in result["epochs"]["seeds"]] == [1, 2]
    assert all(r["peak_rss_with_compile_bytes"] >= (r["peak_rss_bytes"] or 0) > 0 for r in result["epochs"]["seeds"])
    assert result["epochs"]["compile_cold_s"] > 0 and result["epochs"]["per_step_epoch_s"] > 0
    assert result["machine"]["versions"]["jax"] == jax.__version__
    assert len(result["targets"]) == 5  # no 4-seed point in --quick
    table = (out / "bench.md").read_text()
    assert "| SAC update |" in table and "## Targets" in table
    assert not [name for name in os.listdir(out) if name.endswith(".tmp")]
