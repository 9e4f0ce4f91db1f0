"""rundir: atomic writes, the numeric reader, the metrics.csv columns, and no jax behind it."""

import ast
import csv
import importlib.util
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ampo_jax import rundir

GOLDEN = os.path.join(os.path.dirname(__file__), "golden")

# metrics.csv's columns as run.metric_columns(cfg) gave them before rundir existed (commit a710f47), and
# model_train_mse (the elites' one-step MSE on the training set) since 2026-12-24
BASE = ("seed", "epoch", "env_steps", "env_steps_total", "eval_return", "eval_return_std", "train_return",
        "train_episodes", "sac_q_loss", "sac_actor_loss", "sac_alpha_loss", "sac_alpha", "sac_entropy",
        "sac_q_mean")
MODEL = ("model_train_loss", "model_val_loss", "model_train_mse", "model_passes", "rollout_length",
         "model_buffer_size", "rollout_terminal_frac", "compounding_error")
ADAPT = ("wasserstein", "mmd", "adapt_steps", "critic_loss", "extractor_loss")


def golden_header(case):
    with open(os.path.join(GOLDEN, case + ".csv"), newline="") as f:
        return tuple(next(csv.reader(f)))


# ----------------------------------------------------------------------------------------------
# atomic writes: a failed write leaves the previous file as it was and no .tmp behind
# ----------------------------------------------------------------------------------------------


def test_write_json_is_indent_1_and_replaces_the_file(tmp_path):
    path = str(tmp_path / "summary.json")
    rundir.write_json(path, {"a": 1})
    rundir.write_json(path, {"complete": True, "x": [1.5, None]})
    assert open(path).read() == json.dumps({"complete": True, "x": [1.5, None]}, indent=1)
    assert os.listdir(tmp_path) == ["summary.json"]


def test_json_that_fails_midway_leaves_the_previous_file_and_no_tmp(tmp_path):
    path = str(tmp_path / "summary.json")
    rundir.write_json(path, {"complete": False})
    before = open(path).read()
    with pytest.raises(TypeError, match="not JSON serializable"):
        rundir.write_json(path, {"complete": True, "epochs_done": 3, "bad": object()})  # fails after "bad":
    assert open(path).read() == before
    assert os.listdir(tmp_path) == ["summary.json"]


def test_csv_that_fails_midway_leaves_the_previous_file_and_no_tmp(tmp_path):
    path = str(tmp_path / "summary.csv")
    rundir.write_csv(path, ["cell", "final_mean"], [{"cell": "a", "final_mean": 1.0}])
    before = open(path, "rb").read()
    assert before == b"cell,final_mean\r\na,1.0\r\n"  # csv's own line ends, as before
    with pytest.raises(ValueError):  # the header and a row are written, then a row with a wrong key
        rundir.write_csv(path, ["cell", "final_mean"], [{"cell": "b", "final_mean": 2.0}, {"cel": "c"}])
    assert open(path, "rb").read() == before
    assert os.listdir(tmp_path) == ["summary.csv"]


def test_an_error_inside_atomic_path_removes_the_tmp_and_keeps_the_file(tmp_path):
    path = str(tmp_path / "figure.png")
    rundir.write_text(path, "old")
    with pytest.raises(RuntimeError, match="savefig failed"):
        with rundir.atomic_path(path) as tmp:
            assert tmp == path + ".tmp" and os.path.dirname(tmp) == str(tmp_path)
            with open(tmp, "w") as f:
                f.write("half a fi")
            raise RuntimeError("savefig failed")
    assert open(path).read() == "old" and os.listdir(tmp_path) == ["figure.png"]
    # a file that did not exist stays absent; an error before the tmp exists is passed through too
    with pytest.raises(KeyboardInterrupt):
        with rundir.atomic_path(str(tmp_path / "new.md")):
            raise KeyboardInterrupt
    assert os.listdir(tmp_path) == ["figure.png"]
    with rundir.atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            f.write("new")
        assert open(path).read() == "old"  # the old file until the rename
    assert open(path).read() == "new" and os.listdir(tmp_path) == ["figure.png"]


def test_appender_adds_rows_after_write_csv_and_flushes_each_write(tmp_path):
    path = str(tmp_path / "times.csv")
    rundir.write_csv(path, rundir.TIME_COLUMNS, [{"epoch": 0, "env_steps": 50, "epoch_time_s": 1.5,
                                                  "wall_time_s": 2.0}])
    with rundir.CsvAppender(path, rundir.TIME_COLUMNS) as out:
        out.write([{"epoch": 1, "env_steps": 100, "epoch_time_s": 0.25, "wall_time_s": 2.25}])
        assert open(path).read().endswith("1,100,0.25,2.25\n")  # readable while the run goes on
    times = rundir.read_times(str(tmp_path))
    np.testing.assert_array_equal(times["epoch_time_s"], [1.5, 0.25])


# ----------------------------------------------------------------------------------------------
# readers
# ----------------------------------------------------------------------------------------------


