"""The table of algorithms and the schedules: one answer whether asked from the host or the program."""

import jax
import jax.numpy as jnp
import pytest

from ampo_jax import algorithms
from ampo_jax import config as C


@pytest.mark.parametrize("algo", algorithms.NAMES)
def test_host_and_traced_schedules_agree_at_every_epoch(algo):
    cfg = C.resolve("halfcheetah", algo, "paper", {"adapt.stop_epoch": "12"})  # k and G2 both schedules
    epochs = list(range(0, 60))
    traced = jax.jit(jax.vmap(lambda e: jnp.stack([algorithms.rollout_length(cfg, e), algorithms.adapt_steps(cfg, e),
                                                   jnp.asarray(algorithms.adapting(cfg, e), jnp.int32)])))
    got = traced(jnp.asarray(epochs, jnp.int32)).tolist()
    host = [[algorithms.rollout_length(cfg, e), algorithms.adapt_steps(cfg, e), int(algorithms.adapting(cfg, e))]
            for e in epochs]
    assert got == host
    assert all(isinstance(v, int) for row in host[:2] for v in row[:2])


def test_adaptation_runs_while_epoch_le_stop_except_for_nostop_and_never_without_a_phase():
    monitored = {"adapt.stop_epoch": "3", "adapt.monitor": "true"}
    on = {name: [algorithms.adapting(C.resolve("hopper", name, "paper", monitored), e)
                 for e in range(6)] for name in algorithms.NAMES}
    assert on["sac"] == on["pets"] == [False] * 6
    assert on["ampo-nostop"] == [True] * 6
    for name in ("mbpo", "ampo", "ampo-mmd", "ampo-sw", "ampo-adda"):
        assert on[name] == [True] * 4 + [False] * 2, name
    no_monitor = C.resolve("hopper", "mbpo", "paper")  # the default
    assert algorithms.adaptation_variant(no_monitor) is None and not algorithms.adapting(no_monitor, 0)


def test_the_table_decides_what_the_config_says_an_algorithm_is():
    expected = {"sac": (False, False), "mbpo": (True, False), "ampo": (True, True), "ampo-mmd": (True, True),
                "ampo-sw": (True, True), "ampo-adda": (True, True), "ampo-nostop": (True, True),
                "pets": (True, False), "slbo": (True, False)}
    assert set(expected) == set(algorithms.NAMES) == set(C.ALGOS)
    for name, (model_based, adapts) in expected.items():
        cfg = C.resolve("hopper", name, "smoke")
        assert (cfg.model_based, cfg.adapts) == (model_based, adapts), name
        assert algorithms.get(name).monitored == (name == "mbpo")
        assert algorithms.get(name).rollouts == (model_based and name not in ("pets", "slbo"))
        assert algorithms.get(name).learner == {"pets": "planning", "slbo": "stages"}.get(name, "dyna")
        assert algorithms.get(name).chunked == (model_based and name != "slbo")
    for name in ("pets", "slbo"):
        assert algorithms.rollout_length(C.resolve("hopper", name, "paper"), 10) == 0
    assert algorithms.chunks_per_epoch(C.resolve("hopper", "slbo", "paper")) == 1  # a stage trains once, after collecting
    with pytest.raises(KeyError, match="unknown algo 'trpo'; valid: sac, mbpo"):
        algorithms.get("trpo")


def test_sizes_follow_the_schedules_largest_and_current_k():
    cfg = C.resolve("hopper", "mbpo", "paper")
    k_max = algorithms.max_rollout_length(cfg)
    assert k_max == max(algorithms.rollout_length(cfg, e) for e in range(cfg.epochs)) == 20
    assert algorithms.model_buffer_capacity(cfg) == algorithms.model_window(cfg, k_max)
    assert algorithms.chunks_per_epoch(C.resolve("hopper", "sac", "paper")) == 1
    assert algorithms.real_batch_size(C.resolve("hopper", "sac", "paper")) == 256
