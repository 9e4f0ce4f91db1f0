"""Sweeps: every cell (env x algo x variant) of a study, from one TOML file and one command.

A sweep file (``experiments/*.toml``)::

    description = "what the study shows"
    envs = ["hopper", "walker2d"]
    algos = ["ampo", "mbpo"]
    seeds = 5                   # trained side by side in one vmapped program per cell
    seed = 0                    # optional: the first seed
    preset = "paper"            # optional: paper (default), mbpo or smoke
    epochs = 100                # optional: the preset's otherwise
    set = {"adapt.monitor" = true}            # optional: --set overrides for every cell
    env_set.hopper = {"loop.updates_per_step" = 10}  # optional: per env

    [[variants]]                # optional: one cell per variant (and env and algo)
    name = "G2=200"
    set = {"adapt.steps" = 200}
    algos = ["ampo"]            # optional: the variant applies to these algos only

    [vmap]                      # optional: a vmapped study in each cell (``ampo_jax.study``)
    "sac.lr" = [1e-4, 3e-4, 1e-3]  # scalar settings and their values, trained in one program
    mode = "zip"                # with two or more keys: "zip" (i-th values together) or "cross"
    algos = ["ampo"]            # optional: the cells it applies to (also envs)

    [smoke]                     # the `--size smoke` version: replaces any of the keys above
    envs = ["inverted_pendulum"]
    seeds = 2
    preset = "smoke"

``run_sweep`` trains the cells one after another into ``OUT/<cell>/`` (ordinary run folders, with the
cell's name and label in config.json). A cell the ``[vmap]`` table applies to is a vmapped study:
its values x seeds train as one program into ``OUT/<cell>/`` (a study's folder), and each value is a
cell of its own in the summary and the figures, ``OUT/<cell>/<key=value>/`` (``Cell.points``). A
complete cell is skipped, a started one resumes from its checkpoint (and is refused if the file now
gives it another config). ``OUT/summary.csv`` and
``OUT/summary.md`` hold the final and best eval return per cell (mean +- std over seeds), rewritten
after every cell; ``OUT/plan.json`` the plan. A SIGINT stops the cell in progress after its epoch,
checkpointed: the same command resumes the sweep.

Where the cells run (``executor``, ``ampo_jax.executors``): ``local`` (this process, or ``workers``
``ampo sweep --cell`` processes at a time), ``submitit`` (a SLURM job array) or ``ray`` (a Ray task
per cell); the optional ``[cluster]`` table gives their resources::

    [cluster]
    gpus_per_cell = 1
    cpus_per_cell = 4
    mem_gb = 32
    timeout_min = 240           # SLURM's limit per job; a job that reaches it is requeued and resumes
    partition = "gpu"
    slurm_account = "myproject"  # any other submitit SLURM parameter, prefixed slurm_
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from typing import Any, Callable, Optional

import numpy as np

from ampo_jax import config as config_lib
from ampo_jax import algorithms, envs, executors, memory, planner, run, rundir, sac, slbo, stats
from ampo_jax import study as study_lib
from ampo_jax.bench import reference
from ampo_jax.cli import EXIT_INTERRUPTED, EXIT_NONFINITE

SIZES = ("full", "smoke")
_KEYS = {"description", "envs", "algos", "seeds", "seed", "preset", "epochs", "set", "env_set", "variants",
         "vmap", "cluster", "smoke"}
_VARIANT_KEYS = {"name", "set", "algos", "envs"}
_VMAP_KEYS = {"mode", "algos", "envs"}  # the [vmap] table's keys besides the vmapped ones


class SweepError(ValueError):
    """A bad sweep file or output folder; one line for the user."""


@dataclasses.dataclass(frozen=True)
class Cell:
    name: str  # its folder in the sweep's output
    label: str  # its curve in the figures: the algo, and the variant if there is one
    variant: str
    config: config_lib.Config  # a study's: its first point's
    study: Optional[study_lib.Study] = None  # a vmapped study: its points train in one program
    points: tuple["Cell", ...] = ()  # a study's points, each a cell of the summary (OUT/<cell>/<label>/)


def result_cells(cells: list[Cell]) -> list[Cell]:
    """The cells with results of their own: each cell, or a study's points in its place."""
    return [point for cell in cells for point in (cell.points or (cell,))]


