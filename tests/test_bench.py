"""`ampo bench`: its three timing modes run the same unit, its units are the epoch's (the components'
public functions, driven one call at a time, reproduce what the compiled phases compute), the
planner step's per-step driver computes ``planner.plan``'s plan, its targets and reference data, its
CLI, and the quick bench end to end (valid JSON, no timing asserts)."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ampo_jax import (adaptation, algorithms, cli, config as config_lib, dynamics, envs, loop, model_training, planner,
                      sac)
from ampo_jax.bench import epochs, harness, phases, plans, reference, report, units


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
    """``algo``'s smoke program and a state after its initial exploration (the "fast" env model, as the
    algorithm tests': tests/smoke_runs.py says why)."""
    cfg = config_lib.resolve("inverted_pendulum", algo, "smoke", {"env_model": "fast"})
    program = loop.make_train(cfg, envs.from_config(cfg))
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
    """A one-pass training driven unit by unit (``training_data``, ``model_training.pass_rows``, the minibatch
    unit x ``num_minibatches``, ``model_training.trained_state``) gives ``model_training.train``'s model (one pass: the best pass
    is the last one)."""
    cfg = config_lib.resolve("inverted_pendulum", "ampo", "smoke", {"model.max_passes": "1", "env_model": "fast"})
    _, program, ts = _explored("ampo")
    dc, key, size = cfg.model, jax.random.PRNGKey(3), jnp.int32(int(ts.buffer.size))
    trained, m = jax.jit(lambda ts: model_training.train(ts.model, ts.buffer.data, size, key, dc))(ts)
    assert int(m["passes"]) == 1
    d = jax.jit(lambda data: units.training_data(data, size, key, dc))(ts.buffer.data)
    k_shuffle = jax.random.split(model_training.training_keys(key)[1])[1]
    rows = jax.jit(lambda d: model_training.pass_rows(d, k_shuffle, dc))(d)
    step = jax.jit(units.make_units(cfg, program, 0).model_step)
    c = (ts.model.params, ts.model.opt_state)
    for b in range(int(model_training.num_minibatches(d, dc))):
        c = step(c, jnp.int32(b), d, rows)
    mine = jax.jit(lambda c, d: model_training.trained_state(*c, d, dc)[0])(c, d)
    for a, b in zip(jax.tree.leaves((mine.params, mine.normalizer)), jax.tree.leaves((trained.params,
                                                                                       trained.normalizer))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.sort(np.asarray(mine.elites)), np.sort(np.asarray(trained.elites)))


def test_per_step_epoch_uses_the_algorithms_schedules():
    """The per-step epoch's k, G2 and chunks are ``algorithms``' at its epoch index (the smoke preset
    adapts in epoch 0 only, with k rising from 1)."""
    cfg = epochs.epoch_config("inverted_pendulum", 1)
    env = envs.from_config(cfg)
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
    env = envs.from_config(cfg)
    program = loop.make_train(cfg, env)
    ts = jax.jit(lambda k: program.explore(program.init(k)))(jax.random.PRNGKey(0))
    r = epochs.per_step_epoch(cfg, env, ts, 0)
    assert r["seconds"] > 0 and r["first_with_compiles_s"] > r["seconds"]
    assert (r["k"], r["chunks"], r["model_passes"]) == (1, 2, cfg.model.max_passes) and r["g2"] > 0


MATMUL = dict(small=dict(n=256, gflops=50.0), large=dict(n=2048, gflops=80.0))  # a stand-in matmul limit


def test_per_step_plan_is_the_plan():
    """The planner step's per-step driver (one jitted ``cem_iteration`` per call while the host reads
    ``cem_continues``, then the final scoring) returns ``planner.plan``'s action, warm start and
    metrics, here with CEM stopping early on its variance: as many calls as the plan's iterations."""
    cfg = config_lib.resolve("inverted_pendulum", "pets", "smoke",
                             {"planner.iterations": "6", "planner.min_variance": "0.1"})
    env, pc, dc = envs.from_config(cfg), cfg.planner, cfg.model
    key = jax.random.PRNGKey(4)
    model = dynamics.init(key, env.spec.obs_dim, env.spec.act_dim, dc)
    obs = jax.jit(env.reset)(key).obs
    warm = planner.shift(jax.random.uniform(key, (pc.horizon, env.spec.act_dim), minval=-0.5, maxval=0.5))
    whole = jax.jit(planner.make_plan(pc, env, dc.num_elites))(model, obs, warm, key)
    programs = [jax.jit(f) for f in plans.per_step_programs(pc, env, dc.num_elites)]
    mine, calls = plans.per_step_plan(*programs, model, obs, warm, key)
    assert 0 < calls == int(whole[2]["plan_iterations"]) < pc.iterations
    assert set(mine[2]) == set(whole[2])
    for a, b in zip(jax.tree.leaves(mine), jax.tree.leaves(whole)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)


