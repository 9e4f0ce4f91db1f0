"""A training run on the host: compile once, call the epoch program, write the run directory.

Run directory contract (docs/usage.md, "The run folder"; its files, columns, writers and readers: ``rundir``):
  config.json   the fully resolved config, versions of python/jax/jaxlib/flax/optax/mujoco, device,
                the command, and for a sweep cell its name and label (``sweep``)
  metrics.csv   one row per seed per epoch (columns ``rundir.metric_columns``), flushed every epoch: a pure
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
from ampo_jax import algorithms, loop, memory, planner, rundir, slbo
from ampo_jax.loop import Trainer
from ampo_jax.rundir import RunDirError  # cli catches it as run.RunDirError


class MemoryLimitError(ValueError):
    """The run's buffers cannot fit in the machine's memory; one line for the user."""


class NonFiniteError(RuntimeError):
    """A seed's loss, parameters or observations went non-finite; one line for the user."""


def select_devices(choice, seeds: int, log: Callable[[str], None] = print) -> list:
    """The local devices (of the default backend) a run's seeds are sharded over. ``choice``: a
    count, over which the seeds must split evenly, or ``"all"``: every local device, or where the
    seeds do not split over them, the most devices they do split over (said in a line)."""
    local = jax.local_devices()
    try:
        n = len(local) if choice == "all" else int(choice)
    except (TypeError, ValueError):
        n = 0
    if not 1 <= n <= len(local):
        raise config_lib.ConfigError(f"--devices {choice}: this machine has {len(local)} local "
                                     f"{local[0].platform} device(s); valid: 1 to {len(local)}, or all")
    valid = [d for d in range(1, len(local) + 1) if seeds % d == 0]
    if choice == "all" and n not in valid:
        n = valid[-1]
        log(f"{seeds} seed(s) do not split evenly over the {len(local)} local devices: sharding them over "
            f"{n} (--devices picks another count)")
    if n not in valid:
        raise config_lib.ConfigError(f"--devices {choice}: {seeds} seed(s) do not split evenly over {n} "
                                     f"devices; valid --devices for {seeds} seed(s): "
                                     f"{', '.join(str(d) for d in valid)}")
    return local[:n]


