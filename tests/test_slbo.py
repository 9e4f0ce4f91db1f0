"""SLBO in the compiled loop: the shared smoke run (2 seeds, 4 stages), the OU noise, the virtual
rollouts, the entropy schedule, resume, presets and refusals."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ampo_jax import cli, config, cost, dynamics, envs, exits, learners, rundir, run, slbo, trpo
from ampo_jax.trainer import Trainer
from ampo_jax.learners.base import RunState
import smoke_runs

CFG = smoke_runs.smoke_config("slbo")


@pytest.fixture(scope="module")
def slbo_run():
    return smoke_runs.run_epochs("slbo", smoke_runs.EPOCHS)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    return smoke_runs.whole_run(CFG, tmp_path_factory.mktemp("slbo"))


text = smoke_runs.text


def test_a_stage_compiles_once_collects_then_trains(slbo_run):
    cfg, trainer, states, metrics = slbo_run
    assert slbo_run.epoch_programs == 1
    ts = states[-1]
    own = {f.name for f in dataclasses.fields(ts)} - {f.name for f in dataclasses.fields(RunState)}
    assert own == {"model", "slbo"}  # no SAC agent, no model buffer, no plan
    # no warm-up: each stage adds exactly its epoch_length real transitions, before it trains
    assert [int(s.buffer.size[0]) for s in states] == [0, 50, 100, 150, 200]
    assert [int(s.env_steps[0]) for s in states] == [0, 50, 100, 150, 200]
    for m in metrics:
        for name in [f"trpo_{n}" for n in rundir.TRPO_METRICS] + ["model_train_loss", "model_val_loss", "eval_return"]:
            assert np.isfinite(m[name]), name
        assert all(m[f"nonfinite_{p}"] == 0 for p in rundir.PHASES)
        assert m["trpo_kl"] <= 1.5 * cfg.trpo.max_kl
    # the policy moved and the OU noise carries over between stages (never reset)
    assert not np.allclose(states[0].slbo.trpo.policy["log_std"], states[-1].slbo.trpo.policy["log_std"])
    assert np.all(states[-1].slbo.ou != 0)
    # the policy reads the model's input statistics after the stage
    np.testing.assert_array_equal(ts.slbo.obs_mean, ts.model.normalizer.mean[..., :cfg_obs_dim(cfg)])


def cfg_obs_dim(cfg):
    return envs.from_config(cfg).spec.obs_dim


def test_each_stage_runs_its_model_steps_and_policy_updates(slbo_run):
    """A stage is iterations x model_steps Adam steps of the model and iterations x policy_updates
    TRPO updates, on top of the previous stage's (warm start)."""
    cfg, _, states, _ = slbo_run
    s = cfg.slbo
    model_steps = [int(np.asarray(optax.tree_utils.tree_get(st.model.opt_state, "count"))[0]) for st in states]
    assert model_steps == [e * s.iterations * s.model_steps for e in range(len(states))]
    assert [int(st.slbo.trpo.step[0]) for st in states] == [e * s.iterations * s.policy_updates for e in range(len(states))]


def test_ou_noise_has_the_stationary_variance_and_mean_reversion():
    """x <- (1 - theta) x + sigma eps: stationary variance sigma^2 / (1 - (1 - theta)^2)."""
    sc = slbo.SLBOConfig()
    keys = jax.random.split(jax.random.PRNGKey(0), 20_000)
    xs = jax.lax.scan(lambda x, k: (slbo.ou_step(x, k, sc), x), jnp.zeros(64), keys)[1][2000:]
    var = sc.ou_sigma ** 2 / (1 - (1 - sc.ou_theta) ** 2)
    assert abs(float(jnp.var(xs)) / var - 1) < 0.05
    lag1 = float(jnp.mean(xs[1:] * xs[:-1]) / jnp.var(xs))
    assert abs(lag1 - (1 - sc.ou_theta)) < 0.02


def test_virtual_rollouts_restart_from_start_states_after_a_termination():
    env = envs.make("inverted_pendulum")
    obs_dim, act_dim = env.spec.obs_dim, env.spec.act_dim
    dc = dynamics.DynamicsConfig(hidden_sizes=(8, 8), weight_decays=(0.0,) * 3, ensemble_size=2, num_elites=2)
    model = dynamics.init(jax.random.PRNGKey(0), obs_dim, act_dim, dc)
    state = slbo.init(jax.random.PRNGKey(1), obs_dim, act_dim, trpo.TRPOConfig())
    sc = slbo.SLBOConfig(virtual_envs=3, rollout_steps=12)
    starts = jnp.arange(5 * obs_dim, dtype=jnp.float32).reshape(5, obs_dim) / 100.0
    never = lambda next_obs: jnp.zeros(next_obs.shape[:-1], bool)  # noqa: E731
    batch = slbo.virtual_rollout(model, state, starts, never, jax.random.PRNGKey(2), sc)
    assert batch.obs.shape == (12, 3, obs_dim) and batch.act.shape == (12, 3, act_dim)
    # no termination: each rollout is one episode, chained, with a timeout at the batch's end only
    np.testing.assert_array_equal(batch.obs[1:], batch.next_obs[:-1])
    assert bool(jnp.all(batch.timeout[-1])) and not bool(jnp.any(batch.timeout[:-1]))
    assert any(bool(jnp.all(batch.obs[0, b] == starts, axis=-1).any()) for b in range(3))
    # terminate everything: every next row starts afresh from one of the start states
    batch = slbo.virtual_rollout(model, state, starts, lambda o: jnp.ones(o.shape[:-1], bool),
                                 jax.random.PRNGKey(2), sc)
    assert bool(jnp.all(batch.terminated)) and not bool(jnp.any(batch.timeout))
    from_starts = jnp.any(jnp.all(batch.obs[:, :, None, :] == starts[None, None], axis=-1), axis=-1)
    assert bool(jnp.all(from_starts))