def _override_text(value: Any) -> str:
    """A TOML value as the text ``--set`` parses: lists become comma-separated numbers."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return ",".join(str(v) for v in value)
    return str(value)


def _overrides(path: str, where: str, table: Any) -> dict:
    if not isinstance(table, dict):
        raise SweepError(f"{path}: {where} must be a table of config fields, got {table!r}")
    return {key: _override_text(value) for key, value in table.items()}


def _name_list(path: str, key: str, value: Any, allowed) -> list:
    if not isinstance(value, list) or not value:
        raise SweepError(f"{path}: {key} must be a non-empty list, got {value!r}")
    for item in value:
        if item not in allowed:
            raise SweepError(f"{path}: unknown {key[:-1]} {item!r} in {key}; valid: {', '.join(allowed)}")
    return value


def load(path: str, size: str = "full") -> tuple[dict, list[Cell]]:
    """The sweep file's settings at ``size`` and its cells, every config resolved and validated."""
    if size not in SIZES:
        raise SweepError(f"unknown size {size!r}; valid: {', '.join(SIZES)}")
    try:
        with open(path, "rb") as f:
            spec = tomllib.load(f)
    except OSError as err:
        raise SweepError(f"cannot read sweep file {path!r}: {err.strerror}") from None
    except tomllib.TOMLDecodeError as err:
        raise SweepError(f"{path}: not valid TOML ({err})") from None
    unknown = sorted(set(spec) - _KEYS)
    if unknown:
        raise SweepError(f"{path}: unknown key {unknown[0]!r}; valid: {', '.join(sorted(_KEYS))}")
    smoke = spec.pop("smoke", {})
    if size == "smoke":
        if not smoke:
            raise SweepError(f"{path} has no [smoke] table, so it has no smoke size")
        bad = sorted(set(smoke) - (_KEYS - {"smoke"}))
        if bad:
            raise SweepError(f"{path}: unknown key {bad[0]!r} in [smoke]")
        spec.update(smoke)
    for key in ("envs", "algos"):
        if key not in spec:
            raise SweepError(f"{path}: {key} is required")
    try:
        spec["cluster"] = executors.check_cluster(path, spec.get("cluster", {}))
    except executors.ClusterError as err:
        raise SweepError(str(err)) from None
    env_names = _name_list(path, "envs", spec["envs"], envs.ENV_NAMES)
    algos = _name_list(path, "algos", spec["algos"], config_lib.ALGOS)
    common = _overrides(path, "set", spec.get("set", {}))
    env_set = spec.get("env_set", {})
    for env in env_set:
        if env not in envs.ENV_NAMES:
            raise SweepError(f"{path}: unknown env {env!r} in env_set; valid: {', '.join(envs.ENV_NAMES)}")
    variants = spec.get("variants", [{"name": ""}])
    for v in variants:
        bad = sorted(set(v) - _VARIANT_KEYS)
        if bad or "name" not in v:
            raise SweepError(f"{path}: a [[variants]] entry needs a name and may hold only "
                             f"{', '.join(sorted(_VARIANT_KEYS))}; got {sorted(v)}")
    vmap, vmap_algos, vmap_envs = _vmap_table(path, spec.get("vmap"), algos, env_names)
    cells, names = [], set()
    for env in env_names:
        for algo in algos:
            for v in variants:
                if algo not in v.get("algos", algos) or env not in v.get("envs", env_names):
                    continue
                overrides = dict(common, **_overrides(path, f"env_set.{env}", env_set.get(env, {})),
                                 **_overrides(path, f"the set of variant {v['name']!r}", v.get("set", {})))
                label = f"{algo} {v['name']}".strip()
                name = rundir.folder_name(f"{env}-{algo}" + (f"-{v['name']}" if v["name"] else ""))
                try:
                    cfg = config_lib.resolve(env, algo, spec.get("preset", "paper"), overrides,
                                             seeds=spec.get("seeds", 1), seed=spec.get("seed", 0),
                                             epochs=spec.get("epochs"))
                except config_lib.ConfigError as err:
                    raise SweepError(f"{path}: cell {name}: {err}") from None
                if name in names:
                    raise SweepError(f"{path}: two cells are both named {name!r}; give the variants distinct names")
                names.add(name)
                cell = Cell(name=name, label=label, variant=v["name"], config=cfg)
                if vmap is not None and algo in vmap_algos and env in vmap_envs:
                    cell = _study_cell(path, cell, vmap, overrides, spec)
                cells.append(cell)
    if not cells:
        raise SweepError(f"{path}: no cells (every variant's algos/envs exclude every env x algo)")
    return dict(spec, size=size), cells


def _vmap_table(path: str, table: Any, algos: list, env_names: list):
    """The [vmap] table's study (None without one) and the algos and envs it applies to."""
    if table is None:
        return None, algos, env_names
    if not isinstance(table, dict):
        raise SweepError(f"{path}: [vmap] must be a table of config keys and their values, got {table!r}")
    values = {k: v for k, v in table.items() if k not in _VMAP_KEYS}
    try:
        st = study_lib.make(values, table.get("mode"), f"{path}: [vmap]")
    except config_lib.ConfigError as err:
        raise SweepError(str(err)) from None
    try:
        study_lib.check_keys(st)
    except config_lib.ConfigError as err:
        raise SweepError(f"{path}: [vmap]: {str(err).removeprefix('--vmap ')}") from None
    return (st, _name_list(path, "vmap.algos", table.get("algos", algos), algos),
            _name_list(path, "vmap.envs", table.get("envs", env_names), env_names))


