"""AMPO in the compiled epoch: adaptation on/off by the stop epoch in one compiled program, what it
may change (the features; the decoder only under ampo-mmd's weight decay), mbpo's monitoring critic,
the CLI end to end."""

import csv
import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ampo_jax import algorithms, cli, loop, rundir
from ampo_jax import envs
from smoke_runs import ARGS, run_epochs, smoke_config


def _same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_adaptation_runs_up_to_the_stop_epoch_and_not_after_in_one_compiled_program(ampo_run):
    cfg, trainer, states, metrics = ampo_run
    chunks = algorithms.chunks_per_epoch(cfg)
    assert cfg.adapt.stop_epoch == 0 and chunks == 2
    on, off = metrics
    assert on["adapt_steps"] == cfg.adapt.steps[0] * chunks
    assert np.isfinite(on["wasserstein"]) and np.isfinite(on["mmd"]) and np.isfinite(on["critic_loss"])
    assert not _same(states[1].adapt.critic, states[0].adapt.critic)
    # epoch 1 > stop_epoch: no adaptation at all, the critic and the optimizer states stay as they were
    assert off["adapt_steps"] == 0 and np.isnan(off["wasserstein"]) and np.isnan(off["extractor_loss"])
    assert _same(states[2].adapt, states[1].adapt)
    assert ampo_run.epoch_programs == 1


@pytest.mark.slow  # an epoch program of its own (45 s from an empty cache); test_study.py's points stop at 0 and 1
def test_adaptation_never_stops_for_ampo_nostop():
    cfg, _, states, metrics = run_epochs("ampo-nostop", 2)
    assert [m["adapt_steps"] for m in metrics] == [4.0, 4.0]
    assert np.isfinite(metrics[1]["wasserstein"])
    assert not _same(states[2].adapt.critic, states[1].adapt.critic)


def test_adaptation_changes_the_features_and_leaves_the_decoder_bit_identical(ampo_run):
    cfg, _, states, _ = ampo_run
    program = loop.make_train(cfg, envs.from_config(cfg))
    ts = jax.tree.map(lambda x: jnp.asarray(x[0]), states[1])  # seed 0 after an epoch: both buffers filled
    window = algorithms.model_window(cfg, 1)
    adapted, stats, ok = jax.jit(program.steps.adapt)(ts, jnp.int32(5), window, jax.random.PRNGKey(0))
    before, after = ts.model.params, adapted.model.params
    assert bool(ok) and float(stats["adapt_steps"]) == 5
    assert _same(after.decoder, before.decoder)  # output layer and both log-variance bounds
    assert set(after.decoder) == {"w", "b", "max_logvar", "min_logvar"}
    for old, new in zip(before.features, after.features):
        assert not np.array_equal(old["w"], new["w"])  # every hidden layer moved
    assert _same(adapted.model.normalizer, ts.model.normalizer) and _same(adapted.model.elites, ts.model.elites)
    assert _same(adapted.buffer, ts.buffer) and _same(adapted.agent, ts.agent)


def test_ampo_mmd_writes_the_decayed_decoder_back_only_with_mmd_decay(ampo_run):
    """ampo-mmd's adaptation step: with adapt.mmd_decay (the default) the model's decoder weights are
    the adapted copy's, shrunk by the decay, and its biases and log-variance bounds stay; without it
    the decoder is bit-identical. From AMPO's shared run after an epoch (both buffers filled; the
    same model and data shapes), with ampo-mmd's own adaptation state: only its adaptation step is
    compiled, not a whole ampo-mmd epoch."""
    cfg = smoke_config("ampo-mmd")
    assert cfg.adapt.mmd_decay
    ts = jax.tree.map(lambda x: jnp.asarray(x[0]), ampo_run[2][1])
    window = algorithms.model_window(cfg, 1)
    before = ts.model.params.decoder
    for decay in (True, False):
        c = dataclasses.replace(cfg, adapt=dataclasses.replace(cfg.adapt, mmd_decay=decay))
        program = loop.make_train(c, envs.from_config(c))
        ts = ts.replace(adapt=program.adaptation.init(jax.random.PRNGKey(1), ts.model.params))
        adapted, stats, ok = jax.jit(program.steps.adapt)(ts, jnp.int32(5), window, jax.random.PRNGKey(0))
        after = adapted.model.params.decoder
        assert bool(ok) and float(stats["adapt_steps"]) == 5
        assert all(np.array_equal(after[k], before[k]) for k in ("b", "max_logvar", "min_logvar"))
        if decay:
            assert float(jnp.linalg.norm(after["w"])) < float(jnp.linalg.norm(before["w"]))
        else:
            assert np.array_equal(after["w"], before["w"])


@pytest.mark.slow  # an epoch program of its own (45 s from an empty cache)
def test_mbpo_monitoring_critic_measures_w1_without_changing_the_training(mbpo_run):
    """mbpo trains a critic alongside for the W1 metric; the agent, the model and the data are the
    same bit for bit as with the monitor off (the default)."""
    _, _, watched, m_watched = run_epochs("mbpo", 1, {"adapt.monitor": "true"})
    _, _, plain, m_plain = mbpo_run
    assert np.isfinite(m_watched[0]["wasserstein"]) and m_watched[0]["adapt_steps"] == 0
    assert "wasserstein" not in m_plain[0] and plain[1].adapt is None
    for field in ("agent", "model", "buffer", "model_buffer", "env_state", "key"):
        assert _same(getattr(watched[1], field), getattr(plain[1], field)), field
    assert m_watched[0]["eval_return"] == m_plain[0]["eval_return"]


@pytest.mark.slow  # ampo-mmd's whole run (its own programs); make test runs its adaptation step above
def test_ampo_mmd_smoke_runs_end_to_end_with_the_adaptation_columns(tmp_path):
    out = str(tmp_path / "mmd")
    assert cli.main(["train", *ARGS, "--algo", "ampo-mmd", "--out", out]) == 0
    with open(os.path.join(out, "metrics.csv")) as f:
        rows = list(csv.DictReader(f))
    assert [(int(r["seed"]), int(r["epoch"])) for r in rows] == [(s, e) for e in range(4) for s in range(2)]
    for r in rows:
        assert set(rundir.ADAPT_METRICS) <= set(r)
        assert r["wasserstein"] == "" and r["critic_loss"] == ""  # the MMD variant trains no critic
        if r["epoch"] == "0":
            # MMD^2 is the unbiased estimate, which fluctuates around its value, below 0 too: at the
            # smoke batch of 16 per member (a sum of 8 kernels) by a few hundredths (-0.034 seen)
            assert float(r["adapt_steps"]) == 4 and float(r["mmd"]) > -0.1 and float(r["extractor_loss"]) > 0
        else:
            assert float(r["adapt_steps"]) == 0 and r["mmd"] == "" and r["extractor_loss"] == ""
