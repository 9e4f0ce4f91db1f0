"""Where a sweep's cells run: ``ampo sweep FILE --executor local|submitit|ray``.

Every executor runs each cell that is not yet complete as one ``ampo sweep FILE --out OUT --cell
NAME`` process, the same process ``--workers`` starts: it takes the cell's lock, skips a done cell,
resumes a started one and refuses a changed config. The executors only decide where those processes
run:

- ``local``: on this machine, one after another or ``--workers N`` at a time (``run_local``);
- ``submitit``: one SLURM job array (``executor.batch()``), a job per cell, its resources from the
  sweep file's ``[cluster]`` table. A job that is preempted or reaches its time limit gets submitit's
  signal; ``CellTask.checkpoint`` stops the cell after its epoch (SIGINT, checkpointed) and returns
  the same task, which submitit requeues; the requeued ``--cell`` process resumes the cell;
- ``ray``: one Ray task per cell (``num_cpus`` / ``num_gpus`` from ``[cluster]``) on the cluster at
  ``--ray-address`` (or ``$RAY_ADDRESS``), or on a local Ray started for the sweep.

The driver waits for the cells and rewrites ``summary.csv`` / ``summary.md`` as each one finishes.
This module imports neither jax nor the engines at import time: submitit's and Ray's workers import
it to run ``CellTask`` / ``ray_cell``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Optional

from ampo_jax import exits

EXECUTORS = ("local", "submitit", "ray")
SUBMITIT_CLUSTERS = ("slurm", "local")
# [cluster] keys: (what the value must be, a check)
_NUMBER = (int, float)
CLUSTER_KEYS = {
    "gpus_per_cell": "a number >= 0",  # GPUs per cell (Ray takes fractions; SLURM whole GPUs)
    "cpus_per_cell": "a number > 0",
    "mem_gb": "a number > 0",
    "timeout_min": "an integer > 0",  # SLURM's time limit per job (a job that reaches it is requeued)
    "signal_delay_s": "an integer > 0",  # submitit: the checkpoint signal comes this long before the limit
    "partition": "a string",
    "submitit_cluster": f"one of {', '.join(SUBMITIT_CLUSTERS)}",  # default: slurm where sbatch exists, else local
}
DEFAULTS = {"gpus_per_cell": 0, "cpus_per_cell": 1, "timeout_min": 1440, "signal_delay_s": 90}
CELL_JOB_ENV = "AMPO_JAX_CELL_JOB"  # the engine's id of the job running a cell (see sweep.locks.take_lock)
RAY_RETRIES = 3  # Ray's own default for tasks: retried after a system failure, not for an exit code
OUT_SUBDIR = "submitit"  # OUT/submitit/: submitit's pickles and each job's log


class ClusterError(ValueError):
    """A bad [cluster] table, --cluster flag or executor; one line (sweep turns it into SweepError)."""


def _valid(key: str, value: Any) -> bool:
    if key in ("gpus_per_cell",):
        return isinstance(value, _NUMBER) and not isinstance(value, bool) and value >= 0
    if key in ("cpus_per_cell", "mem_gb"):
        return isinstance(value, _NUMBER) and not isinstance(value, bool) and value > 0
    if key in ("timeout_min", "signal_delay_s"):
        return isinstance(value, int) and not isinstance(value, bool) and value > 0
    if key == "partition":
        return isinstance(value, str) and bool(value)
    if key == "submitit_cluster":
        return value in SUBMITIT_CLUSTERS
    return isinstance(value, (str, int, float, bool))  # slurm_*: handed to submitit


def check_cluster(where: str, table: Any) -> dict:
    """The [cluster] table, validated: its known keys and any ``slurm_*`` extras (submitit's
    SlurmExecutor parameters, checked by name when the submitit executor is built)."""
    if not isinstance(table, dict):
        raise ClusterError(f"{where}: [cluster] must be a table, got {table!r}")
    for key, value in table.items():
        if key not in CLUSTER_KEYS and not key.startswith("slurm_"):
            raise ClusterError(f"{where}: unknown [cluster] key {key!r}; valid: {', '.join(CLUSTER_KEYS)}, "
                               "slurm_<any sbatch parameter of submitit>")
        if not _valid(key, value):
            what = CLUSTER_KEYS.get(key, "a string, number or boolean")
            raise ClusterError(f"{where}: [cluster] {key} must be {what}, got {value!r}")
    return dict(table)


def parse_cluster_flags(flags: list[str]) -> dict:
    """``--cluster KEY=VALUE`` flags as a table: VALUE is read as a TOML value (1, 2.5, true), else text."""
    import tomllib

    table = {}
    for flag in flags:
        key, sep, text = flag.partition("=")
        if not sep or not key.strip():
            raise ClusterError(f"--cluster {flag!r}: expected KEY=VALUE, e.g. gpus_per_cell=1")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        table[key.strip()] = value
    return check_cluster("--cluster", table)


def need(executor: str):
    """The engine's module, or a one-line ClusterError naming the extra that installs it."""
    if executor not in EXECUTORS:
        raise ClusterError(f"unknown executor {executor!r}; valid: {', '.join(EXECUTORS)}")
    if executor == "local":
        return None
    try:
        if executor == "ray":
            os.environ.setdefault("RAY_DEDUP_LOGS", "0")  # every cell's lines, not one per group of alike ones
            import ray
            return ray
        import submitit
        return submitit
    except ImportError:
        raise ClusterError(f"--executor {executor} needs {executor}: pip install 'ampo_jax[cluster]'") from None


