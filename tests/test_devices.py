"""Seeds sharded over devices (``ampo train --devices``): on 2 forced host CPU devices, in a process
of their own (``sharded_runs.py``). A correctness test, not a speed claim: both devices share the
same 2 cores.

Sharded and unsharded runs agree to float rounding only, not bit for bit: each device's block of
seeds is compiled as a program of its own, which XLA fuses differently, and training amplifies the
rounding from epoch to epoch (the 4-epoch AMPO smoke run on the "fast" env model: losses within
1e-3 after the first epoch and within 5% after the fourth, eval returns within 10% through the
third and within 25% at the fourth, where an AMD EPYC gave 22 and 26 steps of balance; on the "gym"
model one SAC critic loss of 8 was seen 9.5% off at epoch 2)."""

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ampo_jax import cli, exits, run
import smoke_runs

TESTS = os.path.dirname(os.path.abspath(__file__))
CFG = smoke_runs.smoke_config("ampo")
# The tests that read the 2-device process's runs: slow (its sharded programs are compiled for that
# process alone, about 170 s from an empty cache on 2 cores); the device-count checks below are fast.
SHARDED = pytest.mark.slow
LOSSES = ("sac_q_loss", "sac_actor_loss", "sac_entropy", "model_train_loss", "model_val_loss")


def rows(run_dir):
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        return list(csv.DictReader(f))