def _study_cell(path: str, cell: Cell, st: study_lib.Study, overrides: dict, spec: dict) -> Cell:
    """``cell`` as a vmapped study of ``st``: each point a cell in the study's folder."""
    cfg = cell.config
    try:
        study_lib.check_overrides(st, overrides, f"cell {cell.name}: set")
        configs = study_lib.resolve(st, lambda more: config_lib.resolve(
            cfg.env, cfg.algo, cfg.preset, dict(overrides, **more), seeds=cfg.seeds, seed=cfg.seed,
            epochs=spec.get("epochs")))
    except config_lib.ConfigError as err:
        raise SweepError(f"{path}: cell {cell.name}: [vmap]: {str(err).removeprefix('--vmap ')}") from None
    points = tuple(Cell(name=f"{cell.name}/{rundir.folder_name(label)}", label=f"{cell.label} {label}",
                        variant=f"{cell.variant} {label}".strip(), config=point_cfg)
                   for label, point_cfg in zip(st.labels(), configs))
    return dataclasses.replace(cell, config=configs[0], study=st, points=points)


def _mlp_params(sizes) -> int:
    return sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))


def estimate_seconds(cfg: config_lib.Config, obs_dim: int, act_dim: int, epochs: Optional[int] = None,
                     points: int = 1) -> float:
    """A rough (about 2x either way) wall-clock estimate of ``epochs`` epochs of ``cfg`` on a
    2-core CPU, from FLOP counts at the rates measured on one (``[sweep_estimate]`` of
    ``bench/reference.toml``, with its date and machine), plus a compile. Model training is counted
    at 30 passes (hopper's measured 16-92, capped by model.max_passes). ``points``: a vmapped study's
    values, each costing as much as a cell of its own but for the one compile they share."""
    rates = reference.section("sweep_estimate")
    env_rate = rates["env_steps_per_s" if cfg.env_model == "fast" else "gym_env_steps_per_s"][cfg.env]
    epochs = cfg.epochs if epochs is None else epochs
    lc, seeds = cfg.loop, cfg.seeds
    row = algorithms.get(cfg.algo)
    if row.stages:  # real steps, then the stage's model steps, virtual rollouts and TRPO updates
        f = slbo.flops_per_stage(cfg.slbo, cfg.trpo, cfg.model, obs_dim, act_dim)
        per_epoch = (lc.epoch_length / env_rate + (f["model"] + f["rollouts"]) / (rates["model_gflops"] * 1e9)
                     + f["trpo"] / (rates["sac_gflops"] * 1e9))
    elif row.planner:  # a plan per real step, and per step of every eval episode
        plan_s = planner.flops_per_step(cfg.planner, cfg.model, obs_dim, act_dim) / (rates["planner_gflops"] * 1e9)
        per_epoch = lc.epoch_length * (1.0 / env_rate + plan_s) + lc.eval_max_steps * lc.eval_episodes * plan_s
    else:
        per_epoch = lc.epoch_length * (1.0 / env_rate + lc.updates_per_step * sac.flops_per_update(
            obs_dim, act_dim, cfg.sac) / (rates["sac_gflops"] * 1e9))
    per_epoch += lc.eval_max_steps * lc.eval_episodes ** 0.5 / env_rate
    total = per_epoch * epochs
    if row.model_based and not row.stages:
        d_in, d_out = obs_dim + act_dim, 2 * (obs_dim + 1)
        model = _mlp_params((d_in, *cfg.model.hidden_sizes, d_out))
        policy = _mlp_params((obs_dim, *cfg.sac.hidden_sizes, 2 * act_dim)) if algorithms.get(cfg.algo).rollouts else 0
        chunks = algorithms.chunks_per_epoch(cfg)
        mean_rows = lc.init_steps + lc.epoch_length * epochs / 2
        train = min(cfg.model.max_passes, 30) * mean_rows * cfg.model.ensemble_size * 6 * model
        ks = [algorithms.rollout_length(cfg, e) for e in range(epochs)]
        rollouts = cfg.mbpo.rollout_batch_size * sum(ks) * 2 * (model + policy)
        total += (train * epochs + rollouts) * chunks / (rates["model_gflops"] * 1e9)
        steps = sum(algorithms.adapt_steps(cfg, e) for e in range(epochs) if algorithms.adapting(cfg, e))
        if steps:
            measured = rates["adapt_iter_sizes"]  # hopper's, where adapt_iter_s_hopper was measured
            scale = (cfg.adapt.batch_size / measured["batch"]) * (cfg.model.ensemble_size / measured["members"]) * (
                _mlp_params((d_in, *cfg.model.hidden_sizes)) / _mlp_params((measured["in_dim"], *measured["hidden"])))
            total += steps * chunks * rates["adapt_iter_s_hopper"] * scale
    return rates["compile_s"] + total * seeds * points


