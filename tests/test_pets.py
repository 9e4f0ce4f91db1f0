"""PETS in the compiled loop: the shared smoke run (2 seeds, 4 epochs), the warm start across real
steps and episodes, resume, presets and refusals."""

import dataclasses
import importlib.util
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ampo_jax import config, cost, envs, learners, loop, planner, rundir, run
from ampo_jax.learners.base import RunState
import smoke_runs

CFG = smoke_runs.smoke_config("pets")
_TRUE_MODEL = os.path.join(os.path.dirname(__file__), os.pardir, "experiments", "pets_true_model.py")


@pytest.fixture(scope="module")
def pets_run():
    return smoke_runs.run_epochs("pets", smoke_runs.EPOCHS)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    return smoke_runs.whole_run(CFG, tmp_path_factory.mktemp("pets"))


text = smoke_runs.text


def test_the_epoch_compiles_once_and_carries_no_agent(pets_run):
    cfg, trainer, states, metrics = pets_run
    assert pets_run.epoch_programs == 1
    ts = states[-1]
    own = {f.name for f in dataclasses.fields(ts)} - {f.name for f in dataclasses.fields(RunState)}
    assert own == {"model", "plan"}  # no agent, no model buffer
    assert ts.plan.shape == (cfg.seeds, cfg.planner.horizon, 1)
    assert [int(s.buffer.size[0]) for s in states[1:]] == [150, 200, 250, 300]
    for m in metrics:
        for name in rundir.PLAN_METRICS + ("model_val_loss", "eval_return"):
            assert np.isfinite(m[name]), name
        assert 1 <= m["plan_iterations"] <= cfg.planner.iterations
        assert all(m[f"nonfinite_{p}"] == 0 for p in rundir.PHASES)
    # the model trains on the growing real data: its holdout error falls from the first epoch's
    assert metrics[-1]["model_val_loss"] < metrics[0]["model_val_loss"]


def test_warm_start_is_the_shifted_solution_and_resets_with_the_episode(pets_run):
    """Real steps one by one: within an episode the next warm start ends in the midpoint and carries
    the solution's later steps; after a terminal step it is the midpoint everywhere."""
    cfg, trainer, states, _ = pets_run
    program = loop.make_train(cfg, envs.from_config(cfg))
    ts = jax.tree.map(lambda x: jnp.asarray(x[0]), states[1])  # seed 0 after a model training
    step = jax.jit(program.steps.plan_step)
    seen_done = seen_mid = False
    for _ in range(60):
        ts, done, _, ok, action, m = step(ts)
        assert bool(ok) and np.all(np.abs(np.asarray(action)) <= 1)
        warm = np.asarray(ts.plan)
        if bool(done):
            seen_done = True
            np.testing.assert_array_equal(warm, np.zeros_like(warm))
        else:
            seen_mid = True
            assert warm[-1, 0] == 0.0 and np.any(warm[:-1] != 0.0)
    assert seen_done and seen_mid


def test_run_writes_the_planner_columns(uninterrupted):
    header = text(uninterrupted).splitlines()[0].split(",")
    assert tuple(header) == learners.get("pets").columns(CFG)
    assert "sac_q_loss" not in header and "rollout_length" not in header
    assert len(text(uninterrupted).splitlines()) == 1 + smoke_runs.EPOCHS * smoke_runs.SEEDS
    # the smoke preset plans inverted_pendulum with its known reward, and the column says so
    assert CFG.planner.reward == "known"
    assert set(rundir.read_metrics(uninterrupted)[rundir.PLAN_REWARD_COLUMN]) == {1.0}


def test_resume_after_a_crash_equals_the_uninterrupted_run(uninterrupted, tmp_path):
    out = smoke_runs.crash_and_resume(CFG, str(tmp_path / "crashed"))
    assert text(out) == text(uninterrupted)
    assert rundir.read_summary(out)["sessions"] == 2


def test_presets():
    paper = config.resolve("hopper", "pets", "paper")
    assert paper.planner == planner.PlannerConfig()  # the PETS code's planner; hopper: the learned reward
    assert paper.mbpo.model_train_freq == paper.loop.epoch_length == 1000
    assert (paper.model.ensemble_size, paper.model.num_elites) == (7, 5)
    cpu = config.resolve("inverted_pendulum", "pets", "cpu")
    p = cpu.planner
    assert (p.population, p.num_elites, p.iterations, p.horizon, p.particles) == (100, 10, 3, 15, 5)
    assert cpu.loop.epoch_length == 1000 and cpu.epochs == 20  # the paper's 20,000 steps
    assert planner.forward_passes(p) == 22575
    for preset in ("paper", "cpu", "smoke"):  # the known reward where the PETS code has a task cost
        assert [config.resolve(e, "pets", preset).planner.reward for e in ("inverted_pendulum", "halfcheetah", "ant")] \
            == ["known", "known", "learned"]
    assert config.resolve("inverted_pendulum", "pets", "cpu", {"pets.reward": "learned"}).planner.reward == "learned"