def column(table, name, epoch=None):
    return np.array([float(r[name]) for r in table if epoch is None or int(r["epoch"]) == epoch])


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("sharded"))
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") +
                                      " --xla_force_host_platform_device_count=2").strip())
    proc = subprocess.run([sys.executable, os.path.join(TESTS, "sharded_runs.py"), out], env=env, cwd=TESTS,
                          capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(os.path.join(out, "report.json")) as f:
        return out, json.load(f)


@pytest.fixture(scope="module")
def unsharded(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("unsharded") / "one")
    run.train(CFG, out, devices=1, log=lambda line: None)
    return out


@SHARDED
def test_every_state_leaf_is_split_over_the_seed_axis_before_and_after_an_epoch(sharded):
    _, report = sharded
    # sharding type, the mesh axis of dim 0, devices, seeds in all and per device
    expected = ["NamedSharding", "seed", 2, CFG.seeds, CFG.seeds // 2]
    assert report["before"] and all(leaf == expected for leaf in report["before"])
    assert report["after"] == report["before"]  # the compiled epoch takes its own output again


@SHARDED
def test_live_progress_fires_once_per_point_not_once_per_device(sharded):
    _, report = sharded
    half = CFG.loop.epoch_length // 2  # two chunks per smoke epoch: model phase (0), real steps (1)
    assert report["progress"] == [[0, 0, 0], [0, 0, 1], [0, half, 0], [0, half, 1]]


@SHARDED
def test_sharded_run_matches_the_unsharded_one_to_rounding(sharded, unsharded):
    two, one = rows(os.path.join(sharded[0], "two")), rows(unsharded)
    assert [(r["seed"], r["epoch"], r["env_steps_total"]) for r in two] == \
           [(r["seed"], r["epoch"], r["env_steps_total"]) for r in one]
    for name in LOSSES:
        np.testing.assert_allclose(column(two, name, 0), column(one, name, 0), rtol=1e-3, err_msg=name)
        np.testing.assert_allclose(column(two, name), column(one, name), rtol=5e-2, err_msg=name)
    np.testing.assert_array_equal(column(two, "eval_return", 0), column(one, "eval_return", 0))
    last = CFG.epochs - 1  # a survival count can flip once the policies differ
    early = [[r for r in table if int(r["epoch"]) < last] for table in (two, one)]
    np.testing.assert_allclose(column(early[0], "eval_return"), column(early[1], "eval_return"), rtol=0.1)
    np.testing.assert_allclose(column(two, "eval_return", last), column(one, "eval_return", last), rtol=0.25)


@SHARDED
def test_a_run_checkpointed_on_2_devices_resumes_on_2_exactly_and_on_1_to_rounding(sharded):
    out, _ = sharded
    two, moved = rows(os.path.join(out, "two")), rows(os.path.join(out, "moved"))
    summary = json.load(open(os.path.join(out, "moved", "summary.json")))
    assert summary["complete"] and summary["sessions"] == 3 and summary["seed_devices"] == 1
    assert json.load(open(os.path.join(out, "moved", "config.json")))["device"]["seed_devices"] == 2
    assert len(moved) == len(two) == CFG.seeds * CFG.epochs
    # epochs 1 and 2 ran on 2 devices, epoch 2 after a restore from the sharded checkpoint: exact
    assert moved[:2 * CFG.seeds] == two[:2 * CFG.seeds]
    # epochs 3 and 4 ran on 1 device from the checkpoint saved sharded over 2
    assert [r["env_steps_total"] for r in moved] == [r["env_steps_total"] for r in two]
    for name in LOSSES:
        np.testing.assert_allclose(column(moved, name), column(two, name), rtol=5e-2, err_msg=name)


@pytest.mark.parametrize("devices, message", [
    ("3", "--devices 3: this machine has 1 local cpu device(s); valid: 1 to 1, or all"),
    ("0", "argument --devices: expected a positive integer or 'all', got '0'"),
    ("two", "argument --devices: expected a positive integer or 'all', got 'two'"),
])
def test_a_device_count_the_machine_lacks_is_one_line_and_writes_nothing(devices, message, tmp_path, capsys):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_:
        cli.main(["train", *smoke_runs.ARGS, "--devices", devices, "--out", str(out)])
    assert exit_.value.code == exits.USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert not out.exists()


class _Dev:
    platform = "gpu"


def test_seeds_that_do_not_split_evenly_are_refused_naming_the_valid_counts(monkeypatch):
    monkeypatch.setattr(run.jax, "local_devices", lambda: [_Dev()] * 4)
    with pytest.raises(run.config_lib.ConfigError) as err:
        run.select_devices(4, 6)
    assert str(err.value) == "--devices 4: 6 seed(s) do not split evenly over 4 devices; valid --devices for 6 seed(s): 1, 2, 3"
    assert len(run.select_devices("all", 8)) == 4 and len(run.select_devices(2, 6)) == 2


def test_the_default_all_takes_the_most_devices_the_seeds_split_over_and_says_so(monkeypatch):
    monkeypatch.setattr(run.jax, "local_devices", lambda: [_Dev()] * 4)
    lines = []
    assert len(run.select_devices("all", 6, lines.append)) == 3
    assert lines == ["6 seed(s) do not split evenly over the 4 local devices: sharding them over 3 "
                     "(--devices picks another count)"]
    assert len(run.select_devices("all", 1, lines.append)) == 1 and len(lines) == 2
    assert len(run.select_devices("all", 4, lines.append)) == 4 and len(lines) == 2  # all fit: no line


def test_the_memory_check_is_per_device_on_an_accelerator_and_for_all_seeds_on_a_cpu(monkeypatch):
    from ampo_jax import cost, envs

    cfg = smoke_runs.smoke_config("mbpo", seeds=4)
    env = envs.from_config(cfg)
    per_seed = cost.memory(cfg, env)["total"]
    monkeypatch.setattr(run.cost, "available_memory", lambda: (int(3 * per_seed / 0.9), "test memory"))
    with pytest.raises(run.MemoryLimitError, match="at most 3 seed"):
        run.check_memory(cfg, env, log=lambda line: None, devices=2)  # a CPU's devices share its memory
    monkeypatch.setattr(run.jax, "devices", lambda: [_Dev()])
    lines = []
    got = run.check_memory(cfg, env, log=lines.append, devices=2)  # 2 seeds on each device: they fit
    assert got["seeds_total"] == 4 * per_seed and "over 2 devices" in lines[0] and "per device" in lines[0]
    with pytest.raises(run.MemoryLimitError, match="at most 3 seed"):
        run.check_memory(cfg, env, log=lambda line: None, devices=1)
    with pytest.raises(run.MemoryLimitError, match="at most 6 seed"):
        run.check_memory(smoke_runs.smoke_config("mbpo", seeds=8), env, log=lambda line: None, devices=2)