def test_read_csv_gives_nan_for_empty_and_missing_cells_never_zero(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("seed,epoch,train_return,wasserstein\n0,0,,1.5\n1,0,3.0,\n0,1,4.0\n")
    m = rundir.read_csv(str(path))
    assert list(m) == ["seed", "epoch", "train_return", "wasserstein"]
    np.testing.assert_array_equal(m["seed"], [0, 1, 0])
    assert np.isnan(m["train_return"][0]) and m["train_return"][1] == 3.0
    assert np.isnan(m["wasserstein"][1]) and np.isnan(m["wasserstein"][2])  # empty; cut short
    path.write_text("seed,epoch\n0,zero\n")
    with pytest.raises(rundir.RunDirError, match="expected numbers in every cell"):
        rundir.read_csv(str(path))


def test_readers_of_a_run_folder(tmp_path):
    run_dir = str(tmp_path)
    assert rundir.read_summary(run_dir) is None and rundir.read_times(run_dir) is None
    assert not rundir.is_run_dir(run_dir) and not rundir.has_metrics(run_dir)
    with pytest.raises(rundir.RunDirError, match="holds no ampo run to resume"):
        rundir.read_config(run_dir)
    (tmp_path / rundir.CONFIG).write_text("{not json")
    with pytest.raises(rundir.RunDirError, match="config.json: not valid JSON"):
        rundir.read_config(run_dir)
    rundir.write_json(os.path.join(run_dir, rundir.CONFIG), {"config": {"algo": "sac"}})
    rundir.write_json(os.path.join(run_dir, rundir.SUMMARY), {"complete": True})
    assert rundir.read_config(run_dir) == {"config": {"algo": "sac"}} and rundir.is_run_dir(run_dir)
    assert rundir.read_summary(run_dir) == {"complete": True}
    (tmp_path / rundir.TIMES).write_text("epoch,env_steps\n0,50\n")
    assert rundir.read_times(run_dir) is None  # an old times.csv without epoch_time_s


def test_check_out_dir_refuses_what_it_must(tmp_path):
    rundir.check_out_dir(str(tmp_path / "new"), overwrite=False)
    (tmp_path / "file").write_text("x")
    with pytest.raises(rundir.RunDirError, match="exists and is not a directory"):
        rundir.check_out_dir(str(tmp_path / "file"), overwrite=True)
    with pytest.raises(rundir.RunDirError, match="pass --overwrite"):
        rundir.check_out_dir(str(tmp_path), overwrite=False)
    with pytest.raises(rundir.RunDirError, match="not replacing a folder that is not an ampo run"):
        rundir.check_out_dir(str(tmp_path), overwrite=True)
    (tmp_path / "config.json").write_text("{}")
    rundir.check_out_dir(str(tmp_path), overwrite=True)


def test_formatting():
    assert rundir.format_bytes(3 * 2**20) == "3.0 MiB" and rundir.format_bytes(1.5 * 2**30) == "1.50 GiB"
    assert rundir.format_duration(187.4) == "3m07s" and rundir.format_duration(3900) == "1h05m"
    assert rundir.format_duration(0) == "0m00s"


# ----------------------------------------------------------------------------------------------
# columns
# ----------------------------------------------------------------------------------------------


def test_metric_columns_are_todays_for_sac_mbpo_and_ampo():
    from ampo_jax import config, learners

    def columns(algo, overrides=None):
        return learners.get(algo).columns(config.resolve("inverted_pendulum", algo, "smoke", overrides))

    assert columns("sac") == BASE == golden_header("inverted_pendulum-sac")
    assert columns("mbpo") == BASE + MODEL == golden_header("inverted_pendulum-mbpo")  # the W1 monitor is off by default
    assert columns("mbpo", {"adapt.monitor": "true"}) == BASE + MODEL + ADAPT
    assert columns("ampo") == BASE + MODEL + ADAPT == golden_header("inverted_pendulum-ampo")


def test_metric_names_are_the_epoch_programs_of_before():
    """The names as loop.py and adaptation.py defined them at commit a710f47 (the epoch program now
    takes them from here)."""
    assert rundir.SAC_METRICS == ("q_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean")
    assert rundir.MODEL_METRICS == MODEL and rundir.ADAPT_METRICS == ADAPT
    assert rundir.PHASES == ("env", "model", "rollout", "adapt", "sac", "plan", "trpo", "eval")  # plan: pets; trpo: slbo
    assert rundir.HOST_COLUMNS == BASE[:4] and rundir.METRIC_COLUMNS == BASE
    assert rundir.TIME_COLUMNS == ("epoch", "env_steps", "epoch_time_s", "wall_time_s")


# ----------------------------------------------------------------------------------------------
# no jax
# ----------------------------------------------------------------------------------------------


def test_rundir_source_imports_only_the_standard_library_and_numpy():
    """rundir's own source: every import is of the standard library or numpy (no jax, no ampo_jax
    module that could bring jax in)."""
    path = importlib.util.find_spec("ampo_jax.rundir").origin
    tree = ast.parse(open(path).read())
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert names <= set(sys.stdlib_module_names) | {"numpy"}, names


def test_plot_and_rundir_import_without_jax():
    """In a fresh interpreter, with the package's ``__init__`` (which imports jax to set up the
    compilation cache) replaced by an empty package of the same path, importing ``ampo_jax.rundir``
    and ``ampo_jax.plot`` (and through it ``ampo_jax.algorithms``) loads no jax module at all. This
    is stronger than comparing ``sys.modules`` before and after ``import ampo_jax.plot``, where the
    package's ``__init__`` has loaded jax already."""
    code = """
import importlib.util, sys, types
pkg = types.ModuleType("ampo_jax")
pkg.__path__ = list(importlib.util.find_spec("ampo_jax").submodule_search_locations)
sys.modules["ampo_jax"] = pkg
import ampo_jax.rundir, ampo_jax.plot
loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "jaxlib", "flax", "optax"))
assert not loaded, loaded
assert {"ampo_jax.rundir", "ampo_jax.plot", "ampo_jax.algorithms"} <= set(sys.modules)
print("no jax")
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.strip() == "no jax", result.stderr