def test_planner_row_is_consistent():
    """A planner row at tiny sizes: both modes ran the configured iterations and agree, its FLOPs are
    ``planner.flops_per_step``'s, its rates and matmul shares are those FLOPs over its best times."""
    cfg = config_lib.resolve("inverted_pendulum", "pets", "smoke", {})
    env, pc = envs.from_config(cfg), cfg.planner
    r = plans.plan_row(cfg, env, 2, MATMUL)
    o, a = env.spec.obs_dim, env.spec.act_dim
    assert r["iterations"] == r["per_step_iterations"] == pc.iterations
    assert r["action_max_diff"] < 1e-6 and r["plan_return"] == pytest.approx(r["per_step_plan_return"], abs=1e-6)
    assert r["forward_passes"] == planner.forward_passes(pc)
    assert r["flops"] == planner.flops_per_step(pc, cfg.model, o, a) > 0
    assert len(r["compiled_times_s"]) == len(r["per_step_times_s"]) == 2
    assert r["compiled_s"] == min(r["compiled_times_s"]) > 0 and r["per_step_s"] == min(r["per_step_times_s"]) > 0
    assert r["compiled_gflops"] == pytest.approx(r["flops"] / r["compiled_s"] / 1e9)
    assert r["per_step_gflops"] == pytest.approx(r["flops"] / r["per_step_s"] / 1e9)
    assert r["compiled_over_per_step"] == pytest.approx(r["per_step_s"] / r["compiled_s"])
    assert r["matmul_share"] == pytest.approx(dict(small=r["compiled_gflops"] / 50, large=r["compiled_gflops"] / 80))
    assert r["compiled_compile_s"] > 0 and r["per_step_compile_s"] > 0
    per_pass = planner.flops_per_step(pc, cfg.model, o, a) // planner.forward_passes(pc)
    assert plans.plan_flops(pc, cfg.model, o, a, 0) == (pc.particles * pc.horizon,
                                                         pc.particles * pc.horizon * per_pass)


def _result(ratio=2.0):
    """A result with every measured target met; PyTorch ratios ``ratio`` (None: torch not installed)."""
    ph = {name: dict(compiled_over_per_step=5.0, compiled_gflops=60.0) for name in report.PHASES}
    ph["rollout_step"]["members"] = dict(step_member_passes=1.02, all_members_passes=7.1)
    pt = dict(s=1.0, reason=None) if ratio is not None else dict(s=None, reason="not installed")
    for name in phases.PEER_UNITS:
        ph[name].update(compiled_over_pytorch=ratio, pytorch=pt)
    ph["model_step"]["training_pass_over_pytorch"] = ratio
    epoch = dict(chunks=4, model_passes=phases.EPOCH_MODEL_PASSES, mbpo_over_pytorch=ratio, g2=400,
                 mbpo_s=100.0, ampo_s=140.0, ampo_over_mbpo=1.4)
    return dict(phases=dict(env="hopper", phases=ph, paper_epoch=epoch), matmul=dict(large=dict(gflops=80.0)),
                epochs=dict(env="hopper", compiled_over_per_step=2.0, compile_cold_s=20.0, seeds=[dict(seeds=1, epoch_over_one_seed=1.0),
                                                               dict(seeds=4, epoch_over_one_seed=3.5)]))


def test_targets_report_met_and_missed():
    met = {t["target"]: t["met"] for t in report.targets(_result())}
    assert all(met.values()) and len(met) == 14
    assert "SAC phase >= 60% of the large-matmul GFLOP/s" in met and "4 vmapped seeds <= 4x one seed" in met
    assert "JAX compiled >= 1.5x PyTorch: SAC update" in met
    assert "JAX compiled >= 1.5x PyTorch: model-training minibatch step" in met
    assert "JAX compiled >= 1.5x PyTorch: hopper paper-preset MBPO epoch (4 trainings x 20 passes)" in met
    r = _result()
    r["phases"]["phases"]["sac_update"]["compiled_gflops"] = 47.0  # 59% of 80
    r["phases"]["phases"]["rollout_step"]["compiled_over_per_step"] = 1.03
    r["epochs"]["seeds"][1]["epoch_over_one_seed"] = 4.2
    r["phases"]["phases"]["adapt_iteration"]["compiled_over_pytorch"] = 1.49
    r["phases"]["phases"]["sac_update"]["compiled_over_pytorch"] = 1.51  # its bar is 1.5x
    r["phases"]["phases"]["model_step"]["compiled_over_pytorch"] = 1.49
    r["phases"]["paper_epoch"].update(ampo_s=151.0, ampo_over_mbpo=1.51)  # over MBPO's 100 s
    r["epochs"]["compile_cold_s"] = 25.04
    rows = {t["target"]: t for t in report.targets(r)}
    missed = [name for name, t in rows.items() if not t["met"]]
    assert len(missed) == 7
    assert any("PyTorch: model-training minibatch step" in t for t in missed)
    assert not any("SAC update" in t for t in missed)
    assert rows["hopper smoke-size AMPO epoch program: cold XLA compile <= 25 s"] == dict(
        target="hopper smoke-size AMPO epoch program: cold XLA compile <= 25 s", value="25.04 s", met=False)
    assert any("SAC phase" in t for t in missed) and any("rollout step" in t for t in missed)
    assert any("4 vmapped seeds" in t for t in missed) and any("PyTorch: adaptation iteration" in t for t in missed)
    ampo = rows["AMPO's adapting epoch <= 1.5x MBPO's (composed, paper preset)"]
    assert ampo["value"] == "1.51x (151.0 s over 100.0 s)"
    r["phases"]["paper_epoch"]["g2"] = 0  # an algorithm that does not adapt: no such target
    assert not any("adapting epoch" in t["target"] for t in report.targets(r))