def status(cell_dir: str) -> tuple[str, int]:
    """(``new`` | ``resume`` | ``done`` | ``stopped``, epochs done) of a cell's folder."""
    summary = rundir.read_summary(cell_dir)
    if summary and summary.get("complete"):
        return "done", summary["epochs_done"]
    if summary and summary.get("stopped") and "non-finite" in summary["stopped"]:
        return "stopped", summary["epochs_done"]
    if rundir.is_run_dir(cell_dir) or rundir.is_study_dir(cell_dir):
        return "resume", summary["epochs_done"] if summary else 0
    return "new", 0


def plan(cells: list[Cell], out_dir: str) -> list[dict]:
    """Each cell's status, memory and estimated remaining time."""
    rows = []
    for cell in cells:
        cfg = cell.config
        env = envs.from_config(cfg)
        state, done = status(os.path.join(out_dir, cell.name))
        points = max(1, len(cell.points))
        mem = memory.estimate(cfg, env)["total"] * cfg.seeds * points
        left = 0.0 if state in ("done", "stopped") else estimate_seconds(
            cfg, env.spec.obs_dim, env.spec.act_dim, cfg.epochs - done, points)
        variant = cell.variant if cell.study is None else \
            f"{cell.variant} vmap {' x '.join(cell.study.keys)} ({points} values)".strip()
        rows.append(dict(cell=cell.name, env=cfg.env, algo=cfg.algo, variant=variant, seeds=cfg.seeds,
                         epochs=cfg.epochs, status=state if state != "resume" else f"resume after epoch {done}",
                         memory_bytes=mem, estimated_s=round(left, 1)))
    return rows


def format_plan(rows: list[dict]) -> str:
    cols = ("cell", "algo", "variant", "seeds", "epochs", "status", "memory", "estimated")
    table = [[r["cell"], r["algo"], r["variant"] or "-", str(r["seeds"]), str(r["epochs"]), r["status"],
              rundir.format_bytes(r["memory_bytes"]), rundir.format_duration(r["estimated_s"])] for r in rows]
    widths = [max(len(c), *(len(t[i]) for t in table)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, widths))]
    lines += ["  ".join(v.ljust(w) for v, w in zip(t, widths)) for t in table]
    total = sum(r["estimated_s"] for r in rows)
    lines.append(f"{len(rows)} cells, estimated {rundir.format_duration(total)} left on a 2-core CPU (rough, about 2x "
                 "either way; a GPU is faster)")
    return "\n".join(lines)


def _mean_std(values: list[float]) -> tuple[float, float]:
    return (float(np.mean(values)), float(np.std(values))) if values else (math.nan, math.nan)


def cell_returns(cell_dir: str) -> Optional[dict]:
    """Per seed: the final (the last epoch's) and best (its best epoch's) eval return and the area
    under its learning curve (``stats.auc``); the final and best as mean and std over the seeds;
    None if the cell has no epoch yet."""
    if not rundir.has_metrics(cell_dir):
        return None
    metrics = rundir.read_metrics(cell_dir)
    if not metrics.get("seed", np.empty(0)).size:
        return None
    seed, epoch, ret, steps = metrics["seed"], metrics["epoch"], metrics["eval_return"], metrics["env_steps"]
    final, best, area = [], [], []
    for s in dict.fromkeys(seed.tolist()):  # in the order of first appearance
        rows = seed == s
        order = np.argsort(epoch[rows])
        final.append(float(ret[rows][order[-1]]))
        best.append(float(ret[rows].max()))
        area.append(stats.auc(ret[rows][order], steps[rows][order]))
    return dict(epochs_done=int(epoch.max()) + 1, final=_mean_std(final), best=_mean_std(best),
                final_values=final, auc_values=area)


