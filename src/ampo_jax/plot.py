"""Figures of finished or running runs (``ampo plot DIR...``), after the AMPO paper's (Shen et al. 2020).

Input: run folders (``config.json``, ``metrics.csv``, optionally ``times.csv``) and sweep folders
(run folders as direct subfolders), in any mix. Runs are grouped by env (one panel each, paper order)
and, within an env, by label (``config["sweep"]["label"]``, else the algorithm): one line per label,
the seeds of all runs sharing env and label pooled. The figures, each written only if it has data:

  learning_curves.png    eval return vs real env steps, SAC's final value also as a dashed line
  model_losses.png       the model's training and holdout MSE and its train loss (NLL) vs env steps
  compounding_error.png  h-step compounding error of the model vs env steps
  wasserstein.png        W1 estimate between real and simulated features vs env steps
  time_ratio.png         mean epoch time of each label over MBPO's, per env
  mechanism.csv, .md     the model metrics per env step: IQM, 95% intervals, P(better than MBPO)
                         (``tables``; model-based runs)

Each line is the mean over the pooled seeds with a band of +- one std (``ci="std"``, the default), or,
with ``ci="bootstrap"`` (``ampo plot --ci bootstrap``), the interquartile mean with its 95% percentile
bootstrap interval over the seeds at each step (``stats.bootstrap_ci``: seeded, so a figure is
reproducible), the interval estimate that few seeds call for (Agarwal et al. 2021).
"""

from __future__ import annotations

import dataclasses
import itertools
import os
from typing import Callable, Iterable, Optional

import matplotlib

matplotlib.use("Agg")  # files only, never a window: runs on headless machines
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import FuncFormatter, MaxNLocator  # noqa: E402

from ampo_jax import algorithms, rundir, stats, tables  # noqa: E402

ENV_ORDER = ("inverted_pendulum", "swimmer", "hopper", "walker2d", "ant", "halfcheetah", "humanoid")
MAIN_COLORS = {"ampo": "tab:red", "mbpo": "tab:blue", "sac": "tab:green"}
OTHER_COLORS = ("tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:gray", "tab:olive", "tab:cyan")
MAX_COLUMNS = 3
PANEL_SIZE = (4.2, 3.2)  # inches per panel
DPI = 120
STEPS_LABEL = "real environment steps"
BANDS = ("std", "bootstrap")  # ampo plot --ci: mean +- std, or IQM with its 95% bootstrap interval


class PlotError(ValueError):
    """The paths given cannot be plotted; one line for the user."""


@dataclasses.dataclass(frozen=True)
class Run:
    """One run folder, read: its env, algorithm and curve label, its metrics (column -> [rows], one
    row per seed per epoch) and its epoch times (column -> [epochs]; None without ``times.csv``)."""

    path: str
    env: str
    algo: str
    label: str
    metrics: dict
    times: Optional[dict]
    monitor: bool = False  # an mbpo run that trained its monitoring critic (it costs epoch time)
    points: int = 1  # a vmapped study's point: the study's values, which share its epoch times

    @property
    def model_based(self) -> bool:
        return algorithms.get(self.algo).model_based


def load_run(run_dir: str) -> Run:
    """Read a run folder; its label is the sweep's label for its cell, else its algorithm (and a
    vmapped study's point's label, ``sac.lr=1e-4``)."""
    path = os.path.join(run_dir, rundir.CONFIG)
    try:
        saved = rundir.read_json(path)
        cfg = saved["config"]
        env, algo = cfg["env"], cfg["algo"]
    except (ValueError, KeyError, TypeError) as e:
        raise PlotError(f"{path}: expected JSON with config.env and config.algo ({e!r})") from None
    point = saved.get("study") or {}
    label = (saved.get("sweep") or {}).get("label") or f"{algo} {point.get('label', '')}".strip()
    monitor = algo == "mbpo" and bool((cfg.get("adapt") or {}).get("monitor", False))
    try:
        metrics, times = rundir.read_metrics(run_dir), rundir.read_times(run_dir)
    except rundir.RunDirError as e:
        raise PlotError(str(e)) from None
    return Run(run_dir, env, algo, label, metrics, times, monitor, int(point.get("points", 1)))