def cell_args(path: str, out_dir: str, size: str, name: str, progress: str, checkpoint_every: int,
              absolute: bool = True) -> list[str]:
    """The ``ampo`` arguments that train one cell (``absolute`` paths: a job may start in another folder)."""
    where = os.path.abspath if absolute else str
    return ["sweep", where(path), "--out", where(out_dir), "--size", size, "--cell", name,
            "--progress", progress, "--checkpoint-every", str(checkpoint_every)]


def _cell_signals() -> None:
    """In the cell process before exec: no signal blocked (a Ray worker blocks SIGINT, and a child
    inherits the mask: it would never see the SIGINT that stops it), SIGINT at its default (a job
    whose driver ignores SIGINT, as a background job does, would hand that on, and the SIGINT that
    stops the cell after its epoch would be discarded; the cell's own session keeps a terminal's
    Ctrl-C away from it) and SIGUSR2 ignored (an ignored signal stays ignored across exec)."""
    signal.pthread_sigmask(signal.SIG_SETMASK, [])
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGUSR2, signal.SIG_IGN)


def start_cell(args: list[str], job: str = "") -> subprocess.Popen:
    """``python -m ampo_jax ARGS`` with this process's Python (the engine's worker's environment),
    in a session of its own (a signal to the worker's process group is not delivered twice) and with
    submitit's checkpoint signal (SIGUSR2) ignored: the worker handles it and stops the cell
    (``_cell_signals``)."""
    env = dict(os.environ)
    if job:
        env[CELL_JOB_ENV] = job
    return subprocess.Popen([sys.executable, "-m", "ampo_jax", *args], env=env, start_new_session=True,
                            preexec_fn=_cell_signals)


def _exit_code(proc: subprocess.Popen) -> Optional[int]:
    """The cell's exit code once it has exited, else None: reaped by ``os.waitpid`` itself, not by
    ``proc.poll``, whose lock the interrupted main thread may hold (``stop_cell`` runs in a signal
    handler; Popen's lock is not reentrant, so ``proc.wait()`` there could wait forever)."""
    if proc.returncode is not None:
        return proc.returncode
    try:
        pid, status = os.waitpid(proc.pid, os.WNOHANG)
    except ChildProcessError:  # reaped elsewhere, its code lost: 0, as Popen itself reports then
        return proc.returncode if proc.returncode is not None else 0
    if pid == 0:
        return None
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode


def stop_cell(proc: subprocess.Popen, wait_s: float) -> int:
    """Stop a cell process after its epoch (SIGINT: it checkpoints and exits 130); one still running
    after ``wait_s`` gets a second SIGINT (stop at once: the last complete checkpoint stays), then SIGKILL.
    Safe in a signal handler that interrupted a ``proc.poll()`` (``_exit_code``)."""
    for sig, patience in ((signal.SIGINT, wait_s), (signal.SIGINT, 10.0), (signal.SIGKILL, 30.0)):
        if _exit_code(proc) is not None:
            break
        os.kill(proc.pid, sig)
        deadline = time.monotonic() + patience
        while _exit_code(proc) is None and time.monotonic() < deadline:
            time.sleep(0.02)
    while _exit_code(proc) is None:  # after SIGKILL: only the kernel can delay it
        time.sleep(0.02)
    return proc.returncode


