"""A training run on the host: compile once, call the epoch program, write the run directory.

Run directory contract (DESIGN.md section 6):
  config.json   the fully resolved config, versions of python/jax/jaxlib/flax/optax/mujoco, device
  metrics.csv   one row per seed per epoch (columns ``METRIC_COLUMNS``), flushed every epoch
  tb/           TensorBoard event files: each metric per seed (``name/seed_S``) and its seed mean
  summary.json  compile times, total wall time, the last epoch's eval return per seed, and why the run
                stopped early if it did (``stopped``)

Before anything is written the run's memory is estimated (per seed and in all) and a run that cannot
fit is refused. After every epoch the NaN guard checks each seed's ``nonfinite_<phase>`` flags; a bad
epoch is not written as a result, the run stops with one message naming the seed, phase and epoch.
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
from ampo_jax import loop
from ampo_jax.loop import ADAPT_METRICS, MODEL_METRICS, PHASES, SAC_METRICS, Trainer

METRIC_COLUMNS = (
    "seed", "epoch", "env_steps", "env_steps_total", "eval_return", "eval_return_std", "train_return",
    "train_episodes", *(f"sac_{m}" for m in SAC_METRICS), "epoch_time_s", "wall_time_s",
)
_HOST_COLUMNS = ("seed", "epoch", "env_steps", "env_steps_total", "epoch_time_s", "wall_time_s")


def metric_columns(cfg: config_lib.Config) -> tuple:
    """The columns of ``metrics.csv``: the SAC ones, then the model's for model-based algorithms.
    A value that does not exist in an epoch (no training episode ended, no h-step window of real
    data within one episode) is an empty cell."""
    extra = (MODEL_METRICS if cfg.model_based else ()) + (ADAPT_METRICS if cfg.adaptation_phase else ())
    return METRIC_COLUMNS[:-2] + extra + METRIC_COLUMNS[-2:]


class RunDirError(ValueError):
    """The output folder cannot be used; one line for the user."""


class MemoryLimitError(ValueError):
    """The run's buffers cannot fit in the machine's memory; one line for the user."""


class NonFiniteError(RuntimeError):
    """A seed's loss, parameters or observations went non-finite; one line for the user."""