def test_pytorch_targets_without_torch_are_not_measured():
    """Without PyTorch times the six PyTorch targets read "not measured" with the reason, met None
    (bench.md: n/a), and the others are unchanged."""
    rows = report.targets(_result(ratio=None))
    pt = [t for t in rows if "PyTorch" in t["target"]]
    assert len(pt) == 6 and all(t["met"] is None and t["value"] == "not measured (not installed)" for t in pt)
    assert all(t["met"] for t in rows if t not in pt)


def test_targets_come_from_the_reference_file():
    limits = reference.section("targets")
    limits["sac_matmul_share_min"] = 0.9
    limits["pytorch_sac_update_min"] = 2.5
    rows = {t["target"]: t["met"] for t in report.targets(_result(), limits)}
    assert rows["SAC phase >= 90% of the large-matmul GFLOP/s"] is False
    assert rows["JAX compiled >= 2.5x PyTorch: SAC update"] is False
    assert sum(rows.values()) == 12
    assert reference.section("targets")["sac_matmul_share_min"] == 0.6  # load() hands out fresh copies


def test_reference_file_is_light_and_dated():
    """``ampo_jax.bench.reference`` loads without the measuring modules (nor flax, optax, mujoco);
    every section says when and where its numbers come from."""
    code = ("import sys; from ampo_jax.bench import reference; reference.load(); "
            "print(sorted(m for m in sys.modules if m.startswith(('ampo_jax', 'flax', 'optax', 'mujoco'))))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["['ampo_jax',", "'ampo_jax.bench',", "'ampo_jax.bench.reference']"]
    data = reference.load()
    assert set(data) == {"pytorch_mbpo_hopper", "targets"}
    for name, table in data.items():
        assert table["date"] and table["machine"] and table["source"], name
    assert data["pytorch_mbpo_hopper"]["seconds_per_1000_steps"] == 181.5
    with pytest.raises(KeyError, match="sections"):
        reference.section("nope")


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "ampo_jax", "bench", *args], capture_output=True, text=True,
                          cwd=cwd)


def _refused(capsys, *args) -> str:
    """``ampo bench ARGS`` in this process (a refusal happens before anything is measured, so a fresh
    process would only add its imports): it must exit with code 2; returns what it printed on stderr."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        cli.main(["bench", *args])
    assert exit_.value.code == 2
    return capsys.readouterr().err


def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "b"
    err = _refused(capsys, "--env", "nope", "--out", str(out))
    assert "unknown env 'nope'" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    out.mkdir()
    (out / "bench.json").write_text("{}")
    err = _refused(capsys, "--quick", "--out", str(out))
    assert "--overwrite" in err and "Traceback" not in err
    assert (out / "bench.json").read_text() == "{}"
    assert "--out" in _refused(capsys, "--quick")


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
    # every target but the 4-seed one (--quick has no 4-seed point): 6 of issue 8, AMPO/MBPO, 6 against PyTorch
    assert len(result["targets"]) == 13 and not any("vmapped seeds" in t["target"] for t in result["targets"])
    assert "AMPO's adapting epoch <= 1.5x MBPO's (composed, paper preset)" in {t["target"] for t in result["targets"]}
    p = result["planner"]
    assert p["env"] == "hopper" and list(p["presets"]) == list(plans.PRESETS)
    for name, row in p["presets"].items():
        pc = config_lib.resolve("hopper", "pets", name).planner
        assert (row["population"], row["num_elites"], row["horizon"], row["particles"]) == \
            (pc.population, pc.num_elites, pc.horizon, pc.particles)
        assert row["iterations"] == row["per_step_iterations"] and row["compiled_s"] > 0 and row["per_step_s"] > 0
        assert row["compiled_gflops"] == pytest.approx(row["flops"] / row["compiled_s"] / 1e9)
    for name in phases.PEER_UNITS:
        assert set(phases.PYTORCH_NULL) <= set(result["phases"]["phases"][name]["pytorch"])
    table = (out / "bench.md").read_text()
    assert "| SAC update |" in table and "## Targets" in table and "## JAX compiled vs PyTorch" in table
    assert "## PETS planner step (hopper" in table and "| paper | 1,500,600 |" in table
    assert f"{reference.section('pytorch_mbpo_hopper')['seconds_per_1000_steps']} s per 1000 steps" in table
    assert not [name for name in os.listdir(out) if name.endswith(".tmp")]


# ----------------------------------------------------------------------------------------------
# The PyTorch references (ampo_jax.bench.peer)
# ----------------------------------------------------------------------------------------------


def _peer_sizes():
    """The bench's peer sizes at the smoke preset (tiny), with a real buffer of 300 rows."""
    cfg = config_lib.resolve("inverted_pendulum", "ampo", "smoke", {})
    return cfg, phases.peer_sizes(cfg, envs.from_config(cfg), real_rows=300, pool_rows=200)