def test_the_entropy_bonus_stops_at_the_stage_given():
    sc, tc = slbo.SLBOConfig(entropy_stop_stage=3), trpo.TRPOConfig()
    coefs = [float(slbo.entropy_coefficient(jnp.int32(e), sc, tc)) for e in range(5)]
    assert coefs == [np.float32(tc.entropy_coef)] * 3 + [0.0, 0.0]


def test_run_writes_the_stage_columns(uninterrupted):
    header = text(uninterrupted).splitlines()[0].split(",")
    assert tuple(header) == learners.get("slbo").columns(CFG)
    assert "sac_q_loss" not in header and "trpo_kl" in header
    assert len(text(uninterrupted).splitlines()) == 1 + smoke_runs.EPOCHS * smoke_runs.SEEDS


def test_resume_after_a_crash_equals_the_uninterrupted_run(uninterrupted, tmp_path):
    out = smoke_runs.crash_and_resume(CFG, str(tmp_path / "crashed"))
    assert text(out) == text(uninterrupted)


def test_presets():
    paper = config.resolve("hopper", "slbo", "paper")
    assert (paper.loop.epoch_length, paper.loop.init_steps, paper.epochs) == (10_000, 0, 100)
    assert paper.slbo == slbo.SLBOConfig() and paper.trpo == trpo.TRPOConfig()
    assert (paper.model.loss, paper.model.multistep_h, paper.model.batch_size) == ("multistep", 2, 128)
    cpu = config.resolve("inverted_pendulum", "slbo", "cpu")
    assert (cpu.epochs, cpu.loop.epoch_length) == (20, 2000)
    s = cpu.slbo
    assert (s.iterations, s.model_steps, s.policy_updates, s.virtual_envs, s.rollout_steps) == (5, 100, 10, 4, 500)
    assert slbo.rollout_passes(s) == 100_000
    # the loss form, TRPO's settings, gamma, lambda and the entropy schedule are the paper's
    assert cpu.trpo == paper.trpo and cpu.model.loss == "multistep" and s.entropy_stop_stage == 50


def test_the_cost_line_names_the_stage_and_its_time():
    cfg = config.resolve("inverted_pendulum", "slbo", "cpu", seeds=3)
    line = cost.cost_line(cfg, envs.from_config(cfg))
    assert "100,000 virtual steps" in line and "per stage for 3 seed(s)" in line
    flops = slbo.flops_per_stage(cfg.slbo, cfg.trpo, cfg.model, 4, 1)
    # 500 Adam steps x 7 members x 128 windows x 2 steps x (forward + backward) of a 4 x 200 member
    member = 2 * (5 * 200 + 3 * 200 * 200 + 200 * 10)
    assert flops["model"] == 500 * 7 * 128 * 2 * 3 * member
    assert flops["rollouts"] > 100_000 * 5 * member  # every virtual step runs the 5 elites


def test_nan_guard_names_the_seed_and_the_trpo_phase(tmp_path, monkeypatch, capsys):
    start = Trainer.start

    def poisoned_start(self):  # seed 1's value function becomes NaN before the first stage
        ts = start(self)
        value = ts.slbo.trpo.value
        value = (dict(value[0], w=value[0]["w"].at[1].set(jnp.nan)),) + tuple(value[1:])
        return ts.replace(slbo=ts.slbo.replace(trpo=ts.slbo.trpo.replace(value=value)))

    monkeypatch.setattr(Trainer, "start", poisoned_start)
    out = tmp_path / "nan"
    assert cli.main(["train", *smoke_runs.ARGS, "--algo", "slbo", "--out", str(out)]) == exits.NONFINITE
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "seed 1," in err and "phase trpo" in err and "epoch 0" in err and "seed 0" not in err
    assert text(str(out)).strip() == ",".join(learners.get("slbo").columns(CFG))  # no rows


@pytest.mark.parametrize("args, message", [
    (["--preset", "mbpo"], "preset 'mbpo' is not defined for slbo; valid: paper, cpu, smoke"),
    (["--set", "slbo.virtual_envs=0"], "slbo.virtual_envs must be a positive integer, got 0"),
])
def test_bad_slbo_input_is_one_line_exit_2(args, message, tmp_path, capsys):
    err = smoke_runs.refusal("slbo", args, tmp_path / "run", capsys)
    assert message in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_slbo_reaches_500_on_the_pendulum_within_the_cpu_budget(tmp_path):
    """experiments/slbo.toml: the cpu preset, 3 seeds, 20 stages of 2,000 real steps; the mean eval
    return over the seeds reaches 500 (of 1,000) within them (docs/results.md has the curve and the
    time: about 25 min on 2 cores)."""
    cfg = config.resolve("inverted_pendulum", "slbo", "cpu", seeds=3)
    rows = run.train(cfg, str(tmp_path / "run"), log=print)
    means = [np.mean([r["eval_return"] for r in rows if r["epoch"] == e]) for e in range(cfg.epochs)]
    assert max(means) >= 500, means
