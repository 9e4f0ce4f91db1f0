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

import os
from typing import Callable, Optional

from ampo_jax import executors, exits, run, rundir
from ampo_jax.sweep import locks
from ampo_jax.sweep.cells import Cell, SweepError, load
from ampo_jax.sweep.plan import format_plan, plan_rows, status
from ampo_jax.sweep.summary import write_summary


def _train_cell(cell: Cell, path: str, out_dir: str, size: str, progress: str, checkpoint_every: int,
                log: Callable[[str], None], label: str) -> None:
    """Train one cell under its lock (a cell another live process holds is skipped, with who holds it)."""
    cell_dir, lock = os.path.join(out_dir, cell.name), locks.lock_path(out_dir, cell.name)
    holder = locks.take_lock(lock)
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
        locks.release_lock(lock)


def _outcome(cell: Cell, code: int, nonfinite: list, failed: list) -> None:
    """Sort a finished cell process by its exit code: the NaN guard's, a failure, or fine (0, or a
    SIGINT's stop after its epoch)."""
    if code == exits.NONFINITE:
        nonfinite.append(f"{cell.name}: stopped by the NaN guard")
    elif code not in (0, exits.INTERRUPTED):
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


def _run_engine(executor: str, cells: list[Cell], path: str, out_dir: str, size: str, progress: str,
                checkpoint_every: int, workers: int, cluster: dict, ray_address: Optional[str],
                log: Callable[[str], None]) -> tuple[list, list, bool]:
    """The cells not yet complete, each an ``ampo sweep --cell`` process: ``workers`` at a time on this
    machine (``local``), or as submitit jobs or Ray tasks (``executors``); the summary rewritten as
    each finishes. Returns (non-finite cells, other failures, interrupted)."""
    numbered = _todo(cells, out_dir, log)
    todo, number = [cell for _, cell in numbered], {cell.name: i for i, cell in numbered}
    nonfinite, failed = [], []
    if not todo:
        return nonfinite, failed, False

    def args_of(cell):  # a local worker starts here: the paths as given (its config.json's command)
        return executors.cell_args(path, out_dir, size, cell.name, progress, checkpoint_every,
                                   absolute=executor != "local")

    def on_done(cell, code):  # a cancelled Ray task comes back as 130; a submitit job never sees the SIGINT
        _outcome(cell, code, nonfinite, failed)
        if executor != "local":  # a local worker's own lines said it
            state, done = status(os.path.join(out_dir, cell.name))
            log(f"{cell.name}: exit {code}, {state}" + (f" after epoch {done}" if state == "resume" else ""))
        write_summary(cells, out_dir)

    try:
        if executor == "local":
            interrupted = executors.run_local(todo, args_of, workers, log, on_done,
                                              label=lambda cell: f"[{number[cell.name] + 1}/{len(cells)}]")
        elif executor == "submitit":
            name = "ampo-" + rundir.folder_name(os.path.splitext(os.path.basename(path))[0])
            interrupted = executors.run_submitit(todo, args_of, out_dir, cluster, name, log, on_done)
        else:
            interrupted = executors.run_ray(todo, args_of, cluster, ray_address, log, on_done,
                                            stopped=lambda cell: locks.lock_free(out_dir, cell.name))
    except executors.ClusterError as err:
        raise SweepError(str(err)) from None
    return nonfinite, failed, interrupted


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
        rows = plan_rows(cells, out_dir)
        rundir.write_json(os.path.join(out_dir, rundir.PLAN), {
            "file": os.path.abspath(path), "size": size, "description": spec.get("description", ""),
            "cells": rows})
        log(format_plan(rows))
    failed = []
    if executor != "local" or workers > 1:  # it rewrites the summary after each cell
        failed, errors, interrupted = _run_engine(executor, cells, path, out_dir, size, progress,
                                                  checkpoint_every, workers, table, ray_address, log)
        if interrupted and executor == "submitit":
            raise run.Interrupted("SIGINT: stopped waiting; the submitit jobs keep running (scancel stops them)")
        if interrupted:
            raise run.Interrupted("SIGINT: the running cells stopped after their epoch, checkpointed")
        if errors:
            where = "above" if executor == "local" else "in their job's log"
            raise SweepError(f"cells failed: {', '.join(errors)} (their output is {where})")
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