def _torch_tree(tree):
    """A pytree of jax arrays as the same nesting of float32 torch tensors (tuples become lists)."""
    import torch

    if isinstance(tree, dict):
        return {k: _torch_tree(v) for k, v in tree.items()}
    if isinstance(tree, (tuple, list)):
        return [_torch_tree(v) for v in tree]
    return torch.tensor(np.asarray(tree))


@pytest.fixture
def torch_1():
    """torch on one thread (restored after): on every core of a loaded 2-core machine the references'
    tiny units took 20 to 100 times as long."""
    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield torch
    torch.set_num_threads(threads)


def _close(ours, theirs, rtol=1e-5):
    np.testing.assert_allclose(np.asarray(theirs.detach()), np.asarray(ours), rtol=rtol, atol=1e-6)


def test_peer_units_time_every_unit_at_tiny_sizes(torch_1):
    """Each reference runs at the smoke sizes and returns finite positive times and its keys."""
    from ampo_jax.bench import peer

    cfg, sizes = _peer_sizes()
    counts = dict(units=2, repeats=1, passes=1)
    for unit in phases.PEER_UNITS:
        r = peer.measure(dict(unit=unit, sizes=sizes, counts=counts))
        assert set(phases.PYTORCH_NULL) <= set(r) and r["unit"] == unit and r["reason"] is None, unit
        assert np.isfinite(r["s"]) and r["s"] > 0 and r["units_per_s"] == pytest.approx(1 / r["s"]), unit
        assert r["threads"] >= 1 and r["torch"]
    r = peer.measure(dict(unit="model_step", sizes=sizes, counts=counts))
    n_train = 300 - int(300 * cfg.model.holdout_ratio)
    assert r["training_pass_s"] > 0 and r["steps_per_pass"] == -(-n_train // cfg.model.batch_size)
    with pytest.raises(ValueError, match="unknown unit"):
        peer.measure(dict(unit="nope", sizes=sizes, counts=counts))


def test_peer_process_prints_one_json_row():
    """The launcher runs the reference in its own process and reads its JSON line; a failing child
    gives a null row whose reason is its last line of stderr."""
    pytest.importorskip("torch")
    _, sizes = _peer_sizes()
    counts = dict(units=2, repeats=1, passes=1)
    r = phases.pytorch_row("adapt_iteration", sizes, counts, threads=1)
    assert r["reason"] is None and r["s"] > 0 and r["wall_s"] > 0 and (r["pool_rows"], r["threads"]) == (200, 1)
    bad = phases.pytorch_row("nope", sizes, counts, threads=1)
    assert bad["s"] is None and bad["reason"].startswith("failed: ValueError: unknown unit 'nope'")


def test_peer_without_torch_gives_null_rows(tmp_path, monkeypatch):
    """Where torch cannot be imported, the reference's row is null with the reason "not installed",
    its ratios are None, and the report reads "not installed" and n/a without failing."""
    (tmp_path / "torch.py").write_text("raise ImportError(\"No module named 'torch'\")\n")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    _, sizes = _peer_sizes()
    row = phases.pytorch_row("sac_update", sizes, dict(units=2, repeats=1, passes=1))
    assert row["reason"] == report.NOT_INSTALLED
    assert all(row[k] is None for k in ("s", "units_per_s", "threads", "torch"))
    assert phases.over_pytorch(0.01, row["s"]) is None
    result = _result(ratio=None)
    for name in phases.PEER_UNITS:
        result["phases"]["phases"][name].update(compiled_s=0.01, pytorch=row)
    result["phases"]["phases"]["model_step"]["training_pass_s"] = 0.5
    lines = report._pytorch(result)
    assert "| SAC update | 10.00 ms | not installed | n/a |" in lines
    assert any("not installed (`pip install -e '.[peer]'`)" in line for line in lines)


def test_peer_ensemble_loss_is_dynamics_model_loss(torch_1):
    """The PyTorch ensemble loss (NLL, soft log-variance bounds, weight decay, bound penalty) equals
    ``dynamics.model_loss`` on the same weights and batch; masked-out rows are the rows the PyTorch
    step leaves out of its (shorter) last minibatch."""
    from ampo_jax.bench import peer

    cfg = dynamics.DynamicsConfig(ensemble_size=3, num_elites=2, hidden_sizes=(8, 8), weight_decays=(0.1, 0.2, 0.3))
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(3, 10, 6)).astype(np.float32), rng.normal(size=(3, 10, 5)).astype(np.float32)

    @jax.jit
    def ours(x, y):
        params = dynamics.init(jax.random.PRNGKey(0), 4, 2, cfg).params
        d = params.decoder
        params = params.replace(decoder=dict(d, max_logvar=d["max_logvar"] - 0.3, min_logvar=d["min_logvar"] + 2.0))
        return params, dynamics.model_loss(params, x, y, jnp.arange(10) < 7, cfg)

    params, (total, nll) = ours(x, y)
    tp = dict(features=_torch_tree(params.features), decoder=_torch_tree(params.decoder))
    t_total, t_nll = peer.model_loss(tp, _torch_tree(x)[:, :7], _torch_tree(y)[:, :7], dataclasses.asdict(cfg))
    _close(total, t_total)
    _close(nll, t_nll)


