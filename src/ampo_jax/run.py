"""A training run on the host: compile once, call the epoch program, write the run directory.

Run directory contract (docs/usage.md, "The run folder"; its files, columns, writers and readers: ``rundir``):
  config.json   the fully resolved config, versions of python/jax/jaxlib/flax/optax/mujoco, device,
                the command, and for a sweep cell its name and label (``sweep``)
  metrics.csv   one row per seed per epoch (columns: the learner's ``columns``), flushed every epoch: a pure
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

A vmapped study (``train_study``, ``ampo_jax.study``) trains its points x seeds in one program and
writes one such run folder per point inside the study's folder, which holds the checkpoint, its own
summary.json and study.json (``rundir``); everything above holds per point, the NaN guard naming the
point and the seed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
import sys
import time
from typing import Callable, Optional, Sequence

import jax
import numpy as np

from ampo_jax import checkpoint
from ampo_jax import config as config_lib
from ampo_jax import envs
from ampo_jax import cost, learners, rundir
from ampo_jax import study as study_lib
from ampo_jax.trainer import Trainer
from ampo_jax.rundir import RunDirError  # cli catches it as run.RunDirError
from ampo_jax.runtime import (  # noqa: F401  the run's API: cli and tests call these through run
    Interrupted, MemoryLimitError, NonFiniteError, Progress, StopOnInterrupt, check_memory, device_info,
    nonfinite_report, select_devices, versions, wants_progress)



def load_run_config(out_dir: str) -> config_lib.Config:
    """The resolved config a run folder was started with (``config.json``)."""
    try:
        return config_lib.from_dict(rundir.read_config(out_dir)["config"])
    except (ValueError, KeyError, TypeError) as err:
        if isinstance(err, RunDirError):
            raise
        raise RunDirError(f"{out_dir}/config.json: not a config this version of ampo_jax can resume ({err})") from None


def load_study(out_dir: str) -> tuple[study_lib.Study, list[config_lib.Config]]:
    """The study a vmapped study's folder was started with (``study.json``) and its points' configs
    (their folders' config.json)."""
    try:
        saved = rundir.read_json(os.path.join(out_dir, rundir.STUDY))
        st = study_lib.Study.from_dict(saved["study"])
        folders = saved["points"]
    except (ValueError, KeyError, TypeError) as err:
        if isinstance(err, RunDirError):
            raise
        raise RunDirError(f"{out_dir}/{rundir.STUDY}: not a study this version of ampo_jax can resume ({err})") from None
    return st, [load_run_config(os.path.join(out_dir, folder)) for folder in folders]


def check_resumable(cfg: config_lib.Config, out_dir: str) -> None:
    """Refuse to resume ``out_dir`` with a config other than the one it was started with."""
    stored = load_run_config(out_dir)
    if stored != cfg:
        diff = checkpoint.differences(json.loads(json.dumps(config_lib.to_dict(stored))),
                                      json.loads(json.dumps(config_lib.to_dict(cfg))))
        raise checkpoint.CheckpointError(
            f"--resume: {out_dir!r} was started with another config ({'; '.join(diff)}); resume it alone "
            "(ampo train --resume --out DIR) or with its original arguments")


@dataclasses.dataclass(frozen=True)
class Part:
    """A run folder one training program writes: a plain run's, or a vmapped study's point's (its
    ``label``, e.g. ``sac.lr=1e-4``; "" for a plain run). ``sweep``: the cell's name and label."""

    cfg: config_lib.Config
    out_dir: str
    label: str = ""
    sweep: Optional[dict] = None


def train(cfg: config_lib.Config, out_dir: str, *, overwrite: bool = False, resume: bool = False,
          checkpoint_every: int = 1, command: Optional[list] = None, sweep: Optional[dict] = None,
          progress: bool = False, progress_every_s: float = 10.0, devices="all",
          log: Callable[[str], None] = print) -> list[dict]:
    """Train ``cfg.seeds`` seeds side by side, writing the run directory; returns the metric rows.

    A checkpoint is written after every ``checkpoint_every``-th epoch, the last one, and the one a
    SIGINT stopped (0: only that one). ``resume`` continues ``out_dir`` from its newest checkpoint
    (from the start if it has none). ``sweep`` (the cell's name and label) goes into config.json.
    ``progress`` prints live progress lines from inside long epochs (``runtime.Progress``); JAX does not
    store a program with host callbacks in its persistent compilation cache, so it costs a compile.
    The callbacks may change how XLA fuses the epoch, hence float rounding, so a resumed run keeps
    the setting it was started with (in config.json) and its metrics.csv stays exact.

    ``devices`` (``"all"`` or a count of the local devices, ``select_devices``) splits the seeds
    evenly over that many devices (``Trainer``); a run may resume on another count than it started on. Its metrics
    then agree with an uninterrupted run's to float rounding only: a device's block of seeds is
    compiled as a program of its own, and XLA fuses it differently."""
    return _train([Part(cfg, out_dir, sweep=sweep)], None, overwrite=overwrite, resume=resume,
                  checkpoint_every=checkpoint_every, command=command, progress=progress,
                  progress_every_s=progress_every_s, devices=devices, log=log)[0]


def train_study(st: study_lib.Study, configs: Sequence[config_lib.Config], out_dir: str, *,
                sweeps: Optional[Sequence[dict]] = None, **kwargs) -> list[list[dict]]:
    """Train a vmapped study's points (``configs``, one per point of ``st``, from
    ``study.resolve``) x their seeds in one program; returns each point's metric rows.

    ``out_dir`` is the study's folder: ``study.json`` (the study and its points' folders),
    ``summary.json`` (the program's: complete, epochs done, compile times), ``checkpoints/`` (every
    member's state), and one ordinary run folder per point, ``OUT/<label>/``, as a separate run of that
    point's config would write it (its times.csv holds the whole program's epoch times). ``sweeps``:
    each point's sweep cell. The other arguments are ``train``'s; a resume needs the same study."""
    labels = st.labels()
    parts = [Part(cfg, os.path.join(out_dir, rundir.folder_name(label)), label, sweeps[i] if sweeps else None)
             for i, (cfg, label) in enumerate(zip(configs, labels))]
    return _train(parts, st, out_dir=out_dir, **kwargs)


def _train(parts: list[Part], st: Optional[study_lib.Study], *, out_dir: Optional[str] = None,
           overwrite: bool = False, resume: bool = False, checkpoint_every: int = 1,
           command: Optional[list] = None, progress: bool = False, progress_every_s: float = 10.0,
           devices="all", log: Callable[[str], None] = print) -> list[list[dict]]:
    """``train`` of one part, or ``train_study`` of its points (``st``) into ``out_dir``."""
    if checkpoint_every < 0:
        raise config_lib.ConfigError(f"--checkpoint-every must be >= 0, got {checkpoint_every}")
    cfg = parts[0].cfg
    home = out_dir or parts[0].out_dir  # the checkpoint's and, for a study, study.json's and summary.json's folder
    seed_devices = select_devices(devices, cfg.seeds * len(parts), log)
    if resume:
        if st is not None:
            _check_study_resumable(st, home)
        for part in parts:
            check_resumable(part.cfg, part.out_dir)
        progress = bool(rundir.read_config(parts[0].out_dir).get("progress", progress))
        summary = rundir.read_summary(home)
        if summary and summary.get("complete"):
            log(f"{home}: the run is already complete ({cfg.epochs} epochs); nothing to resume")
            return [[] for _ in parts]
    else:
        rundir.check_out_dir(home, overwrite)
    env = envs.from_config(cfg)
    mem = check_memory(cfg, env, log, len(seed_devices), len(parts))
    line = cost.cost_line(cfg, env)
    if line:
        log(line)
    if not resume:
        if os.path.isdir(home) and overwrite:
            shutil.rmtree(home)
        meta = _run_meta(command, progress, len(seed_devices))
        if st is not None:
            os.makedirs(home, exist_ok=True)
            rundir.write_json(os.path.join(home, rundir.STUDY), dict(
                meta, study=st.to_dict(), labels=[p.label for p in parts],
                points=[os.path.relpath(p.out_dir, home) for p in parts]))
        for part in parts:
            _start_run_dir(part, meta, home if st is not None else None, len(parts))
    session = _Session(parts, st, home, env, Progress(cfg, log, progress_every_s), progress, seed_devices, log)
    session.begin(resume)
    if not session.restored and checkpoint_every:
        session.save(0)
    stopped = _run_epochs(session, checkpoint_every, resume)
    session.ckpt.close()
    return _finish(session, mem, stopped)


def _check_study_resumable(st: study_lib.Study, out_dir: str) -> None:
    """Refuse to resume a study's folder with another study."""
    stored, _ = load_study(out_dir)
    if stored != st:
        raise checkpoint.CheckpointError(
            f"--resume: {out_dir!r} was started with another study ({stored.to_dict()}); resume it alone "
            "(ampo train --resume --out DIR) or with its original arguments")


def _run_meta(command: Optional[list], progress: bool, seed_devices: int) -> dict:
    """config.json's (and study.json's) fields but the config: versions, device, command, start."""
    return {"versions": versions(), "device": device_info(seed_devices), "command": command or sys.argv,
            "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "progress": progress}


def _start_run_dir(part: Part, meta: dict, study_dir: Optional[str], points: int) -> None:
    """A fresh run folder holding its config.json (a study's point's: with the study's folder, its
    label and its values)."""
    os.makedirs(part.out_dir, exist_ok=True)
    meta = dict(config=config_lib.to_dict(part.cfg), **meta)
    if study_dir is not None:
        meta["study"] = {"dir": os.path.relpath(study_dir, part.out_dir), "label": part.label, "points": points}
    rundir.write_json(os.path.join(part.out_dir, rundir.CONFIG), dict(meta, sweep=part.sweep) if part.sweep else meta)


# The programs of this process's last run, for the next run of the same config on the same devices
# in this process (a resume after a crash, a notebook's second run, a test's reference run): it
# reuses them instead of tracing its functions and loading its programs again (about 15 s for a
# smoke run of AMPO; an XLA compile if the persistent cache is off). Only the last run's: every
# XLA:CPU program holds thousands of memory maps (docs/troubleshooting.md). A study's programs and
# those of a run with live progress (its callback is the run's own) are not kept.
_kept: dict = {}


def release_programs() -> None:
    """Drop the compiled programs ``train`` keeps from this process's last run."""
    _kept.clear()


def _trainer(cfg: config_lib.Config, env, live: "Progress", progress: bool, devices: list,
             values: Optional[dict]) -> Trainer:
    """The run's trainer, with the epoch programs it compiled (``Trainer.program``): the last run's
    if it had this config and these devices (``_kept``), else a new one (kept unless a study's or
    with live progress)."""
    key = (cfg, tuple(devices))
    keep = values is None and not progress
    if keep and _kept.get("key") == key:
        return _kept["trainer"]
    _kept.clear()
    trainer = Trainer(cfg, env, live if progress else None, devices, values)
    if keep:
        _kept.update(key=key, trainer=trainer)
    return trainer


class _Session:
    """One session of a run (its start, or a resume): the compiled epoch program, the checkpointer,
    the training state of all seeds (of every point of a study), the rows (per part) and times so
    far, and the clocks carried over from the sessions before it (in the checkpoint)."""

    def __init__(self, parts: list[Part], st: Optional[study_lib.Study], home: str, env, live: Progress,
                 progress: bool, devices: list, log: Callable[[str], None]):
        self.parts, self.study, self.home, self.live, self.log = parts, st, home, live, log
        self.cfg = cfg = parts[0].cfg
        values = study_lib.member_values([p.cfg for p in parts], st.fields, cfg.seeds) if st else None
        self.trainer = _trainer(cfg, env, live, progress, devices, values)
        self.ckpt = checkpoint.Checkpointer(home)
        configs = [config_lib.to_dict(p.cfg) for p in parts]
        self.ident = checkpoint.identity(configs[0] if st is None else {"study": st.to_dict(), "configs": configs})
        self.t_start = time.perf_counter()
        self.restored = False

    def begin(self, resume: bool) -> None:
        """The state from the newest checkpoint (``resume``) or the initial exploration, then the
        epoch program compiled for it."""
        cfg, lc = self.cfg, self.cfg.loop
        n = len(self.trainer.devices)
        where = f", sharded over {n} {self.trainer.devices[0].platform} devices" if n > 1 else ""
        values = f" x {len(self.parts)} values of {', '.join(self.study.keys)} ({self.study.mode})" if self.study else ""
        self.log(f"{cfg.algo} on {cfg.env}: {cfg.seeds} seed(s) from seed {cfg.seed}{values}{where}, {cfg.epochs} "
                 f"epochs x {lc.epoch_length} steps after {lc.init_steps} exploration steps ({cfg.preset} preset)")
        latest = self.ckpt.latest() if resume else None
        if latest is not None:
            self._restore(latest)
        else:
            if resume:
                self.log(f"{self.home} has no checkpoint yet: starting the run from the beginning")
            self._start()
        t_compile = time.perf_counter()
        compiled = self.trainer.epoch_programs
        self.epoch_program = self.trainer.program(self.ts)
        reused = self.trainer.epoch_programs == compiled
        self.compile_s = time.perf_counter() - t_compile
        done = f"{'state restored' if self.restored else 'initial exploration done'} in {t_compile - self.t_start:.1f} s"
        if reused:
            self.log(f"{done}; epoch and evaluation programs reused from this process's last run of this config")
        else:
            self.log(f"{done}; epoch program compiled in "
                     f"{self.epoch_program.lower_s + self.epoch_program.compile_s:.1f} s, its evaluation in "
                     f"{self.epoch_program.evaluate_compile_s:.1f} s")

    def _restore(self, latest: int) -> None:
        saved = self.ckpt.read_meta(latest)
        if saved["identity"] != self.ident:
            raise checkpoint.CheckpointError(
                f"--resume: the checkpoint in {self.ckpt.directory} was written by other code or libraries "
                f"({'; '.join(checkpoint.differences(saved['identity'], self.ident))}); it is not loaded")
        self.ts = self.ckpt.restore(latest, self.trainer.state_shapes())
        self.rows, self.times, self.done = saved["rows"], saved["times"], saved["epochs_done"]
        self.clock, self.exploration_s = saved["wall_time_s"], saved["exploration_s"]
        self.sessions = saved["sessions"] + 1
        self.restored = True
        self.log(f"resumed from the checkpoint after epoch {self.done} of {self.cfg.epochs}")

    def _start(self) -> None:
        self.ts = self.trainer.start()
        jax.block_until_ready(self.ts)
        self.rows, self.times, self.done, self.clock, self.sessions = [[] for _ in self.parts], [], 0, 0.0, 1
        self.exploration_s = time.perf_counter() - self.t_start

    def wall_time(self) -> float:
        """The run's wall-clock seconds so far, earlier sessions included."""
        return self.clock + time.perf_counter() - self.t_start

    def save(self, epochs_done: int) -> None:
        self.ckpt.save(epochs_done, self.ts, {
            "identity": self.ident, "epochs_done": epochs_done, "rows": self.rows, "times": self.times,
            "wall_time_s": self.wall_time(), "exploration_s": self.exploration_s, "sessions": self.sessions})


def _part_metrics(metrics: dict, i: int, seeds: int) -> dict:
    """The metrics of part ``i``'s seeds (its block of the member axis)."""
    return {name: values[i * seeds:(i + 1) * seeds] for name, values in metrics.items()}


def _run_epochs(s: _Session, checkpoint_every: int, resume: bool) -> Optional[str]:
    """The epochs from ``s.done`` on, each appended to every part's metrics.csv, times.csv and
    TensorBoard and checkpointed when due; stops early at a non-finite epoch (returns the NaN
    guard's line) or after the epoch a SIGINT interrupted."""
    from tensorboardX import SummaryWriter

    cfg, lc = s.cfg, s.cfg.loop
    columns = learners.get(cfg.algo).columns(cfg)
    series = [c for c in columns if c not in rundir.HOST_COLUMNS]
    labels = [p.label for p in s.parts]
    stopped = None
    epoch_times = [t["epoch_time_s"] for t in s.times]
    with contextlib.ExitStack() as stack:
        interrupt = stack.enter_context(StopOnInterrupt(s.log))
        outs, out_times, writers = [], [], []
        for part, rows in zip(s.parts, s.rows):
            metrics_path = os.path.join(part.out_dir, rundir.METRICS)
            times_path = os.path.join(part.out_dir, rundir.TIMES)
            rundir.write_csv(metrics_path, columns, rows)
            rundir.write_csv(times_path, rundir.TIME_COLUMNS, s.times)
            outs.append(stack.enter_context(rundir.CsvAppender(metrics_path, columns)))
            out_times.append(stack.enter_context(rundir.CsvAppender(times_path, rundir.TIME_COLUMNS)))
            # a resumed run writes a new event file; TensorBoard hides the old file's points from the
            # first replayed epoch on (epochs after the checkpoint that an interrupted session had logged)
            writers.append(SummaryWriter(os.path.join(part.out_dir, rundir.TB_DIR),
                                         purge_step=(s.done + 1) * lc.epoch_length if resume else None))
            stack.callback(writers[-1].close)
        for e in range(s.done, cfg.epochs):
            s.live.start_epoch(float(np.mean(epoch_times[-5:])) if epoch_times else math.nan)
            t0 = time.perf_counter()
            s.ts, metrics = s.epoch_program(s.ts, np.int32(e))
            metrics = jax.device_get(metrics)
            epoch_s = time.perf_counter() - t0
            stopped = nonfinite_report(metrics, cfg, e, labels)
            if stopped:
                break
            epoch_times.append(round(epoch_s, 3))
            wall = s.wall_time()
            env_steps = (e + 1) * lc.epoch_length
            timing = {"epoch": e, "env_steps": env_steps, "epoch_time_s": round(epoch_s, 3),
                      "wall_time_s": round(wall, 3)}
            for i, (out, out_t, writer) in enumerate(zip(outs, out_times, writers)):
                part_metrics = _part_metrics(metrics, i, cfg.seeds)
                epoch_rows = _epoch_rows(cfg, part_metrics, e, env_steps, series)
                out.write(epoch_rows)
                s.rows[i] += epoch_rows
                out_t.write([timing])
                _log_tensorboard(writer, cfg, part_metrics, series, env_steps)
            s.times.append(timing)
            s.log(_epoch_line(cfg, metrics, e, env_steps, epoch_s, epoch_times, labels))
            s.done = e + 1
            if interrupt.requested or s.done == cfg.epochs or (checkpoint_every and s.done % checkpoint_every == 0):
                s.save(s.done)
            if interrupt.requested:
                break
    return stopped


def _epoch_rows(cfg: config_lib.Config, metrics: dict, epoch: int, env_steps: int, series: list) -> list[dict]:
    """metrics.csv's rows of one epoch, one per seed."""
    rows = []
    for i in range(cfg.seeds):
        row = {"seed": cfg.seed + i, "epoch": epoch, "env_steps": env_steps,
               "env_steps_total": int(metrics["env_steps_total"][i])}
        for name in series:
            row[name] = rundir.cell(float(metrics[name][i]))
        rows.append(row)
    return rows


def _log_tensorboard(writer, cfg: config_lib.Config, metrics: dict, series: list, env_steps: int) -> None:
    """Each metric of one epoch per seed (``name/seed_S``) and its mean over the seeds that have it."""
    for name in series:
        values = np.asarray(metrics[name], np.float64)
        for i, v in enumerate(values):
            if np.isfinite(v):  # train_return is NaN in an epoch where no episode ended
                writer.add_scalar(f"{name}/seed_{cfg.seed + i}", v, env_steps)
        if np.isfinite(values).any():
            writer.add_scalar(f"{name}/mean", np.nanmean(values), env_steps)
    writer.flush()


def _epoch_line(cfg: config_lib.Config, metrics: dict, e: int, env_steps: int, epoch_s: float,
                epoch_times: list, labels: Sequence[str] = ("",)) -> str:
    """The log line of epoch ``e``: eval return over the seeds, the model's and the critic's numbers
    for the algorithms that have them, and the ETA from the recent epochs; for a vmapped study
    (``labels``) each point's eval return instead."""
    ret = np.asarray(metrics["eval_return"])
    eta = np.mean(epoch_times[-5:]) * (cfg.epochs - e - 1)
    if len(labels) > 1 or labels[0]:
        per_point = ret.reshape(len(labels), -1)
        points = "; ".join(f"{label} {r.mean():.1f} +- {r.std():.1f}" for label, r in zip(labels, per_point))
        return (f"epoch {e + 1}/{cfg.epochs} | env steps {env_steps} | eval return over {cfg.seeds} seed(s): {points} | "
                f"{epoch_s:.1f} s/epoch | ETA {rundir.format_duration(eta)}")
    model = f" | model holdout mse {np.mean(metrics['model_val_loss']):.4g}" if cfg.model_based else ""
    if "rollout_length" in metrics:
        model = f" | k {int(metrics['rollout_length'][0])}" + model
    if "plan_return" in metrics:
        model += f" | planned return {np.mean(metrics['plan_return']):.4g}"
    for name, shown in (("wasserstein", "W1"), ("mmd", "MMD^2")) if cfg.adaptation_phase else ():
        if np.isfinite(metrics[name]).any():  # empty after the stop epoch
            model += f" | {shown} {np.nanmean(metrics[name]):.4g}"
    return (f"epoch {e + 1}/{cfg.epochs} | env steps {env_steps} | eval return "
            f"{ret.mean():.1f} +- {ret.std():.1f} over {cfg.seeds} seed(s){model} | {epoch_s:.1f} s/epoch | "
            f"ETA {rundir.format_duration(eta)}")


def _finish(s: _Session, mem: dict, stopped: Optional[str]) -> list[list[dict]]:
    """Write each part's summary.json (and a study's own, in its folder); raise ``NonFiniteError``
    or ``Interrupted`` for a run that stopped early."""
    cfg, done = s.cfg, s.done
    complete = done == cfg.epochs
    interrupted = None if complete or stopped else (
        f"interrupted after epoch {done} of {cfg.epochs}; continue it with: ampo train --resume --out {s.home}")
    run_epochs = [t["epoch_time_s"] for t in s.times]
    program = {
        "complete": complete, "epochs_done": done, "sessions": s.sessions,
        "seed_devices": len(s.trainer.devices),  # this session's
        "epoch_compile_s": round(s.compile_s, 2), "exploration_s": round(s.exploration_s, 2),
        "wall_time_s": round(s.wall_time(), 2),
        "mean_epoch_s_after_first": round(float(np.mean(run_epochs[1:])), 3) if len(run_epochs) > 1 else None}
    finals = []
    for part, rows in zip(s.parts, s.rows):
        last = {} if not rows else {str(r["seed"]): float(r["eval_return"]) for r in rows[-cfg.seeds:]}
        finals.append(float(np.mean(list(last.values()))) if last else None)
        rundir.write_json(os.path.join(part.out_dir, rundir.SUMMARY), dict(
            program, memory_bytes_per_seed=mem["total"], memory_bytes_total=mem["seeds_total"],
            final_eval_return=last, final_eval_return_mean=finals[-1], stopped=stopped or interrupted,
            **({"study_points": len(s.parts)} if s.study else {})))
    if s.study is not None:
        rundir.write_json(os.path.join(s.home, rundir.SUMMARY), dict(
            program, points=len(s.parts), memory_bytes_total=mem["seeds_total"],
            final_eval_return_mean={p.label: f for p, f in zip(s.parts, finals)}, stopped=stopped or interrupted))
    if stopped:
        raise NonFiniteError(stopped)
    if interrupted:
        raise Interrupted(interrupted)
    return s.rows
