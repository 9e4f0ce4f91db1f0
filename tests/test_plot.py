"""`ampo plot`: run and sweep folders in, the paper's figures out; seed aggregation and time ratios."""

import csv
import json
import os
import re
import struct

import numpy as np
import pytest

from ampo_jax import cli, plot, rundir, tables

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
BASE_COLUMNS = ["seed", "epoch", "env_steps", "env_steps_total", "eval_return", "eval_return_std",
                "train_return", "train_episodes", "sac_q_loss", "sac_actor_loss", "sac_alpha_loss",
                "sac_alpha", "sac_entropy", "sac_q_mean"]
MODEL_COLUMNS = ["model_train_loss", "model_val_loss", "model_train_mse", "model_passes", "rollout_length",
                 "model_buffer_size", "rollout_terminal_frac", "compounding_error"]
ADAPT_COLUMNS = ["wasserstein", "mmd", "adapt_steps", "critic_loss", "extractor_loss"]
RETURN_SCALE = {"ampo": 300.0, "mbpo": 200.0, "sac": 100.0}
ADAPT_STOP_EPOCH = 1
ALL_FIGURES = ["learning_curves.png", "model_losses.png", "compounding_error.png", "wasserstein.png",
               "time_ratio.png"]
TABLES = ["mechanism.csv", "mechanism.md"]


def value(algo, column, seed, epoch):
    """The synthetic metric of a seed in an epoch; None is an empty cell."""
    if column == "eval_return":
        return RETURN_SCALE[algo] * (epoch + 1) + 7.0 * seed
    if column == "model_train_loss":
        return -1.0 - 0.1 * epoch - 0.01 * seed  # an NLL: negative
    if column == "model_val_loss":
        return 1.0 / (epoch + 1) + 0.01 * seed
    if column == "model_train_mse":
        return 0.5 / (epoch + 1) + 0.01 * seed
    if column == "compounding_error":
        return None if (seed, epoch) == (0, 2) else 0.5 / (epoch + 1) + 0.1 * seed
    if column == "wasserstein":
        if algo == "mbpo":
            return 3.0 + 0.1 * seed  # a monitoring critic: every epoch
        return 2.0 / (epoch + 1) + 0.1 * seed if epoch <= ADAPT_STOP_EPOCH else None
    return 0.5