def wait_forwarding_sigint(proc: subprocess.Popen) -> int:
    """Wait for a cell process, passing a SIGINT (KeyboardInterrupt) of this process on to it: the
    cell stops after its epoch, checkpointed, and its exit code (130) is returned."""
    while True:
        try:  # polled: Ray's cancel (``_thread.interrupt_main``) cannot break a blocking wait
            while proc.poll() is None:
                time.sleep(0.1)
            return proc.returncode
        except KeyboardInterrupt:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)


class CellTask:
    """One cell as a submitit job: ``__call__`` runs its ``--cell`` process and returns its exit
    code. ``checkpoint`` is submitit's hook for a preempted or timed-out job: it stops the cell
    after its epoch (checkpointed) and returns this task again as a ``DelayedSubmission``, which
    submitit requeues; the requeued ``--cell`` process resumes the cell from that checkpoint."""

    def __init__(self, args: list[str], stop_wait_s: float = 60.0):
        self.args = list(args)
        self.stop_wait_s = stop_wait_s
        self._proc: Optional[subprocess.Popen] = None

    def __getstate__(self):
        return {"args": self.args, "stop_wait_s": self.stop_wait_s, "_proc": None}

    def __call__(self) -> int:
        import submitit

        job = submitit.JobEnvironment().job_id
        self._proc = start_cell(self.args, job=f"submitit:{job}")
        previous = signal.getsignal(signal.SIGINT)
        if previous is signal.SIG_IGN:
            return self._proc.wait()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            return wait_forwarding_sigint(self._proc)
        finally:
            signal.signal(signal.SIGINT, previous)

    def checkpoint(self, *args, **kwargs):
        import submitit

        if self._proc is not None:
            code = stop_cell(self._proc, self.stop_wait_s)
            print(f"ampo: cell stopped for requeue (exit {code}); the requeued job resumes it", flush=True)
        return submitit.helpers.DelayedSubmission(CellTask(self.args, self.stop_wait_s))


def ray_cell(args: list[str]) -> int:
    """One cell as a Ray task: its ``--cell`` process; ``ray.cancel`` (a KeyboardInterrupt here) is
    passed on as SIGINT, so the cell stops after its epoch, checkpointed."""
    # Ray's cancel raises KeyboardInterrupt here only where Python handles SIGINT; a worker of a driver
    # that ignores SIGINT (a background job) inherits that, and the cancel would never reach the cell
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    job = ""
    try:
        import ray

        job = f"ray:{ray.get_runtime_context().get_task_id()}"
    except Exception:  # no task id: the lock then records none
        pass
    return wait_forwarding_sigint(start_cell(args, job=job))


class _Sigint:
    """While active (main thread only), a SIGINT sets ``count`` instead of raising."""

    def __init__(self):
        self.count = 0
        self._previous = None

    def _handle(self, signum, frame):
        self.count += 1

    def __enter__(self):
        import threading

        if threading.current_thread() is threading.main_thread() and \
                signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def check_submitit(submitit, cluster: dict) -> None:
    """What only submitit can say about a [cluster] table: its ``slurm_*`` names, whole resources."""
    valid = submitit.SlurmExecutor._valid_parameters()
    for key in cluster:
        if key.startswith("slurm_") and key[len("slurm_"):] not in valid:
            raise ClusterError(f"[cluster] {key}: submitit's SLURM executor has no parameter "
                               f"{key[len('slurm_'):]!r}; valid: {', '.join(sorted(valid))}")
    for key in ("gpus_per_cell", "cpus_per_cell"):
        value = cluster.get(key, DEFAULTS[key])
        if int(value) != value:
            raise ClusterError(f"[cluster] {key} must be a whole number for submitit, got {value!r}")