def write_summary(cells: list[Cell], out_dir: str) -> list[dict]:
    """``summary.csv`` and ``summary.md``: one row per cell (written by rename: never half a file):
    the final and best eval return as mean +- std over seeds, and the final return and the area under
    the learning curve (``stats.auc``) as IQM with a 95% bootstrap interval over seeds; summary.md
    adds each cell's probability of improvement over its env's MBPO cell (``improvement_lines``)."""
    rows, values_by_cell = [], {}
    for cell in result_cells(cells):
        got = cell_returns(os.path.join(out_dir, cell.name))
        state, _ = status(os.path.join(out_dir, cell.name))
        nan2 = (math.nan, math.nan)
        final, best = (got["final"], got["best"]) if got else (nan2, nan2)
        row = dict(cell=cell.name, env=cell.config.env, algo=cell.config.algo, variant=cell.variant,
                   seeds=cell.config.seeds, epochs=cell.config.epochs,
                   epochs_done=got["epochs_done"] if got else 0, status=state,
                   final_mean=round(final[0], 2), final_std=round(final[1], 2),
                   best_mean=round(best[0], 2), best_std=round(best[1], 2))
        for name in ("final", "auc"):  # IQM over seeds and its 95% bootstrap interval
            values = got[f"{name}_values"] if got else []
            point, (low, high) = (stats.iqm(values), stats.bootstrap_ci(values)) if values else (math.nan, nan2)
            row.update({f"{name}_iqm": round(float(point), 2), f"{name}_ci_low": round(low, 2),
                        f"{name}_ci_high": round(high, 2)})
        rows.append(row)
        values_by_cell[cell.name] = got
    rundir.write_csv(os.path.join(out_dir, rundir.SWEEP_SUMMARY_CSV), list(rows[0]), rows)

    def pm(mean, std):
        return "-" if math.isnan(mean) else f"{mean:.1f} +- {std:.1f}"

    def ci(r, name):
        return "-" if math.isnan(r[f"{name}_iqm"]) else \
            f"{r[f'{name}_iqm']:.1f} [{r[f'{name}_ci_low']:.1f}, {r[f'{name}_ci_high']:.1f}]"

    lines = ["| cell | env | algo | variant | seeds | epochs done | final eval return | best eval return | "
             "final, IQM [95% CI] | AUC, IQM [95% CI] |", "|---|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['cell']} | {r['env']} | {r['algo']} | {r['variant'] or '-'} | {r['seeds']} | "
              f"{r['epochs_done']}/{r['epochs']} | {pm(r['final_mean'], r['final_std'])} | "
              f"{pm(r['best_mean'], r['best_std'])} | {ci(r, 'final')} | {ci(r, 'auc')} |" for r in rows]
    lines += improvement_lines(result_cells(cells), values_by_cell)
    rundir.write_text(os.path.join(out_dir, rundir.SWEEP_SUMMARY_MD), "\n".join(lines) + "\n")
    return rows


def improvement_lines(cells: list[Cell], values_by_cell: dict) -> list[str]:
    """summary.md's second table: per env, each cell's probability of improvement over the env's
    MBPO cell (the one without a variant) in final eval return, with its 95% bootstrap interval
    (Agarwal et al. 2021). Empty when no env has both an MBPO cell and another cell with data."""
    lines = []
    for env in dict.fromkeys(c.config.env for c in cells):
        base = next((c for c in cells if c.config.env == env and c.config.algo == "mbpo" and not c.variant), None)
        if base is None or not values_by_cell.get(base.name):
            continue
        y = values_by_cell[base.name]["final_values"]
        for c in cells:
            got = values_by_cell.get(c.name)
            if c.config.env != env or c is base or not got:
                continue
            p, low, high = stats.improvement_ci(got["final_values"], y)
            lines.append(f"| {env} | {c.name} | {p:.2f} [{low:.2f}, {high:.2f}] | {len(got['final_values'])} "
                         f"vs {len(y)} |")
    if not lines:
        return []
    return ["", "Probability of improvement over MBPO, final eval return (P(X > Y) for a random seed of "
            "each, 95% bootstrap interval):", "", "| env | cell | P(cell > mbpo) [95% CI] | seeds |",
            "|---|---|---|---|"] + lines


LOCK_SUFFIX = ".lock"  # OUT/<cell>.lock: held while a process trains the cell


def lock_path(out_dir: str, name: str) -> str:
    return os.path.join(out_dir, name + LOCK_SUFFIX)


def _read_lock(path: str) -> Optional[dict]:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {"host": "?", "pid": -1, "started": "?"}  # unreadable: treated as held


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # alive, another user's
    return True


def _stale(holder: dict) -> bool:
    """A lock of this host whose process is gone (another host's lock cannot be checked: held), or
    one taken by an earlier attempt of this very engine job (``$AMPO_JAX_CELL_JOB``, which the
    submitit and Ray executors set: a requeued SLURM job or a retried Ray task keeps its id, and an
    engine runs one attempt of a job at a time, so the holder is gone, on whatever host it ran)."""
    job = os.environ.get(executors.CELL_JOB_ENV, "")
    if job and holder.get("job") == job and (holder.get("host"), holder.get("pid")) != (
            socket.gethostname(), os.getpid()):
        return True
    return holder.get("host") == socket.gethostname() and isinstance(holder.get("pid"), int) \
        and holder["pid"] > 0 and not _pid_alive(holder["pid"])