def test_peer_sac_and_adaptation_losses_are_ours(torch_1):
    """With the same weights and inputs: the actor's forward, the tanh-Gaussian log-probability and
    the twin critics' loss equal ``sac``'s; the WGAN-GP critic loss (with the interpolation weights
    ours draws from its key) equals ``adaptation.critic_loss``'s."""
    from ampo_jax.bench import peer

    sc = sac.SACConfig(hidden_sizes=(16, 16), log_std_min=-1.0, log_std_max=0.5)
    ac = adaptation.AdaptConfig(critic_hidden=6, critic_weight_decay=0.01, gp_norm="sample")
    rng = np.random.default_rng(0)
    obs, act, target = (rng.normal(size=shape).astype(np.float32) for shape in ((9, 5), (9, 2), (9,)))
    h_real, h_sim = (rng.normal(size=(3, 10, 8)).astype(np.float32) for _ in range(2))
    key = jax.random.PRNGKey(7)

    @jax.jit
    def ours(obs, act, target, h_real, h_sim):
        st = sac.init(jax.random.PRNGKey(0), 5, 2, sc)
        mean, log_std = sac.actor_forward(st.actor, obs, sc)
        critic = adaptation.critic_init(jax.random.PRNGKey(4), 3, 8, ac.critic_hidden)
        return dict(actor=st.actor, critic=st.critic, mean=mean, log_std=log_std,
                    log_prob=sac.tanh_gaussian_log_prob(mean + 0.7, mean, log_std),
                    q_loss=sac.critic_loss(st.critic, obs, act, target)[0], adapt_critic=critic,
                    adapt_loss=adaptation.critic_loss(critic, h_real, h_sim, key, ac)[0],
                    u=jax.random.uniform(key, (3, 10, 1)))  # gradient_penalty's draw

    o = ours(obs, act, target, h_real, h_sim)
    t_mean, t_log_std = peer.actor_forward(_torch_tree(o["actor"]), _torch_tree(obs), dataclasses.asdict(sc))
    _close(o["mean"], t_mean)
    _close(o["log_std"], t_log_std)
    _close(o["log_prob"], peer.tanh_gaussian_log_prob(t_mean + 0.7, t_mean, t_log_std))
    _close(o["q_loss"], peer.critic_loss(_torch_tree(o["critic"]), _torch_tree(obs), _torch_tree(act),
                                         _torch_tree(target)))
    tc = [{k: v.requires_grad_() for k, v in layer.items()} for layer in _torch_tree(o["adapt_critic"])]
    _close(o["adapt_loss"], peer.adapt_critic_loss(tc, _torch_tree(h_real), _torch_tree(h_sim), _torch_tree(o["u"]),
                                                   dataclasses.asdict(ac)))
    batch = dataclasses.replace(ac, gp_norm="batch")  # the reference code's norm, over the batch axis
    ours_batch = jax.jit(lambda c, hr, hs: adaptation.critic_loss(c, hr, hs, key, batch)[0])
    _close(ours_batch(o["adapt_critic"], h_real, h_sim),
           peer.adapt_critic_loss(tc, _torch_tree(h_real), _torch_tree(h_sim), _torch_tree(o["u"]),
                                  dataclasses.asdict(batch)))


def test_peer_rollout_pieces_are_ours(torch_1):
    """Every env's PyTorch termination function equals its ``termination_fn``; the ring-buffer store
    writes what ``buffers.add_masked`` writes (wrapping included)."""
    from ampo_jax import buffers
    from ampo_jax.bench import peer

    assert set(peer.TERMINATIONS) == set(envs.ENV_NAMES)
    rng = np.random.default_rng(0)
    for name in envs.ENV_NAMES:
        env = envs.make(name)
        obs = rng.uniform(-1.5, 2.5, size=(400, env.spec.obs_dim)).astype(np.float32)
        obs[::7, 1], obs[::11, -1], obs[3, 2] = 0.0, 150.0, np.nan
        np.testing.assert_array_equal(np.asarray(peer.TERMINATIONS[name](_torch_tree(obs))),
                                      np.asarray(jax.jit(env.termination_fn)(obs)), err_msg=name)
    example = loop.transition_example(3, 2)
    items = jax.tree.map(lambda x: rng.normal(size=(4,) + x.shape).astype(np.float32), example)
    keep = np.array([True, False, True, True])

    @jax.jit
    def ours(items, keep):  # a full buffer of 5 with its pointer at 3, then the masked store
        full = buffers.add_masked(buffers.init(5, example), jax.tree.map(lambda x: jnp.ones((3,) + x.shape), example),
                                  jnp.ones(3, bool))
        return full, buffers.add_masked(full, items, keep)

    full, stored = ours(items, keep)
    theirs = dict(data=_torch_tree(full.data._asdict()), ptr=int(full.ptr), size=int(full.size), capacity=5)
    peer.store(theirs, _torch_tree(items._asdict()), _torch_tree(keep))
    assert (theirs["ptr"], theirs["size"]) == (int(stored.ptr), int(stored.size)) == (1, 5)
    for name, value in stored.data._asdict().items():
        _close(value, theirs["data"][name])


