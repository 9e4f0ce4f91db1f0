"""A sweep's results: ``summary.csv`` and ``summary.md``, one row per cell (its final and best eval
return over seeds, as mean +- std and as IQM with bootstrap intervals), and each cell's probability
of improvement over its env's MBPO cell."""

from __future__ import annotations

import math
import os
from typing import Optional

import numpy as np

from ampo_jax import rundir, stats
from ampo_jax.sweep.cells import Cell, result_cells
from ampo_jax.sweep.plan import status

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