def check_memory(cfg: config_lib.Config, env, log: Callable[[str], None] = print, devices: int = 1) -> dict:
    """Print what the buffers and state take per seed and for all seeds; refuse a run that cannot fit
    (over 90% of a device's memory, with the seeds split over ``devices`` of them, or of the host's
    available memory on CPU, where all devices share it)."""
    est = memory.estimate(cfg, env)
    total = est["total"] * cfg.seeds
    limit, what = memory.available()
    per_device = jax.devices()[0].platform != "cpu"
    seeds_here = cfg.seeds // devices if per_device else cfg.seeds
    need = est["total"] * seeds_here
    mib = rundir.format_bytes
    row = algorithms.get(cfg.algo)
    model = f", model buffer {mib(est['model_buffer'])}" if row.rollouts else ""
    model += f", planner buffers {mib(est['planner_buffers'])}" if row.planner else ""
    where = f" over {devices} devices: {mib(need)} per device" if devices > 1 else f": {mib(total)}"
    log(f"memory per seed: real buffer {mib(est['real_buffer'])}{model}, all state {mib(est['state'])} + "
        f"working {mib(est['working'])}; {cfg.seeds} seed(s){where} of {mib(limit)} {what}")
    if need > 0.9 * limit:
        per_seed = est["total"]
        fits = max(0, int(0.9 * limit // per_seed)) * (devices if per_device else 1)
        raise MemoryLimitError(
            f"{cfg.seeds} seed(s) of {cfg.algo} on {cfg.env} need {mib(need)}{' per device' if per_device else ''} "
            f"({mib(per_seed)} per seed) but only {mib(limit)} of {what} is there; at most {fits} seed(s) fit "
            f"(smaller buffers: --set {'planner.population=..., loop.eval_episodes' if row.planner else 'mbpo.rollout_batch_size'}"
            f"=..., loop.replay_capacity=...)")
    return dict(est, seeds_total=total, limit=limit)


def _epoch_estimate_s(cfg: config_lib.Config, env) -> float:
    """``sweep.estimate_seconds`` of one epoch of ``cfg``, without its compile."""
    from ampo_jax import sweep  # sweep imports run

    return (sweep.estimate_seconds(cfg, env.spec.obs_dim, env.spec.act_dim, 1)
            - sweep.reference.section("sweep_estimate")["compile_s"])


def planner_cost(cfg: config_lib.Config, env) -> str:
    """The planner's cost line: member forward passes and FLOPs per real step, and a rough time per
    epoch (its real steps and its evaluation episodes each plan at every step) on 2 CPU cores."""
    p = cfg.planner
    flops = planner.flops_per_step(p, cfg.model, env.spec.obs_dim, env.spec.act_dim)
    epoch_s = _epoch_estimate_s(cfg, env)
    return (f"planner: ({p.iterations} x {p.population} + 1) sequences x {p.particles} particles x {p.horizon} "
            f"steps = {planner.forward_passes(p):,} member forward passes ({flops / 1e9:.2g} GFLOP) per real step; "
            f"{cfg.loop.epoch_length} real steps and {cfg.loop.eval_episodes} eval episodes of up to "
            f"{cfg.loop.eval_max_steps} steps per epoch: about {rundir.format_duration(epoch_s)} per epoch for "
            f"{cfg.seeds} seed(s) on 2 CPU cores (a rough estimate)")


def _gflop(flops: float) -> str:
    g = flops / 1e9
    return f"{g:,.0f}" if g >= 100 else f"{g:.3g}"


def stage_cost(cfg: config_lib.Config, env) -> str:
    """SLBO's cost line: a stage's real steps, model steps, virtual rollout steps and TRPO updates,
    their FLOPs, and a rough time per stage on 2 CPU cores."""
    s, m = cfg.slbo, cfg.model
    f = slbo.flops_per_stage(s, cfg.trpo, m, env.spec.obs_dim, env.spec.act_dim)
    stage_s = _epoch_estimate_s(cfg, env)
    return (f"slbo: a stage is {cfg.loop.epoch_length:,} real steps, then {s.iterations} rounds of {s.model_steps} model "
            f"steps ({m.batch_size} windows of {m.multistep_h}) and {s.policy_updates} TRPO updates on "
            f"{s.virtual_envs} x {s.rollout_steps} virtual steps: {slbo.rollout_passes(s):,} virtual steps and "
            f"{' + '.join(_gflop(f[part]) for part in ('model', 'rollouts', 'trpo'))} GFLOP (model training, "
            f"rollouts, TRPO) per stage; about {rundir.format_duration(stage_s)} per stage for {cfg.seeds} seed(s) "
            f"on 2 CPU cores (a rough estimate)")


def nonfinite_report(metrics: dict, cfg: config_lib.Config, epoch: int) -> Optional[str]:
    """None if every seed's epoch is finite, else one line naming the first bad seed and its phases."""
    bad = {cfg.seed + i: [p for p in rundir.PHASES if float(metrics[f"nonfinite_{p}"][i]) > 0] for i in range(cfg.seeds)}
    bad = {seed: phases for seed, phases in bad.items() if phases}
    if not bad:
        return None
    (seed, phases), *others = bad.items()
    also = f" (also seed(s) {', '.join(str(s) for s, _ in others)})" if others else ""
    kept = f"epochs 0-{epoch - 1}" if epoch else "no epochs"
    return (f"non-finite values in seed {seed}{also}, phase {'/'.join(phases)}, epoch {epoch}: stopped; "
            f"that epoch is not written, metrics.csv holds {kept}")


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


def device_info(seed_devices: int = 1) -> dict:
    """The default backend's first device, how many there are, and how many the seeds are sharded over."""
    d = jax.devices()[0]
    return {"platform": d.platform, "device_kind": d.device_kind, "count": jax.device_count(),
            "seed_devices": seed_devices, "host": platform.node(), "cpu_count": os.cpu_count()}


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
        learner = algorithms.get(self.cfg.algo).learner
        if learner == "trpo":
            what = "model steps, TRPO on model rollouts" if int(phase) == loop.PHASE_MODEL else "env steps, policy + OU noise"
        else:
            planning = learner == "planner"
            what = "model training" + ("" if planning else ", rollouts") + critic
            what = what if int(phase) == loop.PHASE_MODEL else "env steps, planning" if planning else "env steps, SAC updates"
        done = steps_done / length
        epoch_eta = (now - self.epoch_start) * (1 - done) / done if done > 0 else math.nan
        later = self.epoch_s * (epochs - epoch - 1)
        eta = "" if math.isnan(epoch_eta) else (
            f" | epoch ETA {rundir.format_duration(epoch_eta)}"
            + ("" if math.isnan(later) else f", run ETA {rundir.format_duration(epoch_eta + later)}"))
        self.log(f"  epoch {epoch + 1}/{epochs}: {what} | env steps {epoch * length + steps_done}{eta}")


def wants_progress(choice: str, cfg: config_lib.Config) -> bool:
    """``--progress`` on, off, or auto: on unless the smoke preset (its epochs take a second, and a
    program with callbacks is never taken from the compilation cache)."""
    return choice == "on" or (choice == "auto" and cfg.preset != "smoke")


def load_run_config(out_dir: str) -> config_lib.Config:
    """The resolved config a run folder was started with (``config.json``)."""
    try:
        return config_lib.from_dict(rundir.read_config(out_dir)["config"])
    except (ValueError, KeyError, TypeError) as err:
        if isinstance(err, RunDirError):
            raise
        raise RunDirError(f"{out_dir}/config.json: not a config this version of ampo_jax can resume ({err})") from None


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
          progress: bool = False, progress_every_s: float = 10.0, devices="all",
          log: Callable[[str], None] = print) -> list[dict]:
    """Train ``cfg.seeds`` seeds side by side, writing the run directory; returns the metric rows.

    A checkpoint is written after every ``checkpoint_every``-th epoch, the last one, and the one a
    SIGINT stopped (0: only that one). ``resume`` continues ``out_dir`` from its newest checkpoint
    (from the start if it has none). ``sweep`` (the cell's name and label) goes into config.json.
    ``progress`` prints live progress lines from inside long epochs (``_Progress``); JAX does not
    store a program with host callbacks in its persistent compilation cache, so it costs a compile.
    The callbacks may change how XLA fuses the epoch, hence float rounding, so a resumed run keeps
    the setting it was started with (in config.json) and its metrics.csv stays exact.

    ``devices`` (``"all"`` or a count of the local devices, ``select_devices``) splits the seeds
    evenly over that many devices (``loop.Trainer``); a run may resume on another count than it started on. Its metrics
    then agree with an uninterrupted run's to float rounding only: a device's block of seeds is
    compiled as a program of its own, and XLA fuses it differently."""
    if checkpoint_every < 0:
        raise config_lib.ConfigError(f"--checkpoint-every must be >= 0, got {checkpoint_every}")
    seed_devices = select_devices(devices, cfg.seeds, log)
    if resume:
        check_resumable(cfg, out_dir)
        progress = bool(rundir.read_config(out_dir).get("progress", progress))
        summary = rundir.read_summary(out_dir)
        if summary and summary.get("complete"):
            log(f"{out_dir}: the run is already complete ({cfg.epochs} epochs); nothing to resume")
            return []
    else:
        rundir.check_out_dir(out_dir, overwrite)
    env = envs.make(cfg.env)
    mem = check_memory(cfg, env, log, len(seed_devices))
    if algorithms.get(cfg.algo).planner:
        log(planner_cost(cfg, env))
    if algorithms.get(cfg.algo).stages:
        log(stage_cost(cfg, env))
    if not resume:
        _start_run_dir(cfg, out_dir, overwrite, command, sweep, progress, len(seed_devices))
    session = _Session(cfg, env, out_dir, _Progress(cfg, log, progress_every_s), progress, seed_devices, log)
    session.begin(resume)
    if not session.restored and checkpoint_every:
        session.save(0)
    stopped = _run_epochs(session, checkpoint_every, resume)
    session.ckpt.close()
    return _finish(session, mem, stopped)


def _start_run_dir(cfg: config_lib.Config, out_dir: str, overwrite: bool, command: Optional[list],
                   sweep: Optional[dict], progress: bool, seed_devices: int) -> None:
    """A fresh run folder (the old one removed with ``overwrite``) holding its config.json."""
    if os.path.isdir(out_dir) and overwrite:
        shutil.rmtree(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    meta = {"config": config_lib.to_dict(cfg), "versions": versions(), "device": device_info(seed_devices),
            "command": command or sys.argv, "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
            "progress": progress}
    rundir.write_json(os.path.join(out_dir, rundir.CONFIG), dict(meta, sweep=sweep) if sweep else meta)


class _Session:
    """One session of a run (its start, or a resume): the compiled epoch program, the checkpointer,
    the training state of all seeds, the rows and times so far, and the clocks carried over from
    the sessions before it (in the checkpoint)."""

    def __init__(self, cfg: config_lib.Config, env, out_dir: str, live: _Progress, progress: bool,
                 devices: list, log: Callable[[str], None]):
        self.cfg, self.out_dir, self.live, self.log = cfg, out_dir, live, log
        self.trainer = Trainer(cfg, env, live if progress else None, devices)
        self.ckpt = checkpoint.Checkpointer(out_dir)
        self.ident = checkpoint.identity(config_lib.to_dict(cfg))
        self.t_start = time.perf_counter()
        self.restored = False

    def begin(self, resume: bool) -> None:
        """The state from the newest checkpoint (``resume``) or the initial exploration, then the
        epoch program compiled for it."""
        cfg, lc = self.cfg, self.cfg.loop
        n = len(self.trainer.devices)
        where = f", sharded over {n} {self.trainer.devices[0].platform} devices" if n > 1 else ""
        self.log(f"{cfg.algo} on {cfg.env}: {cfg.seeds} seed(s) from seed {cfg.seed}{where}, {cfg.epochs} epochs x "
                 f"{lc.epoch_length} steps after {lc.init_steps} exploration steps ({cfg.preset} preset)")
        latest = self.ckpt.latest() if resume else None
        if latest is not None:
            self._restore(latest)
        else:
            if resume:
                self.log(f"{self.out_dir} has no checkpoint yet: starting the run from the beginning")
            self._start()
        t_compile = time.perf_counter()
        self.epoch_program = self.trainer.compile(self.ts)
        self.compile_s = time.perf_counter() - t_compile
        self.log(f"{'state restored' if self.restored else 'initial exploration done'} in "
                 f"{t_compile - self.t_start:.1f} s; epoch program compiled in "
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
        self.rows, self.times, self.done, self.clock, self.sessions = [], [], 0, 0.0, 1
        self.exploration_s = time.perf_counter() - self.t_start

    def wall_time(self) -> float:
        """The run's wall-clock seconds so far, earlier sessions included."""
        return self.clock + time.perf_counter() - self.t_start

    def save(self, epochs_done: int) -> None:
        self.ckpt.save(epochs_done, self.ts, {
            "identity": self.ident, "epochs_done": epochs_done, "rows": self.rows, "times": self.times,
            "wall_time_s": self.wall_time(), "exploration_s": self.exploration_s, "sessions": self.sessions})


def _run_epochs(s: _Session, checkpoint_every: int, resume: bool) -> Optional[str]:
    """The epochs from ``s.done`` on, each appended to metrics.csv, times.csv and TensorBoard and
    checkpointed when due; stops early at a non-finite epoch (returns the NaN guard's line) or
    after the epoch a SIGINT interrupted."""
    from tensorboardX import SummaryWriter

    cfg, lc = s.cfg, s.cfg.loop
    columns = rundir.metric_columns(cfg.model_based, cfg.adaptation_phase, algorithms.get(cfg.algo).learner)
    series = [c for c in columns if c not in rundir.HOST_COLUMNS]
    metrics_path, times_path = os.path.join(s.out_dir, rundir.METRICS), os.path.join(s.out_dir, rundir.TIMES)
    rundir.write_csv(metrics_path, columns, s.rows)
    rundir.write_csv(times_path, rundir.TIME_COLUMNS, s.times)
    # a resumed run writes a new event file; TensorBoard hides the old file's points from the first
    # replayed epoch on (epochs after the checkpoint that an interrupted session had logged)
    writer = SummaryWriter(os.path.join(s.out_dir, rundir.TB_DIR),
                           purge_step=(s.done + 1) * lc.epoch_length if resume else None)
    stopped = None
    epoch_times = [t["epoch_time_s"] for t in s.times]
    with _StopOnInterrupt(s.log) as interrupt, rundir.CsvAppender(metrics_path, columns) as out, \
            rundir.CsvAppender(times_path, rundir.TIME_COLUMNS) as out_times:
        for e in range(s.done, cfg.epochs):
            s.live.start_epoch(float(np.mean(epoch_times[-5:])) if epoch_times else math.nan)
            t0 = time.perf_counter()
            s.ts, metrics = s.epoch_program(s.ts, np.int32(e))
            metrics = jax.device_get(metrics)
            epoch_s = time.perf_counter() - t0
            stopped = nonfinite_report(metrics, cfg, e)
            if stopped:
                break
            epoch_times.append(round(epoch_s, 3))
            wall = s.wall_time()
            env_steps = (e + 1) * lc.epoch_length
            epoch_rows = _epoch_rows(cfg, metrics, e, env_steps, series)
            out.write(epoch_rows)
            s.rows += epoch_rows
            timing = {"epoch": e, "env_steps": env_steps, "epoch_time_s": round(epoch_s, 3),
                      "wall_time_s": round(wall, 3)}
            out_times.write([timing])
            s.times.append(timing)
            _log_tensorboard(writer, cfg, metrics, series, env_steps)
            s.log(_epoch_line(cfg, metrics, e, env_steps, epoch_s, epoch_times))
            s.done = e + 1
            if interrupt.requested or s.done == cfg.epochs or (checkpoint_every and s.done % checkpoint_every == 0):
                s.save(s.done)
            if interrupt.requested:
                break
    writer.close()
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
                epoch_times: list) -> str:
    """The log line of epoch ``e``: eval return over the seeds, the model's and the critic's numbers
    for the algorithms that have them, and the ETA from the recent epochs."""
    ret = np.asarray(metrics["eval_return"])
    eta = np.mean(epoch_times[-5:]) * (cfg.epochs - e - 1)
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


def _finish(s: _Session, mem: dict, stopped: Optional[str]) -> list[dict]:
    """Write summary.json; raise ``NonFiniteError`` or ``Interrupted`` for a run that stopped early."""
    cfg, done = s.cfg, s.done
    complete = done == cfg.epochs
    interrupted = None if complete or stopped else (
        f"interrupted after epoch {done} of {cfg.epochs}; continue it with: ampo train --resume --out {s.out_dir}")
    last = {} if not s.rows else {str(r["seed"]): float(r["eval_return"]) for r in s.rows[-cfg.seeds:]}
    run_epochs = [t["epoch_time_s"] for t in s.times]
    rundir.write_json(os.path.join(s.out_dir, rundir.SUMMARY), {
        "complete": complete, "epochs_done": done, "sessions": s.sessions,
        "seed_devices": len(s.trainer.devices),  # this session's
        "epoch_compile_s": round(s.compile_s, 2), "exploration_s": round(s.exploration_s, 2),
        "wall_time_s": round(s.wall_time(), 2),
        "mean_epoch_s_after_first": round(float(np.mean(run_epochs[1:])), 3) if len(run_epochs) > 1 else None,
        "memory_bytes_per_seed": mem["total"], "memory_bytes_total": mem["seeds_total"],
        "final_eval_return": last,
        "final_eval_return_mean": float(np.mean(list(last.values()))) if last else None,
        "stopped": stopped or interrupted})
    if stopped:
        raise NonFiniteError(stopped)
    if interrupted:
        raise Interrupted(interrupted)
    return s.rows