def submitit_executor(submitit, out_dir: str, cluster: dict, name: str):
    """submitit's AutoExecutor for the sweep: logs and pickles in OUT/submitit/, one task and one
    node per cell, the [cluster] resources (``slurm_*`` keys passed on as they are); and the seconds
    between the checkpoint signal and the time limit."""
    check_submitit(submitit, cluster)
    params = dict(name=name, nodes=1, tasks_per_node=1,
                  gpus_per_node=int(cluster.get("gpus_per_cell", DEFAULTS["gpus_per_cell"])),
                  cpus_per_task=int(cluster.get("cpus_per_cell", DEFAULTS["cpus_per_cell"])),
                  timeout_min=cluster.get("timeout_min", DEFAULTS["timeout_min"]),
                  **{k: v for k, v in cluster.items() if k.startswith("slurm_")})
    if "mem_gb" in cluster:
        params["mem_gb"] = cluster["mem_gb"]
    if "partition" in cluster:
        params["slurm_partition"] = cluster["partition"]
    delay = cluster.get("signal_delay_s", DEFAULTS["signal_delay_s"])
    params["slurm_signal_delay_s"] = delay
    try:
        ex = submitit.AutoExecutor(folder=os.path.join(out_dir, OUT_SUBDIR), cluster=cluster.get("submitit_cluster"))
        ex.update_parameters(**params)
    except (ValueError, NameError, TypeError, RuntimeError) as err:
        raise ClusterError(f"submitit refused the [cluster] settings: {str(err).strip().splitlines()[0]}") from None
    if ex.cluster == "local":
        delay = 30  # the local executor's signal delay (not settable through AutoExecutor)
    return ex, delay


Classify = Callable[[Any, int], None]


def run_local(todo: list, args_of: Callable, workers: int, log: Callable[[str], None], on_done: Classify,
              label: Callable[[Any], str]) -> bool:
    """Each cell of ``todo`` in its own ``--cell`` process on this machine, ``workers`` at a time,
    calling ``on_done(cell, exit code)`` as each finishes. Their output is relayed line by line,
    prefixed with the cell's name; ``label(cell)`` starts the line that says a worker started. With
    more than one at once, each worker is pinned to its own share of the CPUs (``cpu_shares``): two
    processes that each size XLA's thread pool for the whole machine slow each other down
    (docs/benchmarks.md, "Sweep workers pinned to their CPUs"). A SIGINT is passed on to every running cell once
    (each stops after its epoch, checkpointed, and exits 130; one killed by the signal while it was
    still compiling counts as that too; a second SIGINT stops them at once) and no new cell starts.
    Returns whether a SIGINT came."""
    todo, running, out_lock = list(todo), {}, threading.Lock()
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
                cell = todo.pop(0)
                # its own session: a Ctrl-C reaches the driver only, which passes it on exactly once
                proc = subprocess.Popen([sys.executable, "-m", "ampo_jax", *args_of(cell)], stdout=subprocess.PIPE,
                                        stderr=subprocess.STDOUT, text=True, bufsize=1, start_new_session=True)
                slot = min(set(range(len(shares))) - {r[2] for r in running.values()}, default=None)
                if slot is not None:
                    _pin(proc.pid, shares[slot])
                relay = threading.Thread(target=_relay, args=(proc, cell.name, log, out_lock), daemon=True)
                relay.start()
                running[proc] = (cell, relay, slot)
                where = "" if slot is None else f" on CPUs {_cpu_list(shares[slot])}"
                with out_lock:
                    log(f"{label(cell)} {cell.name}: worker pid {proc.pid}{where}")
            time.sleep(0.2)
            for proc in [p for p in running if p.poll() is not None]:
                cell, relay, _ = running.pop(proc)
                relay.join()
                code = proc.returncode
                on_done(cell, exits.INTERRUPTED if interrupted and code == -signal.SIGINT else code)
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    return interrupted


def _relay(proc: subprocess.Popen, name: str, log: Callable[[str], None], lock: threading.Lock) -> None:
    for line in proc.stdout:
        with lock:
            log(f"[{name}] {line.rstrip()}")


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


def _cpu_list(cpus) -> str:
    """{0, 1, 2, 5} -> '0-2,5'."""
    cpus, runs = sorted(cpus), []
    for c in cpus:
        if runs and c == runs[-1][1] + 1:
            runs[-1][1] = c
        else:
            runs.append([c, c])
    return ",".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