def take_lock(path: str) -> Optional[dict]:
    """Take a cell's lock file: None once taken, else the record (host, pid, started) of the live
    process holding it. The record is written to a private file first and hard-linked into place,
    which fails if the lock exists: of two processes exactly one gets it, and no reader ever sees half
    a record. A stale lock (its process on this host is gone) is renamed aside, which only one of two
    processes taking it over can do, and taken (``_stale``)."""
    me = dict(host=socket.gethostname(), pid=os.getpid(), started=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    if os.environ.get(executors.CELL_JOB_ENV):
        me["job"] = os.environ[executors.CELL_JOB_ENV]
    mine = f"{path}.{me['host']}.{me['pid']}.{threading.get_ident()}"
    with open(mine, "w") as f:
        json.dump(me, f)
    try:
        for _ in range(5):
            try:
                os.link(mine, path)
                return None
            except FileExistsError:
                pass
            holder = _read_lock(path)
            if holder is None:
                continue  # released meanwhile
            if not _stale(holder):
                return holder
            aside = f"{mine}.stale"
            try:
                os.rename(path, aside)
            except FileNotFoundError:
                continue  # another process took it over first
            if _read_lock(aside) != holder:  # a fresh lock was moved: put it back
                try:
                    os.link(aside, path)
                except FileExistsError:
                    pass
            os.remove(aside)
        return _read_lock(path) or {"host": "?", "pid": -1, "started": "?"}
    finally:
        os.remove(mine)


def release_lock(path: str) -> None:
    """Remove the lock if this process holds it."""
    holder = _read_lock(path)
    if holder and holder.get("host") == socket.gethostname() and holder.get("pid") == os.getpid():
        os.remove(path)


def _train_cell(cell: Cell, path: str, out_dir: str, size: str, progress: str, checkpoint_every: int,
                log: Callable[[str], None], label: str) -> None:
    """Train one cell under its lock (a cell another live process holds is skipped, with who holds it)."""
    cell_dir, lock = os.path.join(out_dir, cell.name), lock_path(out_dir, cell.name)
    holder = take_lock(lock)
    if holder is not None:
        log(f"{label} {cell.name}: being trained by pid {holder['pid']} on {holder['host']} since "
            f"{holder['started']}, skipped (remove {lock} if that process is gone)")
        return
    try:
        state, _ = status(cell_dir)  # again, under the lock: another process may have finished it
        if state in ("done", "stopped"):
            log(f"{label} {cell.name}: {state}, skipped")
            return
        log(f"{label} {cell.name}: {'resuming' if state == 'resume' else 'starting'}")
        options = dict(resume=state == "resume", checkpoint_every=checkpoint_every, log=log,
                       progress=run.wants_progress(progress, cell.config),
                       command=["ampo", "sweep", path, "--out", out_dir, "--size", size])

        def about(c: Cell) -> dict:
            return {"file": os.path.abspath(path), "cell": c.name, "label": c.label, "variant": c.variant}

        if cell.study is None:
            run.train(cell.config, cell_dir, sweep=about(cell), **options)
        else:
            run.train_study(cell.study, [p.config for p in cell.points], cell_dir,
                            sweeps=[about(p) for p in cell.points], **options)
    finally:
        release_lock(lock)


def _relay(proc: subprocess.Popen, name: str, log: Callable[[str], None], lock: threading.Lock) -> None:
    for line in proc.stdout:
        with lock:
            log(f"[{name}] {line.rstrip()}")


def _outcome(cell: Cell, code: int, interrupted: bool, nonfinite: list, failed: list) -> None:
    """Sort a finished cell process by its exit code: the NaN guard's, a failure, or fine (0, or a
    SIGINT's stop: 130 after its epoch, or killed by the signal while it was still compiling)."""
    if code == EXIT_NONFINITE:
        nonfinite.append(f"{cell.name}: stopped by the NaN guard")
    elif code not in (0, EXIT_INTERRUPTED) and not (interrupted and code == -signal.SIGINT):
        failed.append(f"{cell.name} (exit {code})")


def _todo(cells: list[Cell], out_dir: str, log: Callable[[str], None]) -> list[tuple[int, Cell]]:
    """The cells not yet complete (a done or NaN-stopped one is skipped with a line)."""
    todo = []
    for i, cell in enumerate(cells):
        state, _ = status(os.path.join(out_dir, cell.name))
        if state in ("done", "stopped"):
            log(f"[{i + 1}/{len(cells)}] {cell.name}: {state}, skipped")
        else:
            todo.append((i, cell))
    return todo


def _lock_free(out_dir: str, name: str) -> bool:
    holder = _read_lock(lock_path(out_dir, name))
    return holder is None or _stale(holder)


def _run_engine(executor: str, cells: list[Cell], path: str, out_dir: str, size: str, progress: str,
                checkpoint_every: int, cluster: dict, ray_address: Optional[str],
                log: Callable[[str], None]) -> tuple[list, list, bool]:
    """The cells not yet complete as submitit jobs or Ray tasks (``executors``), each an ``ampo
    sweep --cell`` process; the summary rewritten as each finishes. Returns (non-finite cells,
    other failures, interrupted)."""
    todo = [cell for _, cell in _todo(cells, out_dir, log)]
    nonfinite, failed = [], []
    if not todo:
        return nonfinite, failed, False

    def args_of(cell):
        return executors.cell_args(path, out_dir, size, cell.name, progress, checkpoint_every)

    def on_done(cell, code):  # a cancelled Ray task comes back as 130; a submitit job never sees the SIGINT
        _outcome(cell, code, False, nonfinite, failed)
        state, done = status(os.path.join(out_dir, cell.name))
        log(f"{cell.name}: exit {code}, {state}" + (f" after epoch {done}" if state == "resume" else ""))
        write_summary(cells, out_dir)

    try:
        if executor == "submitit":
            name = "ampo-" + rundir.folder_name(os.path.splitext(os.path.basename(path))[0])
            interrupted = executors.run_submitit(todo, args_of, out_dir, cluster, name, log, on_done)
        else:
            interrupted = executors.run_ray(todo, args_of, cluster, ray_address, log, on_done,
                                            stopped=lambda cell: _lock_free(out_dir, cell.name))
    except executors.ClusterError as err:
        raise SweepError(str(err)) from None
    return nonfinite, failed, interrupted


def cpu_shares(cpus, processes: int) -> list:
    """The CPUs each of ``processes`` workers running at once is pinned to: ``cpus`` (the ones this
    process may use) split into that many disjoint, equal, contiguous shares (the remainder to the
    last); [] (no pinning) for one process or fewer CPUs than processes."""
    cpus = sorted(cpus)
    if processes < 2 or len(cpus) < processes:
        return []
    n = len(cpus) // processes
    return [set(cpus[i * n:(i + 1) * n if i < processes - 1 else len(cpus)]) for i in range(processes)]


def _pin(pid: int, cpus: set) -> None:
    """Pin a worker that has just started to ``cpus``: its one thread now, every thread it starts later
    (XLA sizes its CPU thread pool by the CPUs it may use, when JAX starts)."""
    try:
        os.sched_setaffinity(pid, cpus)
    except OSError:  # exited already (without sched_getaffinity there are no shares to pin to)
        pass


def _run_workers(cells: list[Cell], path: str, out_dir: str, size: str, progress: str, checkpoint_every: int,
                 workers: int, log: Callable[[str], None]) -> tuple[list, list, bool]:
    """Each cell not yet complete in its own ``ampo sweep --cell`` process, ``workers`` at a time.
    Their output is relayed line by line, prefixed with the cell's name. With more than one at once,
    each worker is pinned to its own share of the CPUs (``cpu_shares``): two processes that each size
    XLA's thread pool for the whole machine slow each other down (``make run``'s epochs 20% slower,
    docs/benchmarks.md). A SIGINT is passed on to every running cell once (each stops after its
    epoch, checkpointed; a second one stops them at once) and no new cell starts. Returns (non-finite
    cells, other failures, interrupted)."""
    todo = _todo(cells, out_dir, log)
    running, out_lock, nonfinite, failed = {}, threading.Lock(), [], []
    interrupted = False
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
    shares = cpu_shares(affinity, min(workers, len(todo)))

    def on_sigint(signum, frame):
        nonlocal interrupted
        interrupted = True
        for proc in running:
            proc.send_signal(signal.SIGINT)

    # as in run.py: a driver started with SIGINT ignored (nohup, a background job) keeps ignoring it
    # (and so do its workers, which inherit that)
    hooked = threading.current_thread() is threading.main_thread() and \
        signal.getsignal(signal.SIGINT) is not signal.SIG_IGN
    previous = signal.signal(signal.SIGINT, on_sigint) if hooked else None
    try:
        while running or (todo and not interrupted):
            while todo and len(running) < workers and not interrupted:
                i, cell = todo.pop(0)
                cmd = [sys.executable, "-m", "ampo_jax", "sweep", path, "--out", out_dir, "--size", size,
                       "--cell", cell.name, "--progress", progress, "--checkpoint-every", str(checkpoint_every)]
                # its own session: a Ctrl-C reaches the driver only, which passes it on exactly once
                proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                        bufsize=1, start_new_session=True)
                slot = min(set(range(len(shares))) - {r[3] for r in running.values()}, default=None)
                if slot is not None:
                    _pin(proc.pid, shares[slot])
                relay = threading.Thread(target=_relay, args=(proc, cell.name, log, out_lock), daemon=True)
                relay.start()
                running[proc] = (i, cell, relay, slot)
                where = "" if slot is None else f" on CPUs {_cpu_list(shares[slot])}"
                with out_lock:
                    log(f"[{i + 1}/{len(cells)}] {cell.name}: worker pid {proc.pid}{where}")
            time.sleep(0.2)
            for proc in [p for p in running if p.poll() is not None]:
                i, cell, relay, _ = running.pop(proc)
                relay.join()
                _outcome(cell, proc.returncode, interrupted, nonfinite, failed)
                write_summary(cells, out_dir)
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    return nonfinite, failed, interrupted