def write_run(path, env, algo, seeds=(0, 1, 2), epochs=5, label=None, epoch_times=None, adapt=None):
    """A run folder with config.json, metrics.csv and (given epoch times) times.csv; env_steps are
    100 per epoch. ``adapt``: write the adaptation columns (default: for ampo)."""
    os.makedirs(path)
    saved = {"config": {"env": env, "algo": algo, "preset": "smoke", "seeds": len(seeds), "seed": seeds[0],
                        "epochs": epochs, "loop": {}, "sac": {}, "model": {}, "mbpo": {}, "adapt": {}}}
    if label is not None:
        saved["sweep"] = {"name": "demo", "cell": os.path.basename(path), "label": label, "variant": label}
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump(saved, f)
    adapt = algo.startswith("ampo") if adapt is None else adapt
    columns = BASE_COLUMNS + (MODEL_COLUMNS if algo != "sac" else []) + (ADAPT_COLUMNS if adapt else [])
    scale_algo = algo if algo in RETURN_SCALE else "ampo"
    with open(os.path.join(path, "metrics.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for e in range(epochs):
            for s in seeds:
                known = {"seed": s, "epoch": e, "env_steps": 100 * (e + 1), "env_steps_total": 100 * (e + 3)}
                cells = [known.get(c, value(scale_algo, c, s, e)) for c in columns]
                w.writerow(["" if v is None else v for v in cells])
    if epoch_times is not None:
        with open(os.path.join(path, "times.csv"), "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["epoch", "env_steps", "epoch_time_s", "wall_time_s"])
            for e, t in enumerate(epoch_times):
                w.writerow([e, 100 * (e + 1), t, sum(epoch_times[:e + 1])])
    return str(path)


def write_sweep(root):
    """A sweep folder: ampo, mbpo (with a monitoring critic) and sac cells on hopper and walker2d, an
    ampo variant labelled by the sweep, a cell not started and a stray folder."""
    root.mkdir()
    (root / "plan.json").write_text("{}")
    (root / "summary.csv").write_text("cell,label\n")
    for env in ("walker2d", "hopper"):
        write_run(root / f"{env}-ampo", env, "ampo", epoch_times=[99, 25, 25], label="ampo")
        write_run(root / f"{env}-mbpo", env, "mbpo", epoch_times=[99, 10, 10], adapt=True, label="mbpo")
        write_run(root / f"{env}-sac", env, "sac", epoch_times=[99, 5, 5], label="sac")
    write_run(root / "hopper-ampo-mmd", "hopper", "ampo-mmd", epochs=3, epoch_times=[9, 30], label="ampo h=5")
    os.makedirs(root / "hopper-ampo-sw")
    (root / "hopper-ampo-sw" / "config.json").write_text(json.dumps({"config": {"env": "hopper", "algo": "ampo-sw"}}))
    os.makedirs(root / "notes")
    return str(root)


def png_size(path):
    """(width, height) in pixels of a PNG file, after checking its signature and end chunk."""
    data = open(path, "rb").read()
    assert data[:8] == PNG_SIGNATURE and data[-8:-4] == b"IEND"
    assert len(data) > 10_000
    return struct.unpack(">II", data[16:24])


def test_single_sac_run_writes_only_the_learning_curves(tmp_path):
    run_dir = write_run(tmp_path / "sac", "hopper", "sac", epoch_times=[3, 2, 2])
    lines = []
    written = plot.plot([run_dir], str(tmp_path / "figs"), log=lines.append)
    assert written == [str(tmp_path / "figs" / "learning_curves.png")]
    assert sorted(os.listdir(tmp_path / "figs")) == ["learning_curves.png"]  # no temp file left
    assert png_size(written[0]) == (round(plot.PANEL_SIZE[0] * plot.DPI), round(plot.PANEL_SIZE[1] * plot.DPI))
    assert lines == [f"wrote {written[0]}"]


def test_mbpo_run_without_critic_writes_model_figures_but_no_wasserstein(tmp_path):
    run_dir = write_run(tmp_path / "mbpo", "hopper", "mbpo", epoch_times=[3, 2, 2])
    written = plot.plot([run_dir], str(tmp_path / "figs"), log=lambda _: None)
    assert [os.path.basename(p) for p in written] == ["learning_curves.png", "model_losses.png",
                                                      "compounding_error.png"] + TABLES
    width, height = png_size(written[1])
    assert height == round(3 * plot.PANEL_SIZE[1] * plot.DPI)  # training MSE, holdout MSE and NLL blocks


def test_sweep_folder_writes_all_five_figures_and_skips_unstarted_cells(tmp_path):
    sweep = write_sweep(tmp_path / "sweep")
    lines = []
    written = plot.plot([sweep], str(tmp_path / "figs"), log=lines.append)
    assert written == [str(tmp_path / "figs" / name) for name in ALL_FIGURES + TABLES]
    for path in written[:len(ALL_FIGURES)]:
        width, _ = png_size(path)
        assert width == round(2 * plot.PANEL_SIZE[0] * plot.DPI)  # two env panels side by side
    assert f"skipped {os.path.join(sweep, 'hopper-ampo-sw')}: no metrics.csv yet" in lines
    assert f"skipped {os.path.join(sweep, 'notes')}: no config.json" in lines
    assert sum(line.startswith("wrote ") for line in lines) == 7


def test_runs_group_by_env_in_paper_order_and_by_sweep_label():
    def run(env, algo, label):
        return plot.Run(path=env + label, env=env, algo=algo, label=label, metrics={}, times=None)

    runs = [run("foo", "sac", "sac"), run("walker2d", "ampo", "ampo"), run("hopper", "ampo-mmd", "zeta"),
            run("hopper", "ampo", "ampo"), run("hopper", "ampo", "ampo")]
    groups = plot.group_runs(runs)
    assert list(groups) == ["hopper", "walker2d", "foo"]
    assert list(groups["hopper"]) == ["ampo", "zeta"] and len(groups["hopper"]["ampo"]) == 2
    colors = plot.label_colors(["zeta", "sac", "ampo", "mbpo", "alpha"])
    assert colors == {"ampo": "tab:red", "mbpo": "tab:blue", "sac": "tab:green", "alpha": "tab:orange",
                      "zeta": "tab:purple"}


def test_sweep_label_names_the_curve_else_the_algorithm(tmp_path):
    labelled = plot.load_run(write_run(tmp_path / "a", "hopper", "ampo-mmd", label="ampo h=5"))
    plain = plot.load_run(write_run(tmp_path / "b", "hopper", "ampo-mmd"))
    assert (labelled.label, plain.label) == ("ampo h=5", "ampo-mmd")


def test_curve_is_mean_and_std_over_pooled_seeds_at_each_env_step(tmp_path):
    done = plot.load_run(write_run(tmp_path / "a", "hopper", "ampo", seeds=(0, 1), epochs=5))
    running = plot.load_run(write_run(tmp_path / "b", "hopper", "ampo", seeds=(2,), epochs=3))
    x, mean, std = plot.curve([done, running], "eval_return")
    by_epoch = [[value("ampo", "eval_return", s, e) for s in (0, 1, 2) if s < 2 or e < 3] for e in range(5)]
    np.testing.assert_array_equal(x, [100, 200, 300, 400, 500])
    np.testing.assert_allclose(mean, [np.mean(v) for v in by_epoch])
    np.testing.assert_allclose(std, [np.std(v) for v in by_epoch])
    assert mean[0] == pytest.approx(300 + 7) and std[0] == pytest.approx(7 * np.sqrt(2 / 3))
    assert plot.final_value([done, running]) == pytest.approx(np.mean([1500, 1507, 900 + 14]))


def test_empty_cells_are_nan_and_left_out_of_the_curve(tmp_path):
    run_dir = write_run(tmp_path / "a", "hopper", "ampo")
    metrics = rundir.read_metrics(run_dir)
    assert np.isnan(metrics["wasserstein"][metrics["epoch"] > ADAPT_STOP_EPOCH]).all()
    assert np.isfinite(metrics["wasserstein"][metrics["epoch"] <= ADAPT_STOP_EPOCH]).all()
    x, mean, _ = plot.curve([plot.load_run(run_dir)], "wasserstein")
    np.testing.assert_array_equal(x, [100, 200])  # nothing after the stop epoch, not zeros
    np.testing.assert_allclose(mean, [2.1, 1.1])
    x, mean, std = plot.curve([plot.load_run(run_dir)], "compounding_error")
    np.testing.assert_allclose(mean[2], np.mean([0.5 / 3 + 0.1, 0.5 / 3 + 0.2]))  # seed 0 empty there
    np.testing.assert_allclose(std[2], 0.05)
    assert plot.curve([plot.load_run(run_dir)], "no_such_column")[0].size == 0


def test_time_ratio_is_mean_epoch_time_over_mbpo_without_epoch_0(tmp_path):
    runs = [plot.load_run(write_run(tmp_path / name, env, algo, epoch_times=times))
            for name, env, algo, times in [
                ("h-mbpo", "hopper", "mbpo", [99, 10, 10]), ("h-ampo", "hopper", "ampo", [99, 25, 25]),
                ("h-sac", "hopper", "sac", [99, 5, 5]), ("w-mbpo", "walker2d", "mbpo", [99, 10, 10]),
                ("w-ampo", "walker2d", "ampo", None), ("a-mbpo", "ant", "mbpo", [99, 10, 10]),
                ("a-ampo", "ant", "ampo", [7])]]
    ratios = plot.time_ratios(runs)
    # walker2d: its ampo run has no times.csv; ant: a one-epoch run keeps its epoch 0
    assert ratios == {"hopper": {"ampo": 2.5, "mbpo": 1.0, "sac": 0.5}, "ant": {"ampo": 0.7, "mbpo": 1.0}}


def test_bad_path_raises_plot_error_naming_it(tmp_path):
    missing = str(tmp_path / "missing")
    with pytest.raises(plot.PlotError, match="missing: no such folder"):
        plot.plot([missing], str(tmp_path / "figs"))
    stray = tmp_path / "stray"
    (stray / "sub").mkdir(parents=True)
    (stray / "notes.txt").write_text("x")
    with pytest.raises(plot.PlotError, match=re.escape(f"{stray}: no config.json")):
        plot.plot([str(stray)], str(tmp_path / "figs"))
    assert not os.path.exists(tmp_path / "figs")


def test_empty_sweep_folder_raises_plot_error(tmp_path):
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "plan.json").write_text("{}")
    with pytest.raises(plot.PlotError, match=re.escape(f"{sweep}: an empty sweep folder")):
        plot.plot([str(sweep)], str(tmp_path / "figs"))
    os.makedirs(sweep / "cell")
    (sweep / "cell" / "config.json").write_text(json.dumps({"config": {"env": "hopper", "algo": "sac"}}))
    with pytest.raises(plot.PlotError, match="nothing to plot"):
        plot.plot([str(sweep)], str(tmp_path / "figs"), log=lambda _: None)


def test_bootstrap_band_is_the_iqm_and_its_percentile_interval_by_brute_force(tmp_path):
    """--ci bootstrap: at each step the line is the IQM over the pooled seeds (5 seeds: the mean of
    the middle 3) and the band the 2.5-97.5% percentiles of the IQM over resampled seeds, here against
    200,000 explicit NumPy resamples (the IQM of 5 values 7 apart takes values 7/3 apart, so the
    two percentile estimates may land on neighbouring values)."""
    run = plot.load_run(write_run(tmp_path / "a", "hopper", "ampo", seeds=(0, 1, 2, 3, 4), epochs=3))
    x, centre, low, high = plot.band([run], "eval_return", "bootstrap")
    rng = np.random.default_rng(1)
    for e in range(3):
        v = np.array([value("ampo", "eval_return", s, e) for s in range(5)])
        assert centre[e] == pytest.approx(np.mean(np.sort(v)[1:4]))
        resampled = np.sort(v[rng.integers(0, 5, size=(200_000, 5))], axis=1)[:, 1:4].mean(axis=1)
        lo, hi = np.quantile(resampled, [0.025, 0.975])
        assert abs(low[e] - lo) <= 7 / 3 + 1e-9 and abs(high[e] - hi) <= 7 / 3 + 1e-9, (e, low[e], lo, high[e], hi)
        assert low[e] < centre[e] < high[e]
    x_std, mean, lo_std, hi_std = plot.band([run], "eval_return", "std")
    np.testing.assert_allclose(hi_std - mean, mean - lo_std)  # the default: mean +- std


def test_plot_cli_ci_bootstrap_writes_the_figures_and_a_bad_band_is_refused(tmp_path, capsys):
    run_dir = write_run(tmp_path / "mbpo", "hopper", "mbpo")
    assert cli.main(["plot", run_dir, "--out", str(tmp_path / "figs"), "--ci", "bootstrap"]) == 0
    assert sorted(os.listdir(tmp_path / "figs")) == ["compounding_error.png", "learning_curves.png",
                                                     "mechanism.csv", "mechanism.md", "model_losses.png"]
    with pytest.raises(SystemExit) as err:
        cli.main(["plot", run_dir, "--out", str(tmp_path / "other"), "--ci", "sem"])
    assert err.value.code == 2 and "invalid choice: 'sem'" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "other")
    with pytest.raises(plot.PlotError, match="--ci sem: not a band; valid: std, bootstrap"):
        plot.plot([run_dir], str(tmp_path / "other"), ci="sem")


def test_mechanism_table_has_each_labels_iqm_interval_and_probability_of_beating_mbpo(tmp_path):
    """mechanism.csv: per env, metric, step and model-based label the IQM over the pooled seeds, its
    bootstrap interval and P(a run of the label is better than one of mbpo), lower being better for
    the errors, higher for the return, no P for mbpo itself or for the pass count; SAC has no row."""
    sweep = write_sweep(tmp_path / "sweep")
    plot.plot([sweep], str(tmp_path / "figs"), log=lambda _: None)
    with open(tmp_path / "figs" / "mechanism.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["label"] for r in rows} == {"ampo", "mbpo", "ampo h=5"} and {r["env"] for r in rows} == {"hopper", "walker2d"}
    at = {(r["env"], r["metric"], int(r["env_steps"]), r["label"]): r for r in rows}
    # ampo's and mbpo's synthetic MSEs are equal (same formula): P = 1/2; returns differ by scale
    for e in range(5):
        train = at["hopper", "model_train_mse", 100 * (e + 1), "ampo"]
        v = [value("ampo", "model_train_mse", s, e) for s in (0, 1, 2)]
        assert int(train["seeds"]) == 3 and float(train["iqm"]) == pytest.approx(np.mean(v))  # 3 seeds: no trim
        assert min(v) <= float(train["ci_low"]) <= float(train["iqm"]) <= float(train["ci_high"]) <= max(v)
        assert float(train["p_better"]) == pytest.approx(0.5)
        ret = at["hopper", "eval_return", 100 * (e + 1), "ampo"]
        ampo_r = [value("ampo", "eval_return", s, e) for s in (0, 1, 2)]
        mbpo_r = [value("mbpo", "eval_return", s, e) for s in (0, 1, 2)]
        want = np.mean([[a > m for m in mbpo_r] for a in ampo_r])
        assert float(ret["p_better"]) == pytest.approx(want) and want == 1.0
        assert at["hopper", "eval_return", 100 * (e + 1), "mbpo"]["p_better"] == ""
        assert at["hopper", "model_passes", 100 * (e + 1), "ampo"]["p_better"] == ""
    # W1: ampo's falls below mbpo's constant 3.0 + 0.1 seed; only the epochs it adapted have a row
    w1 = [r for r in rows if r["env"] == "hopper" and r["metric"] == "wasserstein" and r["label"] == "ampo"]
    assert [int(r["env_steps"]) for r in w1] == [100, 200] and all(float(r["p_better"]) == 1.0 for r in w1)
    md = (tmp_path / "figs" / "mechanism.md").read_text()
    assert "## hopper" in md and "| P(ampo better than mbpo) | 0.50 [" in md
    assert f"| ampo | {float(at['hopper', 'model_train_mse', 100, 'ampo']['iqm']):.3g} [" in md


def test_table_of_p_better_matches_brute_force_over_pairs_with_ties():
    """tables.mechanism_rows' P(better) for a lower-is-better metric: the share of (label, mbpo) run
    pairs where the label's value is below mbpo's, ties counting one half."""
    a, b = [1.0, 2.0, 3.0, 3.0], [2.0, 3.0, 4.0]
    values = {"hopper": {"ampo": {"compounding_error": {1000.0: np.array(a)}},
                         "mbpo": {"compounding_error": {1000.0: np.array(b)}}}}
    rows = {r["label"]: r for r in tables.mechanism_rows(values)}
    want = np.mean([[1.0 if x < y else 0.5 if x == y else 0.0 for y in b] for x in a])
    assert rows["ampo"]["p_better"] == pytest.approx(want) and rows["mbpo"]["p_better"] is None
    assert rows["ampo"]["p_low"] <= want <= rows["ampo"]["p_high"]
    assert rows["ampo"]["iqm"] == pytest.approx(2.5)  # 4 values: the middle two