def test_rollout_flops_are_counted_with_the_blocks_off():
    """The model step runs F samples in blocks (a loop XLA's cost analysis counts once): the bench's
    count of member forwards per sample must still come out near 1 (one elite per sample), and near
    E when every member runs, at a batch many blocks long."""
    from ampo_jax.bench import phases

    cfg = config_lib.resolve("hopper", "ampo", "smoke", {"mbpo.rollout_batch_size": "30000"}, seeds=1)
    env = envs.make("hopper")
    model = dynamics.init(jax.random.PRNGKey(0), env.spec.obs_dim, env.spec.act_dim, cfg.model)
    assert cfg.mbpo.rollout_batch_size > 4 * cfg.model.num_elites * dynamics.STEP_BLOCK  # 5 elites
    members = phases.rollout_members(model, env, cfg)
    assert 0.9 < members["step_member_passes"] < 1.3
    assert cfg.model.ensemble_size * 0.9 < members["all_members_passes"] < cfg.model.ensemble_size * 1.3


# ----------------------------------------------------------------------------------------------
# ampo bench --ab
# ----------------------------------------------------------------------------------------------


def test_ab_verdict_only_where_the_arms_separate():
    from ampo_jax.bench import ab

    rng = np.random.default_rng(0)
    base = list(1.0 + 0.05 * rng.standard_normal(8))
    faster = [v * 0.7 for v in base[::-1]]
    c = ab.compare(base, faster)
    assert c["verdict"] == "faster" and c["p"] < ab.VERDICT_P and 1.3 < c["speedup"] < 1.6
    assert ab.compare(faster, base)["verdict"] == "slower"
    same = [v * (1 + 0.001 * (-1) ** i) for i, v in enumerate(base[::-1])]
    c = ab.compare(base, same)
    assert c["verdict"] == "not separated" and c["p"] > ab.VERDICT_P
    # separated medians but overlapping quartiles: no verdict
    wide = [0.5, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5]
    assert ab.compare(wide, [v * 0.9 for v in wide])["verdict"] == "not separated"
    # a drift over the rounds hides a steady 10% in the pooled values; paired by round it shows
    drift = [1.0, 1.6, 1.2, 2.0, 1.4, 1.8]
    a = ab.compare(drift, [v / 1.1 for v in drift])
    assert a["verdict"] == "not separated" and a["paired_verdict"] == "faster"
    assert a["paired_speedup"] == pytest.approx(1.1) and a["paired_p"] == pytest.approx(1 / 32)
    # a failed round drops out of the pairs
    assert ab.compare(drift + [1.0], [v / 1.1 for v in drift] + [None])["paired_verdict"] == "faster"
    s = ab.summarize([3.0, 1.0, 2.0, 4.0])
    assert (s["min"], s["median"], s["max"], s["n"]) == (1.0, 2.5, 4.0, 4)
    assert s["q1"] == np.percentile([1, 2, 3, 4], 25) and s["spread"] == pytest.approx(3.0 / 2.5)


def test_ab_rounds_minimums_are_where_the_tests_can_first_separate():
    """``MIN_ROUNDS`` and ``MIN_PAIRED_ROUNDS`` against scipy: arms separated completely give a
    verdict at the minimum and cannot one round below it."""
    from scipy import stats

    from ampo_jax.bench import ab

    assert (ab.MIN_ROUNDS, ab.MIN_PAIRED_ROUNDS) == (5, 6)
    for n in (ab.MIN_ROUNDS - 1, ab.MIN_ROUNDS):
        base = [1.0 + 0.01 * i for i in range(n)]
        p = stats.mannwhitneyu(base, [v / 2 for v in base], alternative="two-sided").pvalue
        assert (p < ab.VERDICT_P) == (n == ab.MIN_ROUNDS), (n, p)
        assert (ab.compare(base, [v / 2 for v in base])["verdict"] == "faster") == (n == ab.MIN_ROUNDS)
    for n in (ab.MIN_PAIRED_ROUNDS - 1, ab.MIN_PAIRED_ROUNDS):
        ratios = np.array([1.1 + 0.01 * i for i in range(n)])
        assert (stats.wilcoxon(np.log(ratios)).pvalue < ab.PAIRED_P) == (n == ab.MIN_PAIRED_ROUNDS)
    drift = [1.0, 1.6, 1.2, 2.0, 1.4]  # 5 rounds: pooled only, no paired verdict to give
    assert "paired_verdict" not in ab.compare(drift, [v / 1.1 for v in drift])


def test_ab_arms_get_their_dashes():
    from ampo_jax.bench import ab

    assert ab.normalize("xla_a=1 --xla_b=2") == "--xla_a=1 --xla_b=2"
    assert ab.normalize("  ") == ""


