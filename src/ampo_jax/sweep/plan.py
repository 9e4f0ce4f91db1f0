"""A sweep's plan: each cell's status in the output folder, its memory and its estimated time left
(``ampo_jax.cost``), as ``plan.json``'s rows and the table ``ampo sweep`` prints first."""

from __future__ import annotations

import os

from ampo_jax import cost, envs, rundir
from ampo_jax.sweep.cells import Cell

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


def plan_rows(cells: list[Cell], out_dir: str) -> list[dict]:
    """Each cell's status, memory and estimated remaining time."""
    rows = []
    for cell in cells:
        cfg = cell.config
        env = envs.from_config(cfg)
        state, done = status(os.path.join(out_dir, cell.name))
        points = max(1, len(cell.points))
        mem = cost.memory(cfg, env)["total"] * cfg.seeds * points
        left = 0.0 if state in ("done", "stopped") else cost.seconds(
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
