"""The host-side services around a run's epochs (``run``): which devices its seeds go on, whether
its buffers fit in memory, the versions and device it records, the NaN guard's line, Ctrl-C that
stops after the epoch in progress, and the live progress line inside long epochs."""

from __future__ import annotations

import math
import os
import platform
import signal
import threading
import time
from typing import Callable, Optional, Sequence

import jax

from ampo_jax import config as config_lib
from ampo_jax import cost, learners, rundir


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


def check_memory(cfg: config_lib.Config, env, log: Callable[[str], None] = print, devices: int = 1,
                 points: int = 1) -> dict:
    """Print what the buffers and state take per seed and for all seeds (of all ``points`` of a
    vmapped study); refuse a run that cannot fit (over 90% of a device's memory, with the seeds split
    over ``devices`` of them, or of the host's available memory on CPU, where all devices share it),
    naming how many seeds (or a study's values) would."""
    est = cost.memory(cfg, env)
    members = cfg.seeds * points
    total = est["total"] * members
    limit, what = cost.available_memory()
    per_device = jax.devices()[0].platform != "cpu"
    seeds_here = members // devices if per_device else members
    need = est["total"] * seeds_here
    runs = f"{points} values x {cfg.seeds} seed(s)" if points > 1 else f"{cfg.seeds} seed(s)"
    mib = rundir.format_bytes
    model = "".join(f", {name} {mib(size)}" for name, size in est["buffers"].items())
    where = f" over {devices} devices: {mib(need)} per device" if devices > 1 else f": {mib(total)}"
    log(f"memory per seed: real buffer {mib(est['real_buffer'])}{model}, all state {mib(est['state'])} + "
        f"working {mib(est['working'])}; {runs}{where} of {mib(limit)} {what}")
    if need > 0.9 * limit:
        per_seed = est["total"]
        fits = max(0, int(0.9 * limit // per_seed)) * (devices if per_device else 1)
        fit = f"{fits // cfg.seeds} value(s) of {cfg.seeds} seed(s)" if points > 1 else f"{fits} seed(s)"
        raise MemoryLimitError(
            f"{runs} of {cfg.algo} on {cfg.env} need {mib(need)}{' per device' if per_device else ''} "
            f"({mib(per_seed)} per seed) but only {mib(limit)} of {what} is there; at most {fit} fit "
            f"(smaller buffers: --set {learners.get(cfg.algo).memory_hint}=..., loop.replay_capacity=...)")
    return dict(est, seeds_total=total, limit=limit)


def nonfinite_report(metrics: dict, cfg: config_lib.Config, epoch: int,
                     labels: Sequence[str] = ("",)) -> Optional[str]:
    """None if every seed's epoch is finite, else one line naming the first bad seed (and a vmapped
    study's value, ``labels``: one per point, point-major) and its phases."""
    def name(i):
        seed = f"seed {cfg.seed + i % cfg.seeds}"
        return f"{seed} of {labels[i // cfg.seeds]}" if labels[i // cfg.seeds] else seed

    members = cfg.seeds * len(labels)
    bad = {name(i): [p for p in rundir.PHASES if float(metrics[f"nonfinite_{p}"][i]) > 0] for i in range(members)}
    bad = {seed: phases for seed, phases in bad.items() if phases}
    if not bad:
        return None
    (seed, phases), *others = bad.items()
    also = f" (also {', '.join(s for s, _ in others)})" if others else ""
    kept = f"epochs 0-{epoch - 1}" if epoch else "no epochs"
    return (f"non-finite values in {seed}{also}, phase {'/'.join(phases)}, epoch {epoch}: stopped; "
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


class StopOnInterrupt:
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


class Progress:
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
        what = learners.get(self.cfg.algo).doing(self.cfg, int(phase))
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
