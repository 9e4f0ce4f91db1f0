"""A training run on the host: compile once, call the epoch program, write the run directory.

Run directory contract (DESIGN.md section 6):
  config.json   the fully resolved config, versions of python/jax/jaxlib/flax/optax/mujoco, device
  metrics.csv   one row per seed per epoch (columns ``METRIC_COLUMNS``), flushed every epoch
  tb/           TensorBoard event files: each metric per seed (``name/seed_S``) and its seed mean
  summary.json  compile times, total wall time and the last epoch's eval return per seed
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import shutil
import sys
import time
from typing import Callable, Optional

import jax
import numpy as np

from ampo_jax import config as config_lib
from ampo_jax import envs
from ampo_jax.loop import SAC_METRICS, Trainer

METRIC_COLUMNS = (
    "seed", "epoch", "env_steps", "env_steps_total", "eval_return", "eval_return_std", "train_return",
    "train_episodes", *(f"sac_{m}" for m in SAC_METRICS), "epoch_time_s", "wall_time_s",
)


class RunDirError(ValueError):
    """The output folder cannot be used; one line for the user."""


def check_out_dir(path: str, overwrite: bool) -> None:
    """Refuse a non-empty folder unless ``overwrite``; never delete a folder that is not a run."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise RunDirError(f"--out {path!r} exists and is not a directory")
    if os.path.isdir(path) and os.listdir(path):
        if not overwrite:
            raise RunDirError(f"--out {path!r} exists and is not empty; pass --overwrite to replace it")
        if not os.path.exists(os.path.join(path, "config.json")):
            raise RunDirError(f"--out {path!r} is not empty and holds no config.json: not replacing a "
                              "folder that is not an ampo run")


def versions() -> dict:
    import flax
    import jaxlib
    import mujoco
    import optax

    return {
        "python": platform.python_version(), "jax": jax.__version__, "jaxlib": jaxlib.__version__,
        "flax": flax.__version__, "optax": optax.__version__, "mujoco": mujoco.__version__,
        "ampo_jax": __import__("ampo_jax").__version__,
    }


def device_info() -> dict:
    d = jax.devices()[0]
    return {"platform": d.platform, "device_kind": d.device_kind, "count": jax.device_count(),
            "host": platform.node(), "cpu_count": os.cpu_count()}


def _fmt_time(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def train(cfg: config_lib.Config, out_dir: str, *, overwrite: bool = False, command: Optional[list] = None,
          log: Callable[[str], None] = print) -> list[dict]:
    """Train ``cfg.seeds`` seeds side by side, writing the run directory; returns the metric rows."""
    check_out_dir(out_dir, overwrite)
    env = envs.make(cfg.env)
    if os.path.isdir(out_dir) and overwrite:
        shutil.rmtree(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "config.json"), "w") as f:
        json.dump({"config": config_lib.to_dict(cfg), "versions": versions(), "device": device_info(),
                   "command": command or sys.argv, "started": time.strftime("%Y-%m-%d %H:%M:%S %Z")},
                  f, indent=1)

    from tensorboardX import SummaryWriter

    lc = cfg.loop
    trainer = Trainer(cfg, env)
    t_start = time.perf_counter()
    log(f"{cfg.algo} on {cfg.env}: {cfg.seeds} seed(s) from seed {cfg.seed}, {cfg.epochs} epochs x "
        f"{lc.epoch_length} steps after {lc.init_steps} exploration steps ({cfg.preset} preset)")
    ts = trainer.start()
    jax.block_until_ready(ts)
    t_compile = time.perf_counter()
    epoch_program = trainer.epoch.lower(ts, np.int32(0)).compile()
    compile_s = time.perf_counter() - t_compile
    log(f"initial exploration done in {t_compile - t_start:.1f} s; epoch program compiled in {compile_s:.1f} s")

    rows: list[dict] = []
    writer = SummaryWriter(os.path.join(out_dir, "tb"))
    with open(os.path.join(out_dir, "metrics.csv"), "w", newline="") as f:
        out = csv.DictWriter(f, fieldnames=METRIC_COLUMNS)
        out.writeheader()
        epoch_times = []
        for e in range(cfg.epochs):
            t0 = time.perf_counter()
            ts, metrics = epoch_program(ts, np.int32(e))
            metrics = jax.device_get(metrics)
            epoch_s = time.perf_counter() - t0
            epoch_times.append(epoch_s)
            wall = time.perf_counter() - t_start
            env_steps = (e + 1) * lc.epoch_length
            for i in range(cfg.seeds):
                row = {"seed": cfg.seed + i, "epoch": e, "env_steps": env_steps,
                       "env_steps_total": int(metrics["env_steps_total"][i]),
                       "epoch_time_s": round(epoch_s, 3), "wall_time_s": round(wall, 3)}
                for name in METRIC_COLUMNS:
                    if name not in row:
                        row[name] = float(metrics[name][i])
                out.writerow(row)
                rows.append(row)
            f.flush()
            for name in METRIC_COLUMNS[4:-2]:
                values = np.asarray(metrics[name], np.float64)
                for i, v in enumerate(values):
                    if np.isfinite(v):  # train_return is NaN in an epoch where no episode ended
                        writer.add_scalar(f"{name}/seed_{cfg.seed + i}", v, env_steps)
                if np.isfinite(values).any():
                    writer.add_scalar(f"{name}/mean", np.nanmean(values), env_steps)
            writer.flush()
            ret = np.asarray(metrics["eval_return"])
            eta = np.mean(epoch_times[-5:]) * (cfg.epochs - e - 1)
            log(f"epoch {e + 1}/{cfg.epochs} | env steps {env_steps} | eval return "
                f"{ret.mean():.1f} +- {ret.std():.1f} over {cfg.seeds} seed(s) | {epoch_s:.1f} s/epoch | "
                f"ETA {_fmt_time(eta)}")
    writer.close()
    last = {str(cfg.seed + i): float(metrics["eval_return"][i]) for i in range(cfg.seeds)}
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump({"epoch_compile_s": round(compile_s, 2), "exploration_s": round(t_compile - t_start, 2),
                   "wall_time_s": round(time.perf_counter() - t_start, 2),
                   "mean_epoch_s_after_first": round(float(np.mean(epoch_times[1:])), 3) if len(epoch_times) > 1 else None,
                   "final_eval_return": last,
                   "final_eval_return_mean": float(np.mean(list(last.values()))) if last else math.nan}, f, indent=1)
    return rows
