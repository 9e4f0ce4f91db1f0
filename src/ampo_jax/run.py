"""A training run on the host: compile once, call the epoch program, write the run directory.

Run directory contract (DESIGN.md section 6):
  config.json   the fully resolved config, versions of python/jax/jaxlib/flax/optax/mujoco, device,
                the command, and for a sweep cell its name and label (``sweep``)
  metrics.csv   one row per seed per epoch (columns ``metric_columns``), flushed every epoch: a pure
                function of the config and the code, so a resumed run's equals an uninterrupted one's
  times.csv     one row per epoch: its wall-clock seconds and the run's wall time so far
  tb/           TensorBoard event files: each metric per seed (``name/seed_S``) and its seed mean
  checkpoints/  the newest checkpoint (``checkpoint``): all seeds' training state and the rows so far
  summary.json  whether the run is complete, epochs done, compile times, total wall time, the last
                epoch's eval return per seed, and why the run stopped early if it did (``stopped``)

Before anything is written the run's memory is estimated (per seed and in all) and a run that cannot
fit is refused. After every epoch the NaN guard checks each seed's ``nonfinite_<phase>`` flags; a bad
epoch is not written as a result, the run stops with one message naming the seed, phase and epoch.
A SIGINT stops the run after the epoch in progress, checkpointed; ``train(resume=True)`` continues it.
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import shutil
import signal
import sys
import threading
import time
from typing import Callable, Optional

import jax
import numpy as np

from ampo_jax import checkpoint
from ampo_jax import config as config_lib
from ampo_jax import envs
from ampo_jax import loop
from ampo_jax.loop import ADAPT_METRICS, MODEL_METRICS, PHASES, SAC_METRICS, Trainer

METRIC_COLUMNS = (
    "seed", "epoch", "env_steps", "env_steps_total", "eval_return", "eval_return_std", "train_return",
    "train_episodes", *(f"sac_{m}" for m in SAC_METRICS),
)
_HOST_COLUMNS = ("seed", "epoch", "env_steps", "env_steps_total")
# times.csv: wall-clock per epoch, apart from metrics.csv, which is a pure function of config and code
TIME_COLUMNS = ("epoch", "env_steps", "epoch_time_s", "wall_time_s")


def metric_columns(cfg: config_lib.Config) -> tuple:
    """The columns of ``metrics.csv``: the SAC ones, then the model's for model-based algorithms.
    A value that does not exist in an epoch (no training episode ended, no h-step window of real
    data within one episode) is an empty cell."""
    extra = (MODEL_METRICS if cfg.model_based else ()) + (ADAPT_METRICS if cfg.adaptation_phase else ())
    return METRIC_COLUMNS + extra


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


class Interrupted(RuntimeError):
    """SIGINT stopped the run after a complete, checkpointed epoch; one line for the user."""


class _StopOnInterrupt:
    """While active, a first SIGINT only asks the run to stop after the epoch in progress (the epoch
    program cannot be cut, and its end is a consistent point to checkpoint); a second one raises
    KeyboardInterrupt at once, leaving the last complete checkpoint as the latest."""

    def __init__(self, log: Callable[[str], None]):
        self.log = log
        self.requested = False
        self._previous = None

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.log("interrupted: stopping after the epoch in progress and checkpointing it (Ctrl-C again to "
                 "abort at once)")

    def __enter__(self):
        # a process started with SIGINT ignored (a background job, nohup) keeps ignoring it
        if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


class _Progress:
    """The host end of the epoch's progress callback (``loop.make_train``): a line with the phase,
    the env steps and the ETA, at most every ``every_s`` seconds, so only long epochs print it."""

    def __init__(self, cfg: config_lib.Config, log: Callable[[str], None], every_s: float):
        self.cfg, self.log, self.every_s = cfg, log, every_s
        self.epoch_start = self.last = time.perf_counter()
        self.epoch_s = math.nan  # the recent epochs' mean, for the run's ETA

    def start_epoch(self, recent_epoch_s: float) -> None:
        self.epoch_start = self.last = time.perf_counter()
        self.epoch_s = recent_epoch_s

    def __call__(self, epoch, steps_done, phase) -> None:
        now = time.perf_counter()
        if now - self.last < self.every_s:
            return
        self.last = now
        epoch, steps_done = int(epoch), int(steps_done)
        length, epochs = self.cfg.loop.epoch_length, self.cfg.epochs
        critic = ", adaptation" if self.cfg.adapts else ", W1 critic" if self.cfg.adaptation_phase else ""
        what = "model training, rollouts" + critic
        what = what if int(phase) == loop.PHASE_MODEL else "env steps, SAC updates"
        done = steps_done / length
        epoch_eta = (now - self.epoch_start) * (1 - done) / done if done > 0 else math.nan
        later = self.epoch_s * (epochs - epoch - 1)
        eta = "" if math.isnan(epoch_eta) else (
            f" | epoch ETA {_fmt_time(epoch_eta)}" + ("" if math.isnan(later) else f", run ETA {_fmt_time(epoch_eta + later)}"))
        self.log(f"  epoch {epoch + 1}/{epochs}: {what} | env steps {epoch * length + steps_done}{eta}")


def wants_progress(choice: str, cfg: config_lib.Config) -> bool:
    """``--progress`` on, off, or auto: on unless the smoke preset (its epochs take a second, and a
    program with callbacks is never taken from the compilation cache)."""
    return choice == "on" or (choice == "auto" and cfg.preset != "smoke")


def _write_rows(path: str, columns, rows) -> None:
    """Replace ``path`` by a CSV of ``rows`` in one rename (resuming rewrites the rows kept so far)."""
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        out = csv.DictWriter(f, fieldnames=columns)
        out.writeheader()
        out.writerows(rows)
    os.replace(tmp, path)


def _run_meta(out_dir: str) -> dict:
    path = os.path.join(out_dir, "config.json")
    if not os.path.isfile(path):
        raise RunDirError(f"--out {out_dir!r} holds no ampo run to resume (no config.json)")
    try:
        with open(path) as f:
            return json.load(f)
    except ValueError as err:
        raise RunDirError(f"{path}: not valid JSON ({err})") from None


def load_run_config(out_dir: str) -> config_lib.Config:
    """The resolved config a run folder was started with (``config.json``)."""
    try:
        return config_lib.from_dict(_run_meta(out_dir)["config"])
    except (ValueError, KeyError, TypeError) as err:
        if isinstance(err, RunDirError):
            raise
        raise RunDirError(f"{out_dir}/config.json: not a config this version of ampo_jax can resume ({err})") from None


def read_summary(out_dir: str) -> Optional[dict]:
    path = os.path.join(out_dir, "summary.json")
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def check_resumable(cfg: config_lib.Config, out_dir: str) -> None:
    """Refuse to resume ``out_dir`` with a config other than the one it was started with."""
    stored = load_run_config(out_dir)
    if stored != cfg:
        diff = checkpoint.differences(json.loads(json.dumps(config_lib.to_dict(stored))),
                                      json.loads(json.dumps(config_lib.to_dict(cfg))))
        raise checkpoint.CheckpointError(
            f"--resume: {out_dir!r} was started with another config ({'; '.join(diff)}); resume it alone "
            "(ampo train --resume --out DIR) or with its original arguments")


def train(cfg: config_lib.Config, out_dir: str, *, overwrite: bool = False, resume: bool = False,
          checkpoint_every: int = 1, command: Optional[list] = None, sweep: Optional[dict] = None,
          progress: bool = False, progress_every_s: float = 10.0,
          log: Callable[[str], None] = print) -> list[dict]:
    """Train ``cfg.seeds`` seeds side by side, writing the run directory; returns the metric rows.

    A checkpoint is written after every ``checkpoint_every``-th epoch, the last one, and the one a
    SIGINT stopped (0: only that one). ``resume`` continues ``out_dir`` from its newest checkpoint
    (from the start if it has none). ``sweep`` (the cell's name and label) goes into config.json.
    ``progress`` prints live progress lines from inside long epochs (``_Progress``); JAX does not
    store a program with host callbacks in its persistent compilation cache, so it costs a compile.
    The callbacks may change how XLA fuses the epoch, hence float rounding, so a resumed run keeps
    the setting it was started with (in config.json) and its metrics.csv stays exact."""
    if checkpoint_every < 0:
        raise config_lib.ConfigError(f"--checkpoint-every must be >= 0, got {checkpoint_every}")
    if resume:
        check_resumable(cfg, out_dir)
        progress = bool(_run_meta(out_dir).get("progress", progress))
        summary = read_summary(out_dir)
        if summary and summary.get("complete"):
            log(f"{out_dir}: the run is already complete ({cfg.epochs} epochs); nothing to resume")
            return []
    else:
        check_out_dir(out_dir, overwrite)
    env = envs.make(cfg.env)
    memory = check_memory(cfg, env, log)
    if not resume:
        if os.path.isdir(out_dir) and overwrite:
            shutil.rmtree(out_dir)
        os.makedirs(out_dir, exist_ok=True)
        meta = {"config": config_lib.to_dict(cfg), "versions": versions(), "device": device_info(),
                "command": command or sys.argv, "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
                "progress": progress}
        with open(os.path.join(out_dir, "config.json"), "w") as f:
            json.dump(dict(meta, sweep=sweep) if sweep else meta, f, indent=1)

    from tensorboardX import SummaryWriter

    lc = cfg.loop
    live = _Progress(cfg, log, progress_every_s)
    trainer = Trainer(cfg, env, live if progress else None)
    ckpt = checkpoint.Checkpointer(out_dir)
    ident = checkpoint.identity(config_lib.to_dict(cfg))
    t_start = time.perf_counter()
    log(f"{cfg.algo} on {cfg.env}: {cfg.seeds} seed(s) from seed {cfg.seed}, {cfg.epochs} epochs x "
        f"{lc.epoch_length} steps after {lc.init_steps} exploration steps ({cfg.preset} preset)")
    latest = ckpt.latest() if resume else None
    if latest is not None:
        saved = ckpt.read_meta(latest)
        if saved["identity"] != ident:
            raise checkpoint.CheckpointError(
                f"--resume: the checkpoint in {ckpt.directory} was written by other code or libraries "
                f"({'; '.join(checkpoint.differences(saved['identity'], ident))}); it is not loaded")
        ts = ckpt.restore(latest, trainer.state_shapes())
        rows, times, done = saved["rows"], saved["times"], saved["epochs_done"]
        clock, exploration_s, sessions = saved["wall_time_s"], saved["exploration_s"], saved["sessions"] + 1
        log(f"resumed from the checkpoint after epoch {done} of {cfg.epochs}")
    else:
        if resume:
            log(f"{out_dir} has no checkpoint yet: starting the run from the beginning")
        ts = trainer.start()
        jax.block_until_ready(ts)
        rows, times, done, clock, sessions = [], [], 0, 0.0, 1
        exploration_s = time.perf_counter() - t_start
    t_compile = time.perf_counter()
    epoch_program = trainer.epoch.lower(ts, np.int32(0)).compile()
    compile_s = time.perf_counter() - t_compile
    log(f"{'state restored' if latest is not None else 'initial exploration done'} in {t_compile - t_start:.1f} s; "
        f"epoch program compiled in {compile_s:.1f} s")

    def save(epochs_done: int) -> None:
        ckpt.save(epochs_done, ts, {
            "identity": ident, "epochs_done": epochs_done, "rows": rows, "times": times,
            "wall_time_s": clock + time.perf_counter() - t_start, "exploration_s": exploration_s,
            "sessions": sessions})

    if latest is None and checkpoint_every:
        save(0)
    columns = metric_columns(cfg)
    series = [c for c in columns if c not in _HOST_COLUMNS]
    metrics_path, times_path = os.path.join(out_dir, "metrics.csv"), os.path.join(out_dir, "times.csv")
    _write_rows(metrics_path, columns, rows)
    _write_rows(times_path, TIME_COLUMNS, times)
    # a resumed run writes a new event file; TensorBoard hides the old file's points from the first
    # replayed epoch on (epochs after the checkpoint that an interrupted session had logged)
    writer = SummaryWriter(os.path.join(out_dir, "tb"), purge_step=(done + 1) * lc.epoch_length if resume else None)
    stopped = None
    metrics = None
    epoch_times = [t["epoch_time_s"] for t in times]
    with _StopOnInterrupt(log) as interrupt, open(metrics_path, "a", newline="") as f, \
            open(times_path, "a", newline="") as f_times:
        out = csv.DictWriter(f, fieldnames=columns)
        out_times = csv.DictWriter(f_times, fieldnames=TIME_COLUMNS)
        for e in range(done, cfg.epochs):
            live.start_epoch(float(np.mean(epoch_times[-5:])) if epoch_times else math.nan)
            t0 = time.perf_counter()
            ts, new_metrics = epoch_program(ts, np.int32(e))
            new_metrics = jax.device_get(new_metrics)
            epoch_s = time.perf_counter() - t0
            stopped = nonfinite_report(new_metrics, cfg, e)
            if stopped:
                break
            metrics = new_metrics
            epoch_times.append(round(epoch_s, 3))
            wall = clock + time.perf_counter() - t_start
            env_steps = (e + 1) * lc.epoch_length
            epoch_rows = []
            for i in range(cfg.seeds):
                row = {"seed": cfg.seed + i, "epoch": e, "env_steps": env_steps,
                       "env_steps_total": int(metrics["env_steps_total"][i])}
                for name in series:
                    row[name] = _cell(float(metrics[name][i]))
                epoch_rows.append(row)
            out.writerows(epoch_rows)
            rows += epoch_rows
            f.flush()
            timing = {"epoch": e, "env_steps": env_steps, "epoch_time_s": round(epoch_s, 3),
                      "wall_time_s": round(wall, 3)}
            out_times.writerow(timing)
            times.append(timing)
            f_times.flush()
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
            done = e + 1
            if interrupt.requested or done == cfg.epochs or (checkpoint_every and done % checkpoint_every == 0):
                save(done)
            if interrupt.requested:
                break
    writer.close()
    ckpt.close()
    complete = done == cfg.epochs
    interrupted = None if complete or stopped else (
        f"interrupted after epoch {done} of {cfg.epochs}; continue it with: ampo train --resume --out {out_dir}")
    last = {} if not rows else {str(r["seed"]): float(r["eval_return"]) for r in rows[-cfg.seeds:]}
    run_epochs = [t["epoch_time_s"] for t in times]
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump({"complete": complete, "epochs_done": done, "sessions": sessions,
                   "epoch_compile_s": round(compile_s, 2), "exploration_s": round(exploration_s, 2),
                   "wall_time_s": round(clock + time.perf_counter() - t_start, 2),
                   "mean_epoch_s_after_first": round(float(np.mean(run_epochs[1:])), 3) if len(run_epochs) > 1 else None,
                   "memory_bytes_per_seed": memory["total"], "memory_bytes_total": memory["seeds_total"],
                   "final_eval_return": last,
                   "final_eval_return_mean": float(np.mean(list(last.values()))) if last else None,
                   "stopped": stopped or interrupted}, f, indent=1)
    if stopped:
        raise NonFiniteError(stopped)
    if interrupted:
        raise Interrupted(interrupted)
    return rows