def run_dirs(path: str, log: Callable[[str], None] = print) -> list[str]:
    """The run folders a path names: itself if it is a run folder, a vmapped study's points if it is
    a study's folder, else its subfolders that are either (a sweep folder; the other subfolders are
    skipped with a log line)."""
    if not os.path.isdir(path):
        raise PlotError(f"{path}: no such folder (expected a run folder or a sweep folder of run folders)")
    if rundir.is_run_dir(path):
        return [path]
    if rundir.is_study_dir(path):
        return _study_points(path)
    subdirs = sorted(os.path.join(path, d) for d in os.listdir(path) if os.path.isdir(os.path.join(path, d)))
    found = [p for d in subdirs for p in ([d] if rundir.is_run_dir(d) else
                                          _study_points(d) if rundir.is_study_dir(d) else [])]
    if not found:
        what = "an empty sweep folder" if os.path.isfile(os.path.join(path, rundir.PLAN)) else "no config.json"
        raise PlotError(f"{path}: {what}; expected a run folder (config.json, metrics.csv) or a sweep folder "
                        "of run folders")
    for d in subdirs:
        if not (rundir.is_run_dir(d) or rundir.is_study_dir(d)):
            log(f"skipped {d}: no config.json")
    return found


def _study_points(path: str) -> list[str]:
    try:
        return [d for d in rundir.study_points(path) if rundir.is_run_dir(d)]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise PlotError(f"{os.path.join(path, rundir.STUDY)}: not a study this version can read ({e!r})") from None


def load_runs(paths: Iterable[str], log: Callable[[str], None] = print) -> list[Run]:
    """Every run under the paths that has written at least one epoch; the others (a sweep cell not
    started yet) are skipped with a log line."""
    runs = []
    for d in (d for p in paths for d in run_dirs(p, log)):
        if not rundir.has_metrics(d):
            log(f"skipped {d}: no metrics.csv yet")
            continue
        run = load_run(d)
        if not run.metrics.get("env_steps", np.empty(0)).size:
            log(f"skipped {d}: no epochs in metrics.csv yet")
            continue
        runs.append(run)
    return runs


def env_key(env: str) -> tuple:
    """The paper's env order (humanoid, which AMPO's paper does not run, from MBPO's), others after."""
    return (ENV_ORDER.index(env) if env in ENV_ORDER else len(ENV_ORDER), env)


def label_key(label: str) -> tuple:
    """The paper's three algorithms first (AMPO, MBPO, SAC), the others by name."""
    main = tuple(MAIN_COLORS)
    return (main.index(label) if label in main else len(main), label)


def label_colors(labels: Iterable[str]) -> dict[str, str]:
    """One colour per label, the same in every panel and figure: ampo red, mbpo blue, sac green, the
    others from the rest of tab10 in ``label_key`` order."""
    others = itertools.cycle(OTHER_COLORS)
    return {l: MAIN_COLORS.get(l) or next(others) for l in sorted(set(labels), key=label_key)}


def group_runs(runs: Iterable[Run]) -> dict[str, dict[str, list[Run]]]:
    """env -> label -> runs, envs in paper order and labels in ``label_key`` order."""
    groups: dict[str, dict[str, list[Run]]] = {}
    for run in runs:
        groups.setdefault(run.env, {}).setdefault(run.label, []).append(run)
    return {env: {l: groups[env][l] for l in sorted(groups[env], key=label_key)}
            for env in sorted(groups, key=env_key)}


def pooled(runs: Iterable[Run], column: str) -> tuple[np.ndarray, list[np.ndarray]]:
    """(x, values at each x) of a metric over the pooled seeds of runs: the env_steps values, and at
    each the finite values of every seed of every run there. Seeds missing at a step (a run still in
    progress, an empty cell) are left out, never counted as zero, so late steps of a pooled curve may
    rest on fewer seeds; steps with no finite value are dropped."""
    pairs = [(r.metrics["env_steps"], r.metrics[column]) for r in runs if column in r.metrics]
    if not pairs:
        return np.empty(0), []
    steps, values = (np.concatenate(a) for a in zip(*pairs))
    ok = np.isfinite(steps) & np.isfinite(values)
    steps, values = steps[ok], values[ok]
    x = np.unique(steps)
    return x, [values[steps == s] for s in x]