def test_ab_arms_set_upper_case_names_as_variables_and_the_rest_as_flags():
    from ampo_jax.bench import ab

    assert ab.parse_arm("xla_a=1 AMPO_JAX_STOCK_THREEFRY=1 --xla_b=B=2 Z9_=") == (
        "--xla_a=1 --xla_b=B=2", {"AMPO_JAX_STOCK_THREEFRY": "1", "Z9_": ""})
    # one spelling per arm, so the same arm written two ways is refused as a repeat
    assert ab.normalize("xla_b=2 B=1 A=0 --xla_a=1") == ab.normalize("A=0 --xla_b=2 --xla_a=1 B=1") == \
        "A=0 B=1 --xla_b=2 --xla_a=1"
    assert ab.normalize("A=0") == "A=0"


def test_ab_arm_variables_replace_the_callers(monkeypatch):
    """A variable that any arm sets is that arm's alone: an arm that does not set it runs without the
    caller's value, as it runs without the caller's XLA_FLAGS."""
    from ampo_jax.bench import ab

    seen = {}

    def run(cmd, env, **kwargs):
        seen.update(env=env, spec=json.loads(cmd[-1])["ab"])
        return subprocess.CompletedProcess(cmd, 0, stdout=json.dumps(dict(done=True)) + "\n", stderr="")

    monkeypatch.setattr(subprocess, "run", run)
    monkeypatch.setenv("AMPO_JAX_STOCK_THREEFRY", "1")
    monkeypatch.setenv("XLA_FLAGS", "--xla_mine=1")
    spec = dict(unit="env_step", arm_env=["AMPO_JAX_STOCK_THREEFRY"])
    assert ab._child(spec, "") == dict(done=True)
    assert "AMPO_JAX_STOCK_THREEFRY" not in seen["env"] and "XLA_FLAGS" not in seen["env"]
    assert seen["env"]["AMPO_JAX_CACHE_DIR"] == "off" and seen["spec"] == spec
    ab._child(spec, "AMPO_JAX_STOCK_THREEFRY=0 xla_a=1")
    assert seen["env"]["AMPO_JAX_STOCK_THREEFRY"] == "0" and seen["env"]["XLA_FLAGS"] == "--xla_a=1"
    ab._child(spec, None)  # the start state: the caller's settings
    assert seen["env"]["AMPO_JAX_STOCK_THREEFRY"] == "1" and seen["env"]["XLA_FLAGS"] == "--xla_mine=1"


def test_ab_with_no_calls_compares_the_compile_alone(tmp_path, monkeypatch):
    """``--calls 0``: each process only compiles, and the arms are compared on the compile's seconds
    (the processes here are stand-ins that report given compile times)."""
    from ampo_jax.bench import ab

    compile_s = {"": iter([30.0, 31.0, 29.0, 28.0, 32.0]), "AMPO_JAX_STOCK_THREEFRY=1": iter([40.0, 41.0, 39.0, 42.0, 38.0])}

    def child(spec, arm):
        if arm is None:
            return dict(rows=10, seconds=1.0)  # the start state
        assert spec["calls"] == 0
        return dict(compile_s=next(compile_s[arm]), unit_s=None, unit_s_all=[], units_per_call=2000, xla_flags="",
                    load=0.0, arm_env={})

    monkeypatch.setattr(ab, "_child", child)
    result = ab.run_ab(str(tmp_path), ["", "AMPO_JAX_STOCK_THREEFRY=1"], "env_step", rounds=5, calls=0,
                       log=lambda line: None)
    base, stock = result["arms"]
    assert result["measured"] == "compile" and base["unit_s"] is None and base["compile_s"] == 30.0
    assert stock["compile"]["min"] == 38.0 and stock["compile"]["max"] == 42.0
    assert stock["vs_first"]["speedup"] == pytest.approx(0.75) and stock["vs_first"]["verdict"] == "slower"
    md = (tmp_path / "ab.md").read_text()
    assert "#### A/B of the compile: env_step" in md and "| max | vs first arm |" in md
    assert "| `AMPO_JAX_STOCK_THREEFRY=1` | 38.0 | 39.0 | 40.0 | 41.0 | 42.0 | 0.75x, p = 0.008: **slower** |" in md


