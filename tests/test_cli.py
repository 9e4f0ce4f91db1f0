"""The `ampo` CLI and the run directory contract, end to end on the smoke preset."""

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ampo_jax import cli, rundir
from smoke_runs import ENV, EPOCHS, PRESET

# SAC (the default algo) at the shared smoke size: 4 epochs; 2 seeds (or 1, where a test says)
SMOKE = ["train", "--env", ENV, "--preset", PRESET, "--epochs", str(EPOCHS)]


def read_metrics(path):
    with open(os.path.join(path, "metrics.csv")) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def two_seed_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("runs") / "two")
    assert cli.main(SMOKE + ["--seeds", "2", "--out", out]) == 0
    return out


def test_help_lists_every_option_with_its_default(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["train", "--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    for option in ("--env", "--algo", "--seeds", "--seed", "--epochs", "--preset", "--out", "--set",
                   "--overwrite", "--resume", "--checkpoint-every", "--progress"):
        assert option in text
    assert "default: 1" in text and "default: paper" in text
    assert "sac.actor_lr = 0.0003" in text and "loop.epoch_length = 1000" in text


def test_smoke_run_writes_the_run_directory(two_seed_run):
    files = set(os.listdir(two_seed_run))
    assert {"config.json", "metrics.csv", "times.csv", "summary.json", "tb", "checkpoints"} <= files
    assert any(name.startswith("events.out.tfevents") for name in os.listdir(os.path.join(two_seed_run, "tb")))
    meta = json.load(open(os.path.join(two_seed_run, "config.json")))
    assert meta["config"]["env"] == "inverted_pendulum" and meta["config"]["seeds"] == 2
    assert {"python", "jax", "jaxlib", "flax", "mujoco"} <= set(meta["versions"])
    assert meta["device"]["platform"] == "cpu"
    rows = read_metrics(two_seed_run)
    assert list(rows[0]) == list(rundir.METRIC_COLUMNS)
    assert [(int(r["seed"]), int(r["epoch"])) for r in rows] == [(s, e) for e in range(EPOCHS) for s in range(2)]
    init, length = meta["config"]["loop"]["init_steps"], meta["config"]["loop"]["epoch_length"]
    for r in rows:
        assert int(r["env_steps"]) == (int(r["epoch"]) + 1) * length
        assert int(r["env_steps_total"]) == init + int(r["env_steps"])
        assert 0 < float(r["eval_return"]) <= meta["config"]["loop"]["eval_max_steps"]
        assert np.isfinite(float(r["sac_q_loss"])) and float(r["sac_alpha"]) > 0


def test_a_seeds_run_does_not_depend_on_its_slot_or_its_neighbour(two_seed_run, tmp_path):
    """Seeds 1 and 2 in one program: seed 1, now in the first slot beside seed 2, equals seed 1 of the
    2-seed run of seeds 0 and 1 (the second slot), with the same compiled programs."""
    out = str(tmp_path / "shifted")
    assert cli.main(SMOKE + ["--seeds", "2", "--seed", "1", "--out", out]) == 0
    shifted = read_metrics(out)
    assert [r["seed"] for r in shifted] == ["1", "2"] * EPOCHS
    first = [r for r in shifted if r["seed"] == "1"]
    second = [r for r in read_metrics(two_seed_run) if r["seed"] == "1"]
    assert len(first) == len(second) == EPOCHS
    for a, b in zip(first, second):
        for name in a:
            np.testing.assert_allclose(float(a[name]), float(b[name]), rtol=1e-5, atol=1e-6, err_msg=name)


@pytest.mark.slow  # a 1-seed program of its own (60 s from an empty cache); the slot test above is fast
def test_two_seed_run_seed_1_equals_one_seed_run_of_seed_1(two_seed_run, tmp_path):
    out = str(tmp_path / "one")
    assert cli.main(SMOKE + ["--seeds", "1", "--seed", "1", "--out", out]) == 0
    single = read_metrics(out)
    paired = [r for r in read_metrics(two_seed_run) if r["seed"] == "1"]
    assert len(single) == len(paired) == EPOCHS
    for a, b in zip(single, paired):
        for name in a:
            np.testing.assert_allclose(float(a[name]), float(b[name]), rtol=1e-5, atol=1e-6, err_msg=name)


def test_same_command_twice_gives_identical_metrics(two_seed_run, tmp_path):
    out = str(tmp_path / "again")
    assert cli.main(SMOKE + ["--seeds", "2", "--out", out]) == 0
    with open(os.path.join(out, "metrics.csv")) as a, open(os.path.join(two_seed_run, "metrics.csv")) as b:
        assert a.read() == b.read()  # wall-clock times are in times.csv


def test_non_empty_out_dir_is_refused_unless_overwrite(two_seed_run, capsys):
    before = open(os.path.join(two_seed_run, "metrics.csv")).read()
    with pytest.raises(SystemExit) as exit_:
        cli.main(SMOKE + ["--out", two_seed_run])
    assert exit_.value.code == 2
    assert "--overwrite" in capsys.readouterr().err
    assert open(os.path.join(two_seed_run, "metrics.csv")).read() == before


def test_overwrite_refuses_a_folder_that_is_not_a_run(tmp_path, capsys):
    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(SystemExit) as exit_:
        cli.main(SMOKE + ["--out", str(tmp_path), "--overwrite"])
    assert exit_.value.code == 2 and "not an ampo run" in capsys.readouterr().err
    assert (tmp_path / "precious.txt").read_text() == "keep me"


@pytest.mark.parametrize("args, message", [
    (["--env", "hoper"], "unknown env 'hoper'"),
    (["--env", "hopper", "--algo", "ppo"], "unknown algo 'ppo'"),
    (["--env", "hopper", "--seeds", "0"], "--seeds must be a positive integer, got 0"),
    (["--env", "hopper", "--epochs", "-1"], "--epochs must be a positive integer, got -1"),
    (["--env", "hopper", "--seeds", "two"], "invalid int value: 'two'"),
    (["--env", "hopper", "--set", "sac.nope=1"], "--set sac.nope: no such config field"),
    (["--env", "hopper", "--set", "sac.batch_size=big"], "expected int, got 'big'"),
    (["--env", "hopper", "--set", "epochs"], "--set expects key=value"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(args, message, tmp_path, capsys):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_:
        cli.main(["train", "--out", str(out)] + args)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()


def test_console_entry_point_reports_bad_input_without_traceback(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "ampo_jax", "train", "--env", "nope", "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "ampo: error: unknown env 'nope'; valid: inverted_pendulum, swimmer, hopper, walker2d, ant, "
        "halfcheetah, humanoid"]
    assert not out.exists()


def test_plot_of_a_real_run_folder_writes_its_learning_curves(two_seed_run, tmp_path):
    out = tmp_path / "figs"
    assert cli.main(["plot", two_seed_run, "--out", str(out)]) == 0
    png = (out / "learning_curves.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert sorted(os.listdir(out)) == ["learning_curves.png"]  # SAC: no model figures


def test_plot_of_a_folder_without_runs_is_a_one_line_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["plot", str(tmp_path)])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and str(tmp_path) in err and len(err.strip().splitlines()) == 1