def curve(runs: Iterable[Run], column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, mean, std) of a metric over the pooled seeds of runs (``pooled``), the std the population
    one (ddof=0)."""
    x, at = pooled(runs, column)
    return x, np.array([v.mean() for v in at]), np.array([v.std() for v in at])


def band(runs: Iterable[Run], column: str, ci: str = "std") -> tuple[np.ndarray, ...]:
    """(x, centre, low, high) of a metric's line and shaded band: mean +- std (``ci="std"``), or the
    IQM and its 95% bootstrap interval over the pooled seeds at each step (``"bootstrap"``)."""
    if ci == "std":
        x, mean, std = curve(runs, column)
        return x, mean, mean - std, mean + std
    x, at = pooled(runs, column)
    intervals = np.array([stats.bootstrap_ci(v) for v in at]).reshape(-1, 2)
    return x, np.array([float(stats.iqm(v)) for v in at]), intervals[:, 0], intervals[:, 1]


def table_values(groups, columns: list[str]) -> dict:
    """env -> label -> column -> {env steps: the finite values of the label's pooled seeds there}
    (``pooled``), the labels of model-based runs only: what ``tables`` makes its tables of."""
    return {env: {label: {c: dict(zip(*pooled(rs, c))) for c in columns}
                  for label, rs in labels.items() if all(r.model_based for r in rs)}
            for env, labels in groups.items()}


def final_value(runs: Iterable[Run], column: str = "eval_return") -> float:
    """Mean over the pooled seeds of each seed's value at its last epoch with a finite one."""
    last = []
    for r in runs:
        seed, epoch, value = r.metrics["seed"], r.metrics["epoch"], r.metrics[column]
        for s in np.unique(seed):
            rows = (seed == s) & np.isfinite(value)
            if rows.any():
                last.append(value[rows][np.argmax(epoch[rows])])
    return float(np.mean(last)) if last else float("nan")


def mean_epoch_time(runs: Iterable[Run]) -> float:
    """Mean epoch_time_s over the pooled epochs of runs, each run's epoch 0 left out (it can include
    warm-up) when that run has more than one epoch; a vmapped study's point gets an equal share of
    its program's time."""
    times = []
    for r in runs:
        t, epoch = r.times["epoch_time_s"] / r.points, r.times["epoch"]
        times.append(t[epoch != 0] if len(t) > 1 else t)
    times = np.concatenate(times)
    times = times[np.isfinite(times)]
    return float(times.mean()) if times.size else float("nan")


def time_ratios(runs: Iterable[Run]) -> dict[str, dict[str, float]]:
    """env -> label -> mean epoch time of the label / that of the env's mbpo runs (all labels of algo
    mbpo pooled), for each env where an mbpo run and another model-based run have ``times.csv``;
    every label of the env that has times gets a ratio (the paper reports AMPO's time as a multiple
    of MBPO's). Times are of whole runs (all seeds vmapped together)."""
    ratios = {}
    for env, labels in group_runs(r for r in runs if r.times is not None).items():
        timed = [r for rs in labels.values() for r in rs]
        mbpo = [r for r in timed if r.algo == "mbpo"]
        if not mbpo or not any(r.model_based and r.algo != "mbpo" for r in timed):
            continue
        by_label = {label: mean_epoch_time(rs) / mean_epoch_time(mbpo) for label, rs in labels.items()}
        ratios[env] = {label: r for label, r in by_label.items() if np.isfinite(r)}  # no time: no bar
    return ratios


def panel_grid(n_panels: int, n_blocks: int = 1):
    """A figure of ``n_blocks`` stacked grids of ``n_panels`` panels each (at most ``MAX_COLUMNS``
    columns) and the axes of each block, [block][panel]; a grid's unused axes are hidden."""
    cols = min(MAX_COLUMNS, n_panels)
    rows = -(-n_panels // cols)
    fig, axes = plt.subplots(rows * n_blocks, cols, squeeze=False, layout="constrained",
                             figsize=(PANEL_SIZE[0] * cols, PANEL_SIZE[1] * rows * n_blocks))
    blocks = [list(axes[b * rows:(b + 1) * rows].flat) for b in range(n_blocks)]
    for ax in (ax for block in blocks for ax in block[n_panels:]):
        ax.set_visible(False)
    return fig, [block[:n_panels] for block in blocks]


def thousands(x: float, _pos=None) -> str:
    """Axis ticks of env steps in thousands: 100000 -> 100k."""
    return f"{x / 1000:g}k" if x else "0"


def draw_curve(ax, x, centre, low, high, color: str, label: str) -> None:
    """A line with a shaded band from ``low`` to ``high``."""
    ax.plot(x, centre, color=color, label=label, lw=1.6)
    ax.fill_between(x, low, high, color=color, alpha=0.2, lw=0)


def final_name(label: str) -> str:
    """The legend text of a label's final-value line."""
    return "SAC (final)" if label == "sac" else f"{label} (final)"


def shared_legend(fig, axes, colors) -> None:
    """One legend above the panels: each label once, in ``colors``' order, its final line after it."""
    order = [text for label in colors for text in (label, final_name(label))]
    handles = {}
    for ax in axes:
        for h, text in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(text, h)
    texts = sorted(handles, key=order.index)
    # as many columns as fit the figure's width (about 11 characters of legend text per inch)
    fit = int(fig.get_figwidth() * 11 // (max(map(len, texts), default=1) + 4))
    fig.legend([handles[t] for t in texts], texts, loc="outside upper center",
               ncols=max(1, min(len(texts), 6, fit)), frameon=False)


def line_figure(groups, colors, rows: list[tuple[str, str]], sac_final: bool = False, ci: str = "std"):
    """A figure of one block of env panels per (column, y label) of ``rows``, each label's curve of
    that column vs env steps with its ``band``; envs with no finite value in any of the columns get
    no panel. Log y in a panel whose plotted lines are all positive, except ``eval_return``.
    ``sac_final``: each label of SAC runs also gets a dashed line at its final value. None where
    nothing has data."""
    curves = {env: {col: {l: band(rs, col, ci) for l, rs in labels.items()} for col, _ in rows}
              for env, labels in groups.items()}
    envs = [e for e in curves if any(c[0].size for cs in curves[e].values() for c in cs.values())]
    if not envs:
        return None
    fig, blocks = panel_grid(len(envs), len(rows))
    for (col, ylabel), axes in zip(rows, blocks):
        for i, (env, ax) in enumerate(zip(envs, axes)):
            drawn = {l: c for l, c in curves[env][col].items() if c[0].size}
            for label, (x, centre, low, high) in drawn.items():
                draw_curve(ax, x, centre, low, high, colors[label], label)
                if sac_final and all(r.algo == "sac" for r in groups[env][label]):
                    ax.axhline(final_value(groups[env][label], col), color=colors[label], ls="--", lw=1.2,
                               label=final_name(label))
            means = np.concatenate([c[1] for c in drawn.values()]) if drawn else np.empty(0)
            if col != "eval_return" and means.size and (means > 0).all():
                ax.set_yscale("log")
            ax.set_title(env)
            ax.xaxis.set_major_locator(MaxNLocator(5))
            ax.xaxis.set_major_formatter(FuncFormatter(thousands))
            ax.grid(alpha=0.3)
            if i % MAX_COLUMNS == 0:  # first column
                ax.set_ylabel(ylabel)
    fig.supxlabel(STEPS_LABEL)
    shared_legend(fig, [ax for axes in blocks for ax in axes], colors)
    return fig


def learning_curves_figure(groups, colors, ci: str = "std"):
    """The paper's learning curves: eval return vs real env steps, SAC's final value dashed."""
    return line_figure(groups, colors, [("eval_return", "average return")], sac_final=True, ci=ci)


def model_losses_figure(groups, colors, ci: str = "std"):
    """The paper's Fig. 3a: the elites' one-step MSE on the training set and on the holdout vs env
    steps, then their training loss (the Gaussian NLL, which can be negative), one block each."""
    return line_figure(groups, colors, [("model_train_mse", "model training MSE"),
                                        ("model_val_loss", "model holdout MSE"),
                                        ("model_train_loss", "model train loss (NLL)")], ci=ci)


def compounding_error_figure(groups, colors, ci: str = "std"):
    """The model's h-step compounding error on recent real trajectories vs env steps."""
    return line_figure(groups, colors, [("compounding_error", "compounding error")], ci=ci)


def wasserstein_figure(groups, colors, ci: str = "std"):
    """The paper's W1 figure: the critic's W1 estimate between real and simulated features vs env
    steps (AMPO's falls while it adapts; MBPO's comes from a monitoring critic)."""
    return line_figure(groups, colors, [("wasserstein", "W1 estimate (real vs simulated)")], ci=ci)


def time_ratio_figure(groups, colors, ci: str = "std"):
    """Bars per env of each label's mean epoch time over MBPO's, the ratio written on each bar (no
    band: ``ci`` is unused)."""
    ratios = time_ratios(r for labels in groups.values() for rs in labels.values() for r in rs)
    if not ratios:
        return None
    fig, (axes,) = panel_grid(len(ratios))
    for i, ((env, by_label), ax) in enumerate(zip(ratios.items(), axes)):
        labels = list(by_label)
        bars = ax.bar(labels, [by_label[l] for l in labels], color=[colors[l] for l in labels])
        ax.bar_label(bars, labels=[f"{by_label[l]:.2f}x" for l in labels], padding=2)
        ax.axhline(1.0, color="black", lw=0.8, ls=":")
        ax.set_ylim(0, 1.15 * max(by_label.values()))
        monitored = any(r.monitor for rs in groups[env].values() for r in rs)
        ax.set_title(f"{env}\n(MBPO with its W1 monitor on)" if monitored else env,
                     fontsize=None if not monitored else 10)
        ax.tick_params(axis="x", labelrotation=30 if len(labels) > 3 else 0)
        if i % MAX_COLUMNS == 0:
            ax.set_ylabel("epoch time / MBPO's")
    return fig


FIGURES = (
    ("learning_curves.png", learning_curves_figure),
    ("model_losses.png", model_losses_figure),
    ("compounding_error.png", compounding_error_figure),
    ("wasserstein.png", wasserstein_figure),
    ("time_ratio.png", time_ratio_figure),
)


def save(fig, path: str) -> str:
    """Write a figure as PNG to ``<path>.tmp``, then rename it over ``path``: never a half file."""
    try:
        with rundir.atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=DPI)
    finally:
        plt.close(fig)
    return path


def plot(paths: list[str], out_dir: str, log: Callable[[str], None] = print, ci: str = "std") -> list[str]:
    """Write the figures of the runs under ``paths`` (run folders and sweep folders) into ``out_dir``
    (created if missing), the lines' bands by ``ci`` (``BANDS``); returns the PNG paths written, one
    log line each."""
    if ci not in BANDS:
        raise PlotError(f"--ci {ci}: not a band; valid: {', '.join(BANDS)}")
    runs = load_runs(paths, log)
    if not runs:
        raise PlotError(f"{', '.join(paths)}: no run with any epoch in metrics.csv; nothing to plot")
    groups = group_runs(runs)
    colors = label_colors(r.label for r in runs)
    figures = [(name, fig) for name, make in FIGURES if (fig := make(groups, colors, ci)) is not None]
    if not figures:
        raise PlotError(f"{', '.join(paths)}: no finite eval_return in any run; nothing to plot")
    os.makedirs(out_dir, exist_ok=True)
    written = []
    for name, fig in figures:
        written.append(save(fig, os.path.join(out_dir, name)))
        log(f"wrote {written[-1]}")
    for path in tables.write(table_values(groups, [c for c, _, _ in tables.MECHANISM]), out_dir) or []:
        written.append(path)
        log(f"wrote {path}")
    return written
