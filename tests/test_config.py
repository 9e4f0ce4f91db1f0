"""Config resolution: the paper tables, the smoke preset, dotted overrides and their errors."""

import pytest

from ampo_jax import config as C


def test_paper_preset_takes_the_paper_table_values():
    cfg = C.resolve("inverted_pendulum", "sac", "paper")
    assert (cfg.loop.epoch_length, cfg.loop.init_steps, cfg.epochs) == (250, 300, 80)
    assert cfg.sac.target_entropy == -0.05 and cfg.loop.updates_per_step == 1
    cfg = C.resolve("halfcheetah", "sac", "paper")
    assert (cfg.loop.epoch_length, cfg.loop.init_steps, cfg.sac.target_entropy) == (1000, 5000, -3.0)
    assert (cfg.sac.gamma, cfg.sac.tau, cfg.sac.batch_size, cfg.sac.hidden_sizes) == (0.99, 5e-3, 256, (256, 256))


def test_smoke_preset_is_tiny_but_keeps_the_env_facts():
    cfg = C.resolve("hopper", "sac", "smoke")
    assert cfg.loop.epoch_length <= 100 and cfg.loop.init_steps <= 200 and cfg.epochs <= 3
    assert cfg.sac.target_entropy == -1.0


def test_set_overrides_parse_to_the_field_type():
    cfg = C.resolve("hopper", "sac", "paper", {"sac.actor_lr": "1e-4", "loop.epoch_length": "500",
                                               "sac.hidden_sizes": "64,32", "epochs": "3"})
    assert cfg.sac.actor_lr == 1e-4 and cfg.loop.epoch_length == 500 and cfg.epochs == 3
    assert cfg.sac.hidden_sizes == (64, 32)


def test_set_alias_sac_lr_sets_all_three_learning_rates():
    cfg = C.resolve("hopper", "sac", "paper", {"sac.lr": "1e-4"})
    assert cfg.sac.actor_lr == cfg.sac.critic_lr == cfg.sac.alpha_lr == 1e-4


def test_top_level_arguments_override_the_preset():
    cfg = C.resolve("hopper", "sac", "smoke", seeds=4, seed=7, epochs=9)
    assert (cfg.seeds, cfg.seed, cfg.epochs) == (4, 7, 9)


@pytest.mark.parametrize("kwargs, message", [
    (dict(env="hoper", algo="sac"), "unknown env 'hoper'; valid: inverted_pendulum"),
    (dict(env="hopper", algo="ppo"), "unknown algo 'ppo'; valid: sac"),
    (dict(env="hopper", algo="mbpo"), "algo 'mbpo' is not implemented yet"),
    (dict(env="hopper", algo="sac", overrides={"sac.actor_lrr": "1"}), "did you mean sac.actor_lr"),
    (dict(env="hopper", algo="sac", overrides={"sac.batch_size": "abc"}), "expected int, got 'abc'"),
    (dict(env="hopper", algo="sac", overrides={"sac.batch_size": "2.5"}), "expected int"),
    (dict(env="hopper", algo="sac", overrides={"sac.gamma": "2"}), "sac.gamma must be in [0, 1]"),
    (dict(env="hopper", algo="sac", overrides={"loop.epoch_length": "0"}), "loop.epoch_length must be a positive"),
    (dict(env="hopper", algo="sac", seeds=0), "seeds must be a positive integer, got 0"),
])
def test_bad_values_raise_one_line_errors_naming_them(kwargs, message):
    env, algo = kwargs.pop("env"), kwargs.pop("algo")
    overrides = kwargs.pop("overrides", None)
    with pytest.raises(C.ConfigError) as err:
        C.resolve(env, algo, "paper", overrides, **kwargs)
    assert message in str(err.value) and "\n" not in str(err.value)
