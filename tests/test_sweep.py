"""Sweeps: cells from a TOML file, run once each, skipped when complete, resumed when started."""

import csv
import dataclasses
import glob
import json
import os
import shutil
import socket
import subprocess
import sys
import threading

import numpy as np
import pytest

from ampo_jax import cli, cost, envs, executors, planner, run, rundir, slbo, stats, sweep
from ampo_jax.sweep import locks

SWEEP = """
description = "two SAC cells"
envs = ["inverted_pendulum"]
algos = ["sac"]
seeds = 2
preset = "smoke"
epochs = 4  # the shared smoke size (tests/smoke_runs.py): test_cli's SAC programs

[[variants]]
name = "seeds0-1"

[[variants]]
name = "seeds5-6"
set = {"seed" = 5}
"""


def write(tmp_path, text, name="s.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def read_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_cells_are_env_x_algo_x_variant_with_their_overrides(tmp_path):
    path = write(tmp_path, """
envs = ["hopper", "walker2d"]
algos = ["ampo", "mbpo"]
seeds = 3
set = {"adapt.monitor" = false}
env_set.hopper = {"mbpo.rollout_schedule" = [0, 1, 1, 1]}
[[variants]]
name = "G2=100"
set = {"adapt.steps" = 100}
algos = ["ampo"]
[[variants]]
name = ""
algos = ["mbpo"]
[smoke]
envs = ["inverted_pendulum"]
preset = "smoke"
""")
    spec, cells = sweep.load(path)
    assert [c.name for c in cells] == ["hopper-ampo-G2=100", "hopper-mbpo", "walker2d-ampo-G2=100", "walker2d-mbpo"]
    assert [c.label for c in cells] == ["ampo G2=100", "mbpo", "ampo G2=100", "mbpo"]
    hopper_ampo, _, walker_ampo, walker_mbpo = (c.config for c in cells)
    assert hopper_ampo.adapt.steps == (100,) and hopper_ampo.mbpo.rollout_schedule == (0, 1, 1, 1)
    assert walker_ampo.mbpo.rollout_schedule == (0, 1, 1, 1)  # walker2d's paper value is k = 1 too
    assert walker_mbpo.adapt.steps == (1000,) and not walker_mbpo.adapt.monitor
    assert all(c.config.seeds == 3 and c.config.preset == "paper" for c in cells)
    _, smoke = sweep.load(path, "smoke")
    assert [c.name for c in smoke] == ["inverted_pendulum-ampo-G2=100", "inverted_pendulum-mbpo"]
    assert smoke[0].config.preset == "smoke" and smoke[0].config.loop.epoch_length == 50


def test_every_experiment_file_loads_at_both_sizes():
    files = sorted(glob.glob(os.path.join(os.path.dirname(__file__), "..", "experiments", "*.toml")))
    assert len(files) == 13
    for path in files:
        for size in sweep.cells.SIZES:
            _, cells = sweep.load(path, size)
            assert cells and len({c.name for c in cells}) == len(cells)
            if size == "smoke":
                assert all(c.config.env == "inverted_pendulum" for c in cells)


@pytest.mark.parametrize("text, message", [
    ('envs = ["hoper"]\nalgos = ["sac"]', "unknown env 'hoper' in envs"),
    ('envs = ["hopper"]\nalgos = ["ppo"]', "unknown algo 'ppo' in algos"),
    ('envs = ["hopper"]', "algos is required"),
    ('envs = ["hopper"]\nalgos = ["sac"]\nseed_count = 2', "unknown key 'seed_count'"),
    ('envs = ["hopper"]\nalgos = ["sac"]\nset = {"sac.lrr" = 1}', "cell hopper-sac: --set sac.lrr: no such config field"),
    ('envs = ["hopper"]\nalgos = ["sac"]\n[[variants]]\nname = "a"\n[[variants]]\nname = "a"', "both named"),
    ('envs = ["hopper"\n', "not valid TOML"),
])
def test_bad_sweep_files_are_one_line_errors(tmp_path, capsys, text, message):
    path = write(tmp_path, text)
    with pytest.raises(SystemExit) as exit_:
        cli.main(["sweep", path, "--out", str(tmp_path / "out"), "--dry-run"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_smoke_size_needs_a_smoke_table(tmp_path):
    with pytest.raises(sweep.SweepError, match="no \\[smoke\\] table"):
        sweep.load(write(tmp_path, 'envs = ["hopper"]\nalgos = ["sac"]'), "smoke")


def test_dry_run_prints_the_plan_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(["sweep", write(tmp_path, SWEEP), "--out", str(out), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "inverted_pendulum-sac-seeds0-1" in text and "inverted_pendulum-sac-seeds5-6" in text
    assert "MiB" in text and "2 cells, estimated" in text and text.count(" new ") == 2
    assert not out.exists()


def test_the_cost_rates_are_dated_sourced_and_cover_every_env():
    rates = cost.rates()
    assert rates["date"] and rates["machine"] and rates["source"]
    assert set(rates["env_steps_per_s"]) == set(rates["gym_env_steps_per_s"]) == set(envs.ENV_NAMES)
    measured = ("sac_gflops", "model_gflops", "planner_gflops", "adapt_iter_s_hopper", "compile_s")
    assert all(rates[k] > 0 for k in measured)
    assert set(rates["sources"]) == {*measured, "env_steps_per_s", "gym_env_steps_per_s"}


def test_estimate_scales_with_seeds_and_epochs():
    _, cells = sweep.load(os.path.join(os.path.dirname(__file__), "..", "experiments", "main.toml"))
    gym_sac = next(c.config for c in cells if c.name == "hopper-sac")
    # the bounds below were set on the "fast" env model's rates, where env steps are a small part
    cells = [dataclasses.replace(c, config=dataclasses.replace(c.config, env_model="fast")) for c in cells]
    hopper = next(c.config for c in cells if c.name == "hopper-mbpo")
    compile_s = cost.rates()["compile_s"]
    one = cost.seconds(dataclasses.replace(hopper, seeds=1), 11, 3, 10) - compile_s
    two = cost.seconds(dataclasses.replace(hopper, seeds=2), 11, 3, 10) - compile_s
    assert two == pytest.approx(2 * one) and one > 0
    sac_cell = next(c.config for c in cells if c.name == "hopper-sac")
    sac_s = cost.seconds(dataclasses.replace(sac_cell, seeds=1), 11, 3, 10) - compile_s
    # 10 epochs of 1000 SAC updates at the measured 91 updates/s, plus env steps and evaluation
    assert 10 * 1000 / 91 * 0.8 < sac_s < 10 * 1000 / 91 * 1.4
    # the "gym" model differs by its env steps alone: the epoch's real steps and its evaluation's
    rates, lc = cost.rates(), gym_sac.loop
    gym_s = cost.seconds(dataclasses.replace(gym_sac, seeds=1), 11, 3, 10) - compile_s
    env_steps = 10 * (lc.epoch_length + lc.eval_max_steps * lc.eval_episodes ** 0.5)
    assert gym_s - sac_s == pytest.approx(env_steps * (1 / rates["gym_env_steps_per_s"]["hopper"]
                                                       - 1 / rates["env_steps_per_s"]["hopper"]))
    assert one > 20 * sac_s  # G3 = 20 and the model on top
    pets = next(c.config for c in cells if c.name == "hopper-pets")
    pets_s = cost.seconds(dataclasses.replace(pets, seeds=1), 11, 3, 1) - compile_s
    # an epoch plans 1,000 real steps and 10 x 1,000 evaluation steps at 1.5M member passes each
    per_plan = planner.flops_per_step(pets.planner, pets.model, 11, 3) / (cost.rates()["planner_gflops"] * 1e9)
    assert 11_000 * per_plan < pets_s < 11_000 * per_plan * 1.2
    slbo_cell = next(c.config for c in cells if c.name == "hopper-slbo")
    slbo_s = cost.seconds(dataclasses.replace(slbo_cell, seeds=1), 11, 3, 1) - compile_s
    # a stage: 10,000 real steps, then its model steps, virtual rollouts and TRPO updates by their FLOPs
    f = slbo.flops_per_stage(slbo_cell.slbo, slbo_cell.trpo, slbo_cell.model, 11, 3)
    learning_s = (f["model"] + f["rollouts"]) / (rates["model_gflops"] * 1e9) + f["trpo"] / (rates["sac_gflops"] * 1e9)
    assert learning_s + 10_000 / rates["env_steps_per_s"]["hopper"] < slbo_s < learning_s * 1.05


@pytest.fixture(scope="module")
def one_process_sweep(tmp_path_factory):
    """SWEEP trained in this process: (its file, its output folder), which the tests read, not change."""
    tmp = tmp_path_factory.mktemp("sweep")
    path, out = write(tmp, SWEEP), str(tmp / "one")
    assert cli.main(["sweep", path, "--out", out]) == 0
    return path, out


def test_sweep_runs_each_cell_once_then_skips_and_resumes(one_process_sweep, tmp_path, capsys):
    path, out = one_process_sweep[0], str(tmp_path / "out")
    shutil.copytree(one_process_sweep[1], out)
    cells = ["inverted_pendulum-sac-seeds0-1", "inverted_pendulum-sac-seeds5-6"]
    for name in cells:
        assert rundir.read_summary(os.path.join(out, name))["complete"]
    summary = read_rows(os.path.join(out, "summary.csv"))
    assert [r["cell"] for r in summary] == cells
    for r in summary:  # the summary equals the cell's own metrics, by hand
        rows = read_rows(os.path.join(out, r["cell"], "metrics.csv"))
        last = [float(x["eval_return"]) for x in rows if x["epoch"] == "3"]
        best = [max(float(x["eval_return"]) for x in rows if x["seed"] == s) for s in {x["seed"] for x in rows}]
        assert float(r["final_mean"]) == pytest.approx(np.mean(last), abs=0.01)
        assert float(r["final_std"]) == pytest.approx(np.std(last), abs=0.01)
        assert float(r["best_mean"]) == pytest.approx(np.mean(best), abs=0.01)
        lo, hi = stats.bootstrap_ci(last)
        assert float(r["final_iqm"]) == pytest.approx(stats.iqm(last), abs=0.01)
        assert (float(r["final_ci_low"]), float(r["final_ci_high"])) == pytest.approx((lo, hi), abs=0.01)
        curves = [[float(x["eval_return"]) for x in rows if x["seed"] == s] for s in sorted({x["seed"] for x in rows})]
        areas = [stats.auc(c, [250 * (e + 1) for e in range(len(c))]) for c in curves]  # smoke: 50-step epochs
        assert float(r["auc_iqm"]) == pytest.approx(stats.iqm([np.mean(c) for c in curves]), abs=0.01)
        assert float(r["auc_iqm"]) == pytest.approx(stats.iqm(areas), abs=0.01)  # equal epochs: the mean
        assert r["epochs_done"] == "4" and r["status"] == "done"
    assert "| inverted_pendulum-sac-seeds5-6 | inverted_pendulum | sac | seeds5-6 | 2 | 4/4 |" in open(
        os.path.join(out, "summary.md")).read()
    assert run.load_run_config(os.path.join(out, cells[1])).seed == 5
    assert {r["seed"] for r in read_rows(os.path.join(out, cells[1], "metrics.csv"))} == {"5", "6"}

    # a second call skips the finished cells; a started cell (its run crashed) resumes
    before = {name: open(os.path.join(out, name, "metrics.csv")).read() for name in cells}
    capsys.readouterr()
    assert cli.main(["sweep", path, "--out", out]) == 0
    assert capsys.readouterr().out.count("done, skipped") == 2
    for name in cells:
        assert open(os.path.join(out, name, "metrics.csv")).read() == before[name]

    os.remove(os.path.join(out, cells[1], "summary.json"))  # as if killed in its last epoch
    assert cli.main(["sweep", path, "--out", out]) == 0
    text = capsys.readouterr().out
    assert "done, skipped" in text and f"{cells[1]}: resuming" in text
    assert open(os.path.join(out, cells[1], "metrics.csv")).read() == before[cells[1]]

    # the file now gives the started cell another config: refused, the cell untouched
    os.remove(os.path.join(out, cells[1], "summary.json"))
    changed = write(tmp_path, SWEEP.replace("\"seed\" = 5", "\"sac.lr\" = 2e-3"), "changed.toml")
    with pytest.raises(SystemExit) as exit_:
        cli.main(["sweep", changed, "--out", out])
    assert exit_.value.code == 2 and "another config" in capsys.readouterr().err
    assert open(os.path.join(out, cells[1], "metrics.csv")).read() == before[cells[1]]


def test_workers_train_the_same_cells_as_one_process(one_process_sweep, tmp_path, capsys):
    """--workers 2: each cell in an `ampo sweep --cell` process of its own, both at once, each pinned to
    its half of the CPUs (on a machine with 2 or more); every metrics.csv equals the one-process
    sweep's, byte for byte, and the summary is the same."""
    (path, one), two = one_process_sweep, str(tmp_path / "two")
    capsys.readouterr()
    assert cli.main(["sweep", path, "--out", two, "--workers", "2"]) == 0
    text = capsys.readouterr().out
    cells = ["inverted_pendulum-sac-seeds0-1", "inverted_pendulum-sac-seeds5-6"]
    for name in cells:
        assert f"{name}: worker pid" in text and f"[{name}] " in text  # its output relayed, prefixed
        assert open(os.path.join(two, name, "metrics.csv")).read() == open(os.path.join(one, name, "metrics.csv")).read()
        assert not os.path.exists(locks.lock_path(two, name))
    for share in executors.cpu_shares(os.sched_getaffinity(0), 2):
        assert f"on CPUs {executors._cpu_list(share)}" in text
    assert open(os.path.join(two, "summary.md")).read() == open(os.path.join(one, "summary.md")).read()
    capsys.readouterr()
    assert cli.main(["sweep", path, "--out", two, "--workers", "2"]) == 0  # all done: no worker starts
    text = capsys.readouterr().out
    assert text.count("done, skipped") == 2 and "worker pid" not in text


@pytest.mark.parametrize("argv, message", [
    (["--workers", "0"], "--workers must be a positive integer, got 0"),
    (["--cell", "nope"], "--cell 'nope' is not a cell of"),
    (["--cell", "inverted_pendulum-sac-seeds0-1", "--workers", "2"], "--workers does not apply"),
])
def test_bad_workers_or_cell_are_one_line_errors(tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_:
        cli.main(["sweep", write(tmp_path, SWEEP), "--out", str(out), *argv])
    assert exit_.value.code == 2 and message in capsys.readouterr().err
    assert not out.exists()


def test_lock_is_taken_by_exactly_one_of_many(tmp_path):
    path = str(tmp_path / "cell.lock")
    barrier, got = threading.Barrier(8), []

    def race():
        barrier.wait()
        got.append(locks.take_lock(path))

    threads = [threading.Thread(target=race) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sum(g is None for g in got) == 1  # one winner; the others see its record
    assert all(g["pid"] == os.getpid() for g in got if g is not None)
    assert sorted(os.listdir(tmp_path)) == ["cell.lock"]  # no private files left behind
    locks.release_lock(path)
    assert not os.path.exists(path)


def test_a_live_lock_skips_the_cell_and_a_stale_one_is_taken_over(tmp_path, capsys):
    path, out = write(tmp_path, SWEEP), str(tmp_path / "out")
    name = "inverted_pendulum-sac-seeds0-1"
    os.makedirs(out)
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        record = dict(host=socket.gethostname(), pid=holder.pid, started="2026-12-15T00:00:00")
        with open(locks.lock_path(out, name), "w") as f:
            json.dump(record, f)
        assert cli.main(["sweep", path, "--out", out, "--cell", name]) == 0
        assert f"{name}: being trained by pid {holder.pid}" in capsys.readouterr().out
        assert not os.path.exists(os.path.join(out, name))  # untouched
    finally:
        holder.kill()
        holder.wait()
    # its process is gone: the lock is stale, taken over, and the cell trains (then the lock goes)
    assert cli.main(["sweep", path, "--out", out, "--cell", name]) == 0
    assert f"{name}: starting" in capsys.readouterr().out
    assert rundir.read_summary(os.path.join(out, name))["complete"]
    assert not os.path.exists(locks.lock_path(out, name))
    assert not os.path.exists(os.path.join(out, "inverted_pendulum-sac-seeds5-6"))  # --cell: that one only


def test_summary_gives_each_cell_its_probability_of_improvement_over_mbpo(tmp_path):
    _, cells = sweep.load(write(tmp_path, """
description = "x"
envs = ["inverted_pendulum", "hopper"]
algos = ["ampo", "mbpo", "sac"]
seeds = 3
"""))
    per_cell = dict(zip([c.name for c in cells], (
        [1000.0, 900.0, 200.0], [100.0, 900.0, 150.0], [50.0, 60.0, 70.0], [1.0, 2.0, 3.0], None, None)))
    assert list(per_cell)[3:5] == ["hopper-ampo", "hopper-mbpo"]
    values = {name: dict(final_values=v) if v is not None else None for name, v in per_cell.items()}
    lines = sweep.summary.improvement_lines(cells, values)
    table = [line for line in lines if line.startswith("| inverted_pendulum")]
    # ampo vs mbpo by hand: of the 9 pairs, 1000 and 900 beat all three but 900 = 900 (a half),
    # 200 beats 100 and 150: (3 + 2.5 + 2) / 9
    p, lo, hi = stats.improvement_ci([1000.0, 900.0, 200.0], [100.0, 900.0, 150.0])
    assert p == pytest.approx(7.5 / 9)
    assert table[0] == f"| inverted_pendulum | inverted_pendulum-ampo | {p:.2f} [{lo:.2f}, {hi:.2f}] | 3 vs 3 |"
    assert table[1].startswith("| inverted_pendulum | inverted_pendulum-sac | 0.00 ")
    assert not any(line.startswith("| hopper") for line in lines)  # hopper's mbpo cell has no data


STUDY_SWEEP = """
description = "a vmapped SAC study beside a plain cell"
envs = ["inverted_pendulum"]
algos = ["sac", "mbpo"]
seeds = 2
preset = "smoke"
epochs = 4

[vmap]
"sac.tau" = [0.005, 0.02]
algos = ["sac"]
"""


def test_a_vmap_table_makes_a_cell_one_study_whose_points_are_cells(tmp_path):
    _, cells = sweep.load(write(tmp_path, STUDY_SWEEP))
    study_cell, plain = cells
    assert study_cell.name == "inverted_pendulum-sac" and study_cell.study.keys == ("sac.tau",)
    assert [p.name for p in study_cell.points] == ["inverted_pendulum-sac/sac.tau=0.005",
                                                   "inverted_pendulum-sac/sac.tau=0.02"]
    assert [p.label for p in study_cell.points] == ["sac sac.tau=0.005", "sac sac.tau=0.02"]
    assert [p.config.sac.tau for p in study_cell.points] == [0.005, 0.02]
    assert plain.study is None and not plain.points  # [vmap] algos: the mbpo cell stays plain
    assert [c.name for c in sweep.cells.result_cells(cells)] == [p.name for p in study_cell.points] + [plain.name]
    # a point's config is the config a plain cell with that --set override resolves to
    alone = sweep.load(write(tmp_path, STUDY_SWEEP.split("[vmap]")[0] + 'set = {"sac.tau" = 0.02}\n', "one.toml"))[1]
    assert study_cell.points[1].config == alone[0].config


@pytest.mark.parametrize("table, message", [
    ('[vmap]\n"loop.updates_per_step" = [1, 2]', "[vmap]: loop.updates_per_step: cannot be vmapped: G3 is the length"),
    ('[vmap]\n"sac.tau" = [0.1, 0.2]\n"sac.gamma" = [0.9, 0.99]', "need a mode: zip"),
    ('[vmap]\n"sac.tau" = [0.1, 0.2]\n"sac.gamma" = [0.9]\nmode = "zip"', "zip needs as many values for every key"),
    ('[vmap]\n"adapt.steps" = [1, 2]', "sac does not use adapt.steps"),
    ('set = {"sac.tau" = 0.1}\n[vmap]\n"sac.tau" = [0.1, 0.2]', "and --vmap both set sac.tau"),
])
def test_bad_vmap_tables_are_one_line_errors(tmp_path, capsys, table, message):
    path = write(tmp_path, 'envs = ["hopper"]\nalgos = ["sac"]\n' + table)
    with pytest.raises(SystemExit) as exit_:
        cli.main(["sweep", path, "--out", str(tmp_path / "out"), "--dry-run"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not os.path.exists(tmp_path / "out")


@pytest.mark.slow  # a study's own SAC program (80 s from an empty cache); tests/test_study.py trains studies in make test
def test_a_study_cell_trains_in_one_program_and_its_points_are_summary_rows_and_curves(tmp_path, capsys):
    path, out = write(tmp_path, STUDY_SWEEP.replace('algos = ["sac", "mbpo"]', 'algos = ["sac"]')), str(tmp_path / "out")
    assert cli.main(["sweep", path, "--out", out]) == 0
    text = capsys.readouterr().out
    assert text.count("epoch program compiled") == 1  # both points, one program
    assert rundir.is_study_dir(os.path.join(out, "inverted_pendulum-sac"))
    points = ["inverted_pendulum-sac/sac.tau=0.005", "inverted_pendulum-sac/sac.tau=0.02"]
    summary = read_rows(os.path.join(out, "summary.csv"))
    assert [(r["cell"], r["variant"], r["status"], r["epochs_done"]) for r in summary] == \
           [(p, p.split("/")[1], "done", "4") for p in points]
    for r, p in zip(summary, points):
        last = [float(x["eval_return"]) for x in read_rows(os.path.join(out, p, "metrics.csv")) if x["epoch"] == "3"]
        assert float(r["final_mean"]) == pytest.approx(np.mean(last), abs=0.01)
        assert rundir.read_config(os.path.join(out, p))["sweep"]["cell"] == p
    from ampo_jax import plot

    assert [r.label for r in plot.load_runs([out], log=lambda line: None)] == ["sac sac.tau=0.005", "sac sac.tau=0.02"]
    capsys.readouterr()
    assert cli.main(["sweep", path, "--out", out]) == 0  # done: skipped as one cell
    assert capsys.readouterr().out.count("done, skipped") == 1


def test_cpu_shares_split_the_cpus_into_disjoint_equal_runs():
    assert executors.cpu_shares({0, 1}, 2) == [{0}, {1}]
    assert executors.cpu_shares(range(7), 3) == [{0, 1}, {2, 3}, {4, 5, 6}]
    assert executors.cpu_shares({0, 1}, 1) == [] and executors.cpu_shares({0}, 2) == []  # one process, too few CPUs
    assert executors._cpu_list({0, 1, 2, 5, 7, 8}) == "0-2,5,7-8"


def test_a_pinned_worker_and_the_threads_it_starts_later_run_on_its_share():
    """What ``--workers`` does to each worker right after starting it: the worker's main thread and a
    thread it starts afterwards (as XLA's pool is) may use the share's CPUs only."""
    cpu = min(os.sched_getaffinity(0))
    child = ("import os, threading, time\n"
             "time.sleep(0.5)\n"
             "seen = []\n"
             "t = threading.Thread(target=lambda: seen.append(sorted(os.sched_getaffinity(0))))\n"
             "t.start(); t.join()\n"
             "print(sorted(os.sched_getaffinity(0)), seen[0])\n")
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    executors._pin(proc.pid, {cpu})
    out, _ = proc.communicate(timeout=60)
    assert out.split() == [f"[{cpu}]", f"[{cpu}]"]