def run_submitit(todo: list, args_of: Callable, out_dir: str, cluster: dict, name: str,
                 log: Callable[[str], None], on_done: Classify, poll_s: float = 2.0) -> bool:
    """Submit every cell of ``todo`` as one job array and wait for them, calling ``on_done(cell,
    exit code)`` as each finishes (-1 for a job that failed outside the cell process). A SIGINT stops
    the waiting only: the jobs keep running (on SLURM, ``scancel`` stops them; the same command
    continues the sweep). Returns whether a SIGINT stopped the waiting."""
    submitit = need("submitit")
    ex, delay = submitit_executor(submitit, out_dir, cluster, name)
    with ex.batch():
        jobs = [(cell, ex.submit(CellTask(args_of(cell), stop_wait_s=max(5.0, delay - 20.0)))) for cell in todo]
    for cell, job in jobs:
        log(f"{cell.name}: submitit job {job.job_id} ({ex.cluster}), log {job.paths.stdout}")
    pending = dict(jobs)
    with _Sigint() as sigint:
        while pending and not sigint.count:
            for cell in [c for c, j in pending.items() if j.done()]:
                job = pending.pop(cell)
                try:
                    code = job.result()
                except Exception as err:  # the job failed outside the cell process
                    log(f"{cell.name}: job {job.job_id} failed: {str(err).strip().splitlines()[-1]}")
                    code = -1
                on_done(cell, code)
            if pending:
                time.sleep(poll_s)
    if pending:
        log(f"stopped waiting; {len(pending)} job(s) keep running: {', '.join(j.job_id for j in pending.values())} "
            f"(scancel stops them; their cells resume from their last epoch when the same command runs again)")
    return bool(pending)


def run_ray(todo: list, args_of: Callable, cluster: dict, address: Optional[str],
            log: Callable[[str], None], on_done: Classify, stopped: Callable[[Any], bool]) -> bool:
    """One Ray task per cell of ``todo``, collected with ``ray.wait``; ``on_done(cell, exit code)``
    as each finishes (-1 for a task that failed outside the cell process). A SIGINT cancels every
    running task (``ray.cancel``: the task passes SIGINT on, the cell stops after its epoch,
    checkpointed) and waits until each cancelled cell's process has let go of its lock (``stopped``);
    a second SIGINT stops waiting. Returns whether a SIGINT came."""
    ray = need("ray")
    started = False
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=True)
        started = True
    try:
        options = dict(num_cpus=cluster.get("cpus_per_cell", DEFAULTS["cpus_per_cell"]),
                       num_gpus=cluster.get("gpus_per_cell", DEFAULTS["gpus_per_cell"]),
                       max_retries=RAY_RETRIES)  # a task whose worker or node dies runs again and resumes
        if "mem_gb" in cluster:
            options["memory"] = int(cluster["mem_gb"] * 2 ** 30)
        task = ray.remote(ray_cell).options(**options)
        refs = {task.remote(args_of(cell)): cell for cell in todo}
        for ref, cell in refs.items():
            log(f"{cell.name}: ray task {ref.task_id().hex()[:12]}")
        pending, cancelled, cancelled_cells = dict(refs), False, []
        with _Sigint() as sigint:
            while pending and sigint.count < 2:
                if sigint.count and not cancelled:
                    log(f"interrupted: cancelling {len(pending)} ray task(s); each cell stops after its epoch "
                        "(Ctrl-C again to stop waiting)")
                    for ref in pending:
                        ray.cancel(ref, force=False)
                    cancelled = True
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in ready:
                    cell = pending.pop(ref)
                    try:
                        code = ray.get(ref)
                    except ray.exceptions.TaskCancelledError:  # its cell may still be finishing its epoch
                        code = 130
                        cancelled_cells.append(cell)
                    except ray.exceptions.RayError as err:
                        log(f"{cell.name}: ray task failed: {str(err).strip().splitlines()[-1]}")
                        code = -1
                    on_done(cell, code)
            while sigint.count < 2 and not all(stopped(cell) for cell in cancelled_cells):
                time.sleep(0.5)
        return bool(sigint.count)
    finally:
        if started:
            ray.shutdown()