@pytest.mark.parametrize("args, message", [
    (["--preset", "mbpo"], "preset 'mbpo' is not defined for pets; valid: paper, cpu, smoke"),
    (["--set", "planner.particles=7"], "planner.particles (7) must be a multiple of model.num_elites (5)"),
    (["--set", "planner.num_elites=99"], "planner.num_elites (99) must be <= planner.population (16)"),
    (["--set", "planner.propagation=ts9"], "unknown planner.propagation 'ts9'; valid: ts-inf, ts-1"),
    (["--set", "pets.reward=true"], "unknown planner.reward 'true'; valid: learned, known"),
    (["--env", "hopper", "--set", "pets.reward=known"], "planner.reward 'known' is not defined for hopper; "
                                                         "a known task reward exists for inverted_pendulum, halfcheetah"),
])
def test_bad_planner_input_is_one_line_exit_2(args, message, tmp_path, capsys):
    err = smoke_runs.refusal("pets", args, tmp_path / "run", capsys)
    assert message in err and len(err.strip().splitlines()) == 1


def test_planner_buffers_that_do_not_fit_are_refused(monkeypatch):
    cfg = config.resolve("inverted_pendulum", "pets", "smoke", {"planner.population": "200000"})
    monkeypatch.setattr(run.cost, "available_memory", lambda: (2 ** 30, "test memory"))
    lines = []
    with pytest.raises(run.MemoryLimitError, match="planner.population"):
        run.check_memory(cfg, envs.from_config(cfg), lines.append)
    assert "planner buffers" in lines[0]


def test_the_cost_line_names_passes_and_time():
    cfg = config.resolve("inverted_pendulum", "pets", "cpu", seeds=3)
    line = cost.cost_line(cfg, envs.from_config(cfg))
    assert "22,575 member forward passes" in line and "per epoch for 3 seed(s)" in line


def true_model_episode(steps: int) -> dict:
    """experiments/pets_true_model.py's episode at the cpu preset's planner (known reward)."""
    spec = importlib.util.spec_from_file_location("pets_true_model", _TRUE_MODEL)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    cfg = config.resolve("inverted_pendulum", "pets", "cpu")
    return script.episode(cfg.planner, cfg.model.num_elites, steps)


@pytest.mark.slow
def test_the_planner_with_the_true_physics_balances_the_pole_near_the_centre():
    """The cpu preset's planner, the env's own physics as its model, the known reward: the pole stays
    up and the cart within 0.5 of the rail's centre (the script's 1,000-step run is in docs/results.md;
    here 150 steps, about 4 min)."""
    r = true_model_episode(150)
    assert not r["fell"] and r["steps"] == 150
    assert r["max_abs_x"] < 0.5, r


@pytest.mark.slow
def test_pets_balances_the_pendulum_within_2000_planned_steps(tmp_path):
    """The cpu preset (known reward), 3 seeds, 2 epochs of 1,000 planned real steps after 300 random
    ones: the mean eval return over the seeds reaches 900 (of 1,000) by the last epoch (docs/results.md
    has the curve and the time)."""
    cfg = config.resolve("inverted_pendulum", "pets", "cpu", seeds=3, epochs=2)
    assert cfg.planner.reward == "known"
    rows = run.train(cfg, str(tmp_path / "run"), log=print)
    means = [np.mean([r["eval_return"] for r in rows if r["epoch"] == e]) for e in range(2)]
    assert max(means) >= 900, means


@pytest.mark.slow
@pytest.mark.xfail(reason="with the learned survival reward (1 per step, mbrl-lib's setting) every surviving "
                          "sequence ties, and the cart drifts to the rail's end at the cpu preset, even with the "
                          "true physics as the model; the known reward (the PETS code's) balances it (docs/results.md)")
def test_pets_with_the_learned_reward_balances_the_pendulum_within_3000_steps(tmp_path):
    """The negative result: the cpu preset with ``pets.reward=learned``, 3 seeds, 3 epochs of 1,000
    real steps after 300 random ones; the mean eval return does not reach 900 (docs/results.md has
    the run: 542 at best, 42 min on 2 cores)."""
    cfg = config.resolve("inverted_pendulum", "pets", "cpu", {"pets.reward": "learned"}, seeds=3, epochs=3)
    rows = run.train(cfg, str(tmp_path / "run"), log=print)
    means = [np.mean([r["eval_return"] for r in rows if r["epoch"] == e]) for e in range(3)]
    assert max(means) >= 900, means