def _mib(n: float) -> str:
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def check_memory(cfg: config_lib.Config, env, log: Callable[[str], None] = print) -> dict:
    """Print what the buffers and state take per seed and for all seeds; refuse a run that cannot fit
    (over 90% of the device's memory, or of the host's available memory on CPU)."""
    est = loop.memory_estimate(cfg, env)
    total = est["total"] * cfg.seeds
    limit, what = loop.available_memory()
    model = f", model buffer {_mib(est['model_buffer'])}" if cfg.model_based else ""
    log(f"memory per seed: real buffer {_mib(est['real_buffer'])}{model}, all state {_mib(est['state'])} + "
        f"working {_mib(est['working'])}; {cfg.seeds} seed(s): {_mib(total)} of {_mib(limit)} {what}")
    if total > 0.9 * limit:
        per_seed = est["total"]
        fits = max(0, int(0.9 * limit // per_seed))
        raise MemoryLimitError(
            f"{cfg.seeds} seed(s) of {cfg.algo} on {cfg.env} need {_mib(total)} ({_mib(per_seed)} per seed) "
            f"but only {_mib(limit)} of {what} is there; at most {fits} seed(s) fit (smaller buffers: "
            f"--set mbpo.rollout_batch_size=..., loop.replay_capacity=...)")
    return dict(est, seeds_total=total, limit=limit)


def nonfinite_report(metrics: dict, cfg: config_lib.Config, epoch: int) -> Optional[str]:
    """None if every seed's epoch is finite, else one line naming the first bad seed and its phases."""
    bad = {cfg.seed + i: [p for p in PHASES if float(metrics[f"nonfinite_{p}"][i]) > 0] for i in range(cfg.seeds)}
    bad = {seed: phases for seed, phases in bad.items() if phases}
    if not bad:
        return None
    (seed, phases), *others = bad.items()
    also = f" (also seed(s) {', '.join(str(s) for s, _ in others)})" if others else ""
    kept = f"epochs 0-{epoch - 1}" if epoch else "no epochs"
    return (f"non-finite values in seed {seed}{also}, phase {'/'.join(phases)}, epoch {epoch}: stopped; "
            f"that epoch is not written, metrics.csv holds {kept}")


def _cell(value: float):
    """A metrics.csv cell: the value, or empty where it does not exist (NaN)."""
    return value if math.isfinite(value) else ""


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
    memory = check_memory(cfg, env, log)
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
    columns = metric_columns(cfg)
    series = [c for c in columns if c not in _HOST_COLUMNS]
    writer = SummaryWriter(os.path.join(out_dir, "tb"))
    stopped = None
    metrics = None
    with open(os.path.join(out_dir, "metrics.csv"), "w", newline="") as f:
        out = csv.DictWriter(f, fieldnames=columns)
        out.writeheader()
        epoch_times = []
        for e in range(cfg.epochs):
            t0 = time.perf_counter()
            ts, new_metrics = epoch_program(ts, np.int32(e))
            new_metrics = jax.device_get(new_metrics)
            epoch_s = time.perf_counter() - t0
            stopped = nonfinite_report(new_metrics, cfg, e)
            if stopped:
                break
            metrics = new_metrics
            epoch_times.append(epoch_s)
            wall = time.perf_counter() - t_start
            env_steps = (e + 1) * lc.epoch_length
            for i in range(cfg.seeds):
                row = {"seed": cfg.seed + i, "epoch": e, "env_steps": env_steps,
                       "env_steps_total": int(metrics["env_steps_total"][i]),
                       "epoch_time_s": round(epoch_s, 3), "wall_time_s": round(wall, 3)}
                for name in series:
                    row[name] = _cell(float(metrics[name][i]))
                out.writerow(row)
                rows.append(row)
            f.flush()
            for name in series:
                values = np.asarray(metrics[name], np.float64)
                for i, v in enumerate(values):
                    if np.isfinite(v):  # train_return is NaN in an epoch where no episode ended
                        writer.add_scalar(f"{name}/seed_{cfg.seed + i}", v, env_steps)
                if np.isfinite(values).any():
                    writer.add_scalar(f"{name}/mean", np.nanmean(values), env_steps)
            writer.flush()
            ret = np.asarray(metrics["eval_return"])
            eta = np.mean(epoch_times[-5:]) * (cfg.epochs - e - 1)
            model = (f" | k {int(metrics['rollout_length'][0])} | model holdout mse "
                     f"{np.mean(metrics['model_val_loss']):.4g}") if cfg.model_based else ""
            for name, shown in (("wasserstein", "W1"), ("mmd", "MMD^2")) if cfg.adaptation_phase else ():
                if np.isfinite(metrics[name]).any():  # empty after the stop epoch
                    model += f" | {shown} {np.nanmean(metrics[name]):.4g}"
            log(f"epoch {e + 1}/{cfg.epochs} | env steps {env_steps} | eval return "
                f"{ret.mean():.1f} +- {ret.std():.1f} over {cfg.seeds} seed(s){model} | {epoch_s:.1f} s/epoch | "
                f"ETA {_fmt_time(eta)}")
    writer.close()
    last = {} if metrics is None else {str(cfg.seed + i): float(metrics["eval_return"][i]) for i in range(cfg.seeds)}
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump({"epoch_compile_s": round(compile_s, 2), "exploration_s": round(t_compile - t_start, 2),
                   "wall_time_s": round(time.perf_counter() - t_start, 2),
                   "mean_epoch_s_after_first": round(float(np.mean(epoch_times[1:])), 3) if len(epoch_times) > 1 else None,
                   "memory_bytes_per_seed": memory["total"], "memory_bytes_total": memory["seeds_total"],
                   "final_eval_return": last,
                   "final_eval_return_mean": float(np.mean(list(last.values()))) if last else None,
                   "stopped": stopped}, f, indent=1)
    if stopped:
        raise NonFiniteError(stopped)
    return rows
