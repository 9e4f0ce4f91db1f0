"""Config resolution: the paper tables, the smoke preset, dotted overrides and their errors."""

import dataclasses

import pytest

from ampo_jax import config as C
from ampo_jax import algorithms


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


def test_model_based_presets_follow_the_ampo_and_mbpo_tables():
    ip = C.resolve("inverted_pendulum", "mbpo", "paper")
    assert (ip.loop.updates_per_step, ip.mbpo.model_train_freq, ip.mbpo.rollout_schedule) == (30, 125, (0, 1, 1, 1))
    assert (ip.mbpo.rollout_batch_size, ip.mbpo.real_ratio, ip.mbpo.retain_epochs) == (100_000, 0.05, 1)
    hopper = C.resolve("hopper", "mbpo", "paper")
    assert (hopper.loop.updates_per_step, hopper.mbpo.rollout_schedule, hopper.epochs) == (20, (5, 45, 1, 20), 300)
    own = C.resolve("hopper", "mbpo", "mbpo")
    assert (own.mbpo.rollout_schedule, own.epochs) == ((20, 150, 1, 15), 125)
    own_ip = C.resolve("inverted_pendulum", "mbpo", "mbpo")  # MBPO's inverted_pendulum config
    assert (own_ip.loop.updates_per_step, own_ip.loop.init_steps, own_ip.mbpo.model_train_freq) == (10, 500, 250)
    assert (ip.loop.init_steps, own_ip.loop.epoch_length, own_ip.epochs) == (300, 250, 80)
    assert C.resolve("halfcheetah", "mbpo", "paper").mbpo.rollout_schedule == (1, 30, 1, 5)
    assert C.resolve("halfcheetah", "mbpo", "mbpo").mbpo.rollout_schedule == (0, 1, 1, 1)
    assert C.resolve("halfcheetah", "mbpo", "paper").loop.updates_per_step == 40
    human = C.resolve("humanoid", "mbpo", "paper")
    assert (human.mbpo.model_train_freq, human.mbpo.retain_epochs, human.model.hidden_sizes) == (
        1000, 5, (400,) * 4)
    # MBPO does not run the swimmer: its preset keeps the AMPO settings
    assert C.resolve("swimmer", "mbpo", "mbpo") == dataclasses.replace(C.resolve("swimmer", "mbpo", "paper"),
                                                                       preset="mbpo")
    # the model's own numbers (docs/design.md) hold whatever the preset
    assert (hopper.model.ensemble_size, hopper.model.num_elites, hopper.model.hidden_sizes) == (7, 5, (200,) * 4)
    # SAC runs ignore the model tables
    assert C.resolve("hopper", "sac", "paper").loop.updates_per_step == 1
    assert C.resolve("hopper", "mbpo", "paper", {"mbpo.rollout_schedule": "1,10,2,8"}).mbpo.rollout_schedule == (
        1, 10, 2, 8)


def test_adaptation_presets_follow_the_ampo_table_and_the_mmd_overrides():
    ip = C.resolve("inverted_pendulum", "ampo", "paper").adapt
    assert (ip.steps, ip.stop_epoch, ip.batch_size) == ((6,), 6, 64)
    hopper = C.resolve("hopper", "ampo", "paper")
    assert (hopper.adapt.steps, hopper.adapt.stop_epoch, hopper.adapt.batch_size) == ((400,), 40, 256)
    assert (hopper.adapt.critic_steps, hopper.adapt.gp_weight, hopper.adapt.learning_rate) == (5, 10.0, 1e-4)
    cheetah = C.resolve("halfcheetah", "ampo-nostop", "paper").adapt
    assert cheetah.schedule == (0, 30, 100, 1000) and cheetah.stop_epoch == 30
    assert [int(algorithms.schedule_value(cheetah.schedule, e)) for e in (0, 15, 30, 100)] == [100, 550, 1000, 1000]
    assert C.resolve("walker2d", "ampo-sw", "paper").adapt.steps == (1000,)
    assert C.resolve("ant", "ampo-adda", "paper").adapt.stop_epoch == 60
    mmd = C.resolve("hopper", "ampo-mmd", "paper")
    assert (mmd.adapt.steps, mmd.adapt.stop_epoch, mmd.mbpo.rollout_schedule) == ((1000,), 45, (5, 45, 1, 15))
    ant = C.resolve("ant", "ampo-mmd", "paper")
    assert (ant.mbpo.model_train_freq, ant.mbpo.real_ratio, ant.adapt.steps) == (200, 0.1, (2000,))
    # mbpo's monitoring critic (off by default) uses the same numbers; sac has no adaptation phase
    assert C.resolve("hopper", "mbpo", "paper").adapt == hopper.adapt
    assert C.resolve("hopper", "mbpo", "paper", {"adapt.monitor": "true"}).adaptation_phase
    assert not C.resolve("hopper", "mbpo", "paper").adaptation_phase
    assert not C.resolve("hopper", "sac", "paper").adaptation_phase
    assert C.resolve("hopper", "ampo", "paper", {"adapt.steps": "0,30,100,1000"}).adapt.schedule == (0, 30, 100, 1000)


@pytest.mark.parametrize("kwargs, message", [
    (dict(env="hoper", algo="sac"), "unknown env 'hoper'; valid: inverted_pendulum"),
    (dict(env="hopper", algo="ppo"), "unknown algo 'ppo'; valid: sac, mbpo, ampo, ampo-mmd, ampo-sw, ampo-adda, "
                                     "ampo-nostop"),
    (dict(env="hopper", algo="ampo", overrides={"adapt.steps": "1,2"}), "adapt.steps must be one count >= 0 or"),
    (dict(env="hopper", algo="ampo", overrides={"adapt.batch_size": "1"}), "adapt.batch_size must be >= 2"),
    (dict(env="hopper", algo="ampo", overrides={"adapt.stop_epoch": "-2"}), "adapt.stop_epoch must be >= 0, got -2"),
    (dict(env="hopper", algo="mbpo", overrides={"mbpo.model_train_freq": "300"}),
     "loop.epoch_length (1000) must be a multiple of mbpo.model_train_freq (300)"),
    (dict(env="hopper", algo="mbpo", overrides={"mbpo.rollout_schedule": "5,1,1,20"}),
     "mbpo.rollout_schedule must be a,b,x,y with a < b"),
    (dict(env="hopper", algo="mbpo", overrides={"mbpo.rollout_schedule": "0,1,0,1"}), "lengths x, y >= 1"),
    (dict(env="hopper", algo="mbpo", overrides={"mbpo.real_ratio": "1.5"}), "mbpo.real_ratio must be in [0, 1]"),
    (dict(env="hopper", algo="mbpo", overrides={"model.hidden_sizes": "200,200"}),
     "weight_decays needs one coefficient per hidden layer"),
    (dict(env="hopper", algo="mbpo", overrides={"loop.init_steps": "0"}), "mbpo needs real data"),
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