def _cpu_list(cpus) -> str:
    """{0, 1, 2, 5} -> '0-2,5'."""
    cpus, runs = sorted(cpus), []
    for c in cpus:
        if runs and c == runs[-1][1] + 1:
            runs[-1][1] = c
        else:
            runs.append([c, c])
    return ",".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


def check_executor(spec: dict, executor: str, cluster: Optional[dict]) -> dict:
    """The [cluster] table with ``cluster`` (the --cluster flags) over it, checked for ``executor``,
    whose engine must be installed: a one-line SweepError otherwise."""
    try:
        engine = executors.need(executor)
        table = dict(spec.get("cluster", {}), **executors.check_cluster("--cluster", cluster or {}))
        if executor == "submitit":
            executors.check_submitit(engine, table)
    except executors.ClusterError as err:
        raise SweepError(str(err)) from None
    return table


def run_sweep(path: str, out_dir: str, *, size: str = "full", progress: str = "auto",
              checkpoint_every: int = 1, workers: int = 1, cell: Optional[str] = None,
              executor: str = "local", cluster: Optional[dict] = None, ray_address: Optional[str] = None,
              log: Callable[[str], None] = print) -> list[dict]:
    """Train every cell not yet complete, one after another, or ``workers`` at a time in processes
    of their own, or (``executor``: submitit, ray) each as a job or task of that engine with the
    [cluster] resources (``cluster``: keys over the file's); ``cell``: that cell only. Returns the
    summary rows. Raises ``run.Interrupted`` if a SIGINT stopped a cell (or, for submitit, the
    waiting), ``run.NonFiniteError`` (after all other cells) if one went non-finite, ``SweepError``
    for a bad ``cell``/``workers``/``executor``/[cluster], a missing engine or a cell that failed."""
    spec, cells = load(path, size)
    if workers < 1:
        raise SweepError(f"--workers must be a positive integer, got {workers}")
    names = [c.name for c in cells]
    if cell is not None and cell not in names:
        raise SweepError(f"--cell {cell!r} is not a cell of {path} at size {size}; its cells: {', '.join(names)}")
    if cell is not None and workers > 1:
        raise SweepError("--cell trains one cell in this process: --workers does not apply to it")
    table = check_executor(spec, executor, cluster)
    if executor != "local" and cell is not None:
        raise SweepError(f"--cell trains one cell in this process: --executor {executor} does not apply to it")
    if executor != "local" and workers > 1:
        raise SweepError(f"--workers is for --executor local; --executor {executor} runs every cell at once "
                         "as far as the cluster's resources allow")
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise SweepError(f"--out {out_dir!r} exists and is not a directory")
    os.makedirs(out_dir, exist_ok=True)
    if cell is None:
        rows = plan(cells, out_dir)
        rundir.write_json(os.path.join(out_dir, rundir.PLAN), {
            "file": os.path.abspath(path), "size": size, "description": spec.get("description", ""),
            "cells": rows})
        log(format_plan(rows))
    failed = []
    if executor != "local":
        failed, errors, interrupted = _run_engine(executor, cells, path, out_dir, size, progress,
                                                  checkpoint_every, table, ray_address, log)
        if interrupted and executor == "submitit":
            raise run.Interrupted("SIGINT: stopped waiting; the submitit jobs keep running (scancel stops them)")
        if interrupted:
            raise run.Interrupted("SIGINT: the running cells stopped after their epoch, checkpointed")
        if errors:
            raise SweepError(f"cells failed: {', '.join(errors)} (their output is in their job's log)")
    elif workers > 1:
        failed, errors, interrupted = _run_workers(cells, path, out_dir, size, progress, checkpoint_every,
                                                   workers, log)  # it rewrites the summary after each cell
        if interrupted:
            raise run.Interrupted("SIGINT: the running cells stopped after their epoch, checkpointed")
        if errors:
            raise SweepError(f"cells failed: {', '.join(errors)} (their output is above)")
    else:
        for i, c in enumerate(cells):
            if cell is not None and c.name != cell:
                continue
            try:  # a done or stopped cell is skipped inside, under its lock
                _train_cell(c, path, out_dir, size, progress, checkpoint_every, log, f"[{i + 1}/{len(cells)}]")
            except run.NonFiniteError as err:
                failed.append(f"{c.name}: {err}")
            finally:
                write_summary(cells, out_dir)
    summary = write_summary(cells, out_dir)
    log(f"summary: {os.path.join(out_dir, rundir.SWEEP_SUMMARY_MD)}")
    if failed:
        raise run.NonFiniteError("; ".join(failed))
    return summary