@pytest.mark.parametrize("args, message", [
    (["--ab="], "--ab needs at least two arms, got 1"),
    (["--ab=", "--ab", "A=1 a=1 A=2"], "--ab arm 'A=1 a=1 A=2' sets A twice"),
    (["--ab=", "--ab", "XLA_FLAGS=--a=1"], "--ab arm 'XLA_FLAGS=--a=1' sets XLA_FLAGS, which the A/B sets itself"),
    (["--ab=", "--ab", "AMPO_JAX_CACHE_DIR=/tmp/c"], "sets AMPO_JAX_CACHE_DIR, which the A/B sets itself; not "
     "allowed: XLA_FLAGS, AMPO_JAX_CACHE_DIR, JAX_COMPILATION_CACHE_DIR, AMPO_JAX_OWN_CACHE_DIR, AMPO_JAX_OWN_XLA_FLAG\n"),
    (["--ab", "B=1 A=2", "--ab", "A=2 B=1"], "--ab arms must differ"),
    (["--ab=", "--ab", "a=1", "--rounds", "4"], "--rounds must be >= 5, got 4: with 4 fresh processes per arm "
     "the smallest Mann-Whitney p is 0.029"),
    (["--ab=", "--ab", "a=1", "--rounds", "0"], "--rounds must be >= 5, got 0"),
    (["--ab=", "--ab", "a=1", "--calls", "-1"], "--calls must be >= 0 (0: time the compile alone), got -1"),
    (["--ab=", "--ab", "a=1", "--seeds", "2"], "--seeds must be >= 1, and above 1 only with --unit epoch; got 2 "
     "with --unit model_step"),
    (["--ab=", "--ab", "a=1", "--unit", "epoch", "--seeds", "0"], "--seeds must be >= 1"),
    (["--ab", "a=1", "--ab=--a=1"], "--ab arms must differ"),
    (["--ab=", "--ab", "a=1", "--unit", "epoch", "--algo", "pets", "--preset", "mbpo"],
     "preset 'mbpo' is not defined for pets"),
    (["--ab=", "--ab", "a=1", "--unit", "epoch", "--set", "loop.nope=1"], "loop.nope"),
])
def test_ab_bad_input_is_one_line_and_writes_nothing(tmp_path, args, message, capsys):
    out = tmp_path / "ab"
    err = _refused(capsys, "--out", str(out), *args)
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.slow
def test_ab_runs_each_arm_in_a_fresh_process_with_its_flags(tmp_path):
    out = tmp_path / "ab"
    arm = "--xla_cpu_enable_concurrency_optimized_scheduler=true"
    p = _cli("--out", str(out), "--env", "inverted_pendulum", "--unit", "env_step", "--ab=",
             f"--ab=AMPO_JAX_STOCK_THREEFRY=1 {arm}", "--rounds", "5", "--calls", "1")
    assert p.returncode == 0, p.stderr[-2000:]
    result = json.loads((out / "ab.json").read_text())
    default, other = result["arms"]
    # the package's default adds its scheduler flag; an arm that chooses the scheduler keeps its own,
    # and its variables reach its processes alone
    assert {r["xla_flags"] for r in default["runs"]} == {"--xla_cpu_enable_concurrency_optimized_scheduler=false"}
    assert {r["xla_flags"] for r in other["runs"]} == {arm}
    assert all(r["arm_env"] == {"AMPO_JAX_STOCK_THREEFRY": None} for r in default["runs"])
    assert all(r["arm_env"] == {"AMPO_JAX_STOCK_THREEFRY": "1"} for r in other["runs"])
    assert other["variables"] == {"AMPO_JAX_STOCK_THREEFRY": "1"} and other["flags"] == arm
    for a in result["arms"]:
        assert a["failed"] == 0 and a["unit_s"]["n"] == 5 and 0 < a["unit_s"]["min"] <= a["unit_s"]["max"]
    assert other["vs_first"]["verdict"] in ("faster", "slower", "not separated")
    assert f"| `AMPO_JAX_STOCK_THREEFRY=1 {arm}` |" in (out / "ab.md").read_text()


@pytest.mark.slow
def test_ab_with_no_calls_times_real_compiles(tmp_path):
    out = tmp_path / "ab"
    p = _cli("--out", str(out), "--env", "inverted_pendulum", "--unit", "rollout_step", "--ab=",
             "--ab=AMPO_JAX_STOCK_THREEFRY=1", "--rounds", "5", "--calls", "0")
    assert p.returncode == 0, p.stderr[-2000:]
    result = json.loads((out / "ab.json").read_text())
    assert result["measured"] == "compile"
    for a in result["arms"]:
        assert a["failed"] == 0 and a["unit_s"] is None and a["compile"]["n"] == 5 and a["compile"]["min"] > 0
        assert all(r["unit_s"] is None and r["unit_s_all"] == [] for r in a["runs"])
    assert result["arms"][1]["vs_first"]["verdict"] in ("faster", "slower", "not separated")


@pytest.mark.slow
def test_ab_times_a_whole_epoch_program(tmp_path):
    out = tmp_path / "ab"
    p = _cli("--out", str(out), "--env", "inverted_pendulum", "--unit", "epoch", "--algo", "mbpo", "--preset",
             "smoke", "--set", "loop.epoch_length=25", "--ab=", "--ab=xla_cpu_experimental_ynn_fusion_type=",
             "--rounds", "6", "--calls", "1", "--seeds", "2")
    assert p.returncode == 0, p.stderr[-2000:]
    result = json.loads((out / "ab.json").read_text())
    assert result["overrides"] == {"loop.epoch_length": "25"} and result["algo"] == "mbpo" and result["seeds"] == 2
    assert "(mbpo, smoke preset, 2 seeds vmapped, loop.epoch_length=25)" in (out / "ab.md").read_text()
    for a in result["arms"]:
        assert a["failed"] == 0 and a["unit_s"]["n"] == 6 and all(r["units_per_call"] == 1 for r in a["runs"])
        assert all(0 < r["xla_compile_s"] < r["compile_s"] for r in a["runs"])  # the XLA compile within the whole
    assert "paired_verdict" in result["arms"][1]["vs_first"]
