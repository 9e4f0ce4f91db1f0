"""Where a sweep's cells run (``--executor local|submitit|ray``), Ctrl-C on the driver, requeue,
and the cell locks between processes. The engines' tests skip without the ``cluster`` extra; their
whole interrupted-and-resumed sweeps are slow tests (``make test-slow``), the local one is not.

The cells are test_sweep's two SAC cells at 40 epochs with the replay buffer held at the shared
smoke runs' 300 slots: the same programs as the shared 4-epoch runs (so the compilation cache
serves them). A smoke SAC epoch takes 0.3 s on one CPU and under 0.05 s on another, so a cell that
starts first could finish its 40 before the other logs one: the interrupt tests pause each cell
(SIGSTOP) once it has logged an epoch, interrupt, and let the cells go on only once the SIGINT
passed on to each is pending (``hold_each_cell_after_an_epoch``, ``interrupt_while_paused``)."""

import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from ampo_jax import cli, executors, exits, run, rundir, sweep
from ampo_jax.sweep import locks
from test_sweep import SWEEP, read_rows, write

for _engine in ("ray", "submitit"):  # imported at collection: their log handlers then bind to pytest's
    try:  # session streams, not to a test's capsys streams (closed after the test, then written to)
        __import__(_engine)
    except ImportError:
        pass

EPOCHS = 40
LONG = re.sub(r"^epochs = 4 .*$", f'epochs = {EPOCHS}\nset = {{"loop.replay_capacity" = 300}}', SWEEP,
              flags=re.M)
CELLS = ["inverted_pendulum-sac-seeds0-1", "inverted_pendulum-sac-seeds5-6"]
DEADLINE_S = 600


def metrics(out, name):
    with open(os.path.join(out, name, "metrics.csv")) as f:
        return f.read()


def epochs_logged(out, name) -> int:
    """Epochs in the cell's metrics.csv (2 seeds: 2 rows each), 0 before it has one."""
    path = os.path.join(out, name, "metrics.csv")
    if not os.path.exists(path):
        return 0
    with open(path) as f:
        return max(0, (len(f.read().splitlines()) - 1) // 2)


def wait_until(condition, what, proc=None):
    deadline = time.time() + DEADLINE_S
    while not condition():
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the sweep exited ({proc.returncode}) before {what}")
        if time.time() > deadline:
            pytest.fail(f"timed out waiting until {what}")
        time.sleep(0.02)


def sigint_pending(pid) -> bool:
    """Whether a SIGINT waits for the process (stopped: a signal sent to it waits until SIGCONT)."""
    with open(f"/proc/{pid}/status") as f:
        masks = [int(line.split()[1], 16) for line in f if line.startswith(("SigPnd:", "ShdPnd:"))]
    return any(mask >> (signal.SIGINT - 1) & 1 for mask in masks)


def pause(pid, paused):
    os.kill(pid, signal.SIGSTOP)
    paused.append(pid)


def interrupt_while_paused(paused, interrupt, proc=None):
    """Interrupt (``interrupt()``) while the cell processes ``paused`` are stopped, wait until the
    SIGINT passed on to each is pending, then let them go on (SIGCONT): each stops after the epoch it
    is in, however fast the CPU; none can finish between its release and its SIGINT."""
    try:
        interrupt()
        wait_until(lambda: all(sigint_pending(pid) for pid in paused), "every cell's SIGINT is pending", proc)
    finally:
        for pid in paused:
            os.kill(pid, signal.SIGCONT)


def hold_each_cell_after_an_epoch(out, interrupt, proc=None):
    """Pause each cell (SIGSTOP to its lock's process, the one training it) once it has logged an
    epoch, so none finishes its 40 while another is still starting; once every cell is paused,
    interrupt them all (``interrupt_while_paused``)."""
    paused, seen = [], set()

    def every_cell_paused():
        for name in CELLS:
            if name not in seen and epochs_logged(out, name) >= 1:
                holder = locks.read_lock(locks.lock_path(out, name))
                assert holder is not None and epochs_logged(out, name) < EPOCHS, f"{name} finished unpaused"
                pause(holder["pid"], paused)
                seen.add(name)
        return len(seen) == len(CELLS)

    try:
        wait_until(every_cell_paused, "every cell logged an epoch", proc)
    except BaseException:
        for pid in paused:
            os.kill(pid, signal.SIGCONT)
        raise
    interrupt_while_paused(paused, interrupt, proc)


def assert_resumable(out, name):
    """Stopped after an epoch, checkpointed: not complete, a checkpoint at the epochs done."""
    summary = rundir.read_summary(os.path.join(out, name))
    state, done = sweep.status(os.path.join(out, name))
    assert state == "resume" and 0 < done < EPOCHS, (name, state, done)
    assert not summary["complete"] and "--resume" in summary["stopped"]
    assert os.listdir(os.path.join(out, name, rundir.CHECKPOINT_DIR)) == [str(done)]
    assert epochs_logged(out, name) == done
    assert not os.path.exists(locks.lock_path(out, name))


@pytest.fixture(scope="module")
def long_sweep(tmp_path_factory):
    """The long sweep's file and an uninterrupted run of it (its two cells side by side)."""
    tmp = tmp_path_factory.mktemp("long")
    path, out = write(tmp, LONG), str(tmp / "uninterrupted")
    assert cli.main(["sweep", path, "--out", out, "--workers", "2"]) == 0
    for name in CELLS:
        assert rundir.read_summary(os.path.join(out, name))["sessions"] == 1
        assert epochs_logged(out, name) == EPOCHS
    return path, out


def assert_equals_uninterrupted(out, reference):
    for name in CELLS:
        summary = rundir.read_summary(os.path.join(out, name))
        assert summary["complete"] and summary["epochs_done"] == EPOCHS
        assert metrics(out, name) == metrics(reference, name)
        assert not os.path.exists(locks.lock_path(out, name))
    rows = read_rows(os.path.join(out, "summary.csv"))
    assert [r["cell"] for r in rows] == CELLS and {r["status"] for r in rows} == {"done"}
    assert {r["epochs_done"] for r in rows} == {str(EPOCHS)}
    assert open(os.path.join(out, "summary.md")).read() == open(os.path.join(reference, "summary.md")).read()


@pytest.mark.slow  # a 40-epoch sweep uninterrupted, interrupted and resumed: about 120 s from an empty cache
def test_ctrl_c_on_local_workers_stops_every_cell_checkpointed_and_the_same_command_continues(long_sweep, tmp_path):
    path, reference = long_sweep
    out = str(tmp_path / "out")
    cmd = [sys.executable, "-m", "ampo_jax", "sweep", path, "--out", out, "--workers", "2"]
    # as from a terminal: SIGINT not ignored (a test runner in the background may ignore it, and children inherit that)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        hold_each_cell_after_an_epoch(out, lambda: proc.send_signal(signal.SIGINT), proc)
        text, _ = proc.communicate(timeout=DEADLINE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == exits.INTERRUPTED, text[-3000:]
    assert "the same command resumes the sweep" in text and "failed" not in text
    for name in CELLS:
        assert f"[{name}] interrupted: stopping after the epoch in progress" in text
        assert_resumable(out, name)
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=DEADLINE_S)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    for name in CELLS:
        assert f"[{name}] [" in again.stdout and f"{name}: resuming" in again.stdout
        assert rundir.read_summary(os.path.join(out, name))["sessions"] == 2
    assert_equals_uninterrupted(out, reference)


def job_log(out, name) -> str:
    """The submitit job log (OUT/submitit/<job id>_0_log.out, appended by every attempt) of a cell."""
    folder = os.path.join(out, executors.OUT_SUBDIR)
    texts = [open(os.path.join(folder, f)).read() for f in sorted(os.listdir(folder)) if f.endswith("_0_log.out")]
    mine = [t for t in texts if f"] {name}: starting" in t]
    assert len(mine) == 1, f"{len(mine)} job logs start {name}"
    return mine[0]


@pytest.mark.slow  # a whole interrupted and resumed sweep, as the local test's, on its engine: about 60 s
def test_submitit_local_trains_the_sweep_and_a_requeued_cell_resumes(long_sweep, tmp_path):
    """Both cells as jobs of submitit's local executor; the first one is preempted mid-run: its
    job gets submitit's signal (SIGUSR2, what SLURM sends), CellTask.checkpoint stops the cell
    after its epoch and submitit requeues the job, whose ``--cell`` process resumes the cell."""
    pytest.importorskip("submitit")
    path, reference = long_sweep
    out = str(tmp_path / "out")
    lines, result = [], {}

    def drive():
        try:
            result["rows"] = sweep.run_sweep(path, out, executor="submitit", log=lines.append,
                                             cluster={"submitit_cluster": "local", "timeout_min": 30})
        except BaseException as err:  # reported by the assertions below
            result["error"] = err

    driver = threading.Thread(target=drive)
    driver.start()
    try:
        lock = locks.lock_path(out, CELLS[0])
        wait_until(lambda: epochs_logged(out, CELLS[0]) >= 1 or not driver.is_alive(), "the first cell logged an epoch")
        holder = locks.read_lock(lock)
        assert holder is not None and epochs_logged(out, CELLS[0]) < EPOCHS, "the cell finished before its preemption"
        paused = []
        pause(holder["pid"], paused)
        with open(f"/proc/{holder['pid']}/stat") as f:
            task_pid = int(f.read().rsplit(")", 1)[1].split()[1])  # the cell process's parent: submitit's task
        interrupt_while_paused(paused, lambda: os.kill(task_pid, signal.SIGUSR2))
    finally:
        driver.join(DEADLINE_S)
    assert not driver.is_alive() and "error" not in result, result.get("error")
    assert [r["cell"] for r in result["rows"]] == CELLS
    text = "\n".join(lines)
    assert all(f"{name}: submitit job" in text and f"{name}: exit 0, done" in text for name in CELLS)
    logs = {name: job_log(out, name) for name in CELLS}
    assert "cell stopped for requeue (exit 130)" in logs[CELLS[0]] and f"{CELLS[0]}: resuming" in logs[CELLS[0]]
    assert "requeue" not in logs[CELLS[1]]
    assert [rundir.read_summary(os.path.join(out, name))["sessions"] for name in CELLS] == [2, 1]
    assert_equals_uninterrupted(out, reference)


@pytest.mark.slow  # a whole interrupted and resumed sweep, as the local test's, on its engine: about 60 s
def test_ray_local_trains_the_sweep_and_ctrl_c_cancels_every_cell_checkpointed(long_sweep, tmp_path):
    """A local Ray (2 CPUs, a cell each): Ctrl-C on the driver cancels both tasks, each passes
    SIGINT on to its cell, which stops after its epoch; the same call then finishes the sweep."""
    ray = pytest.importorskip("ray")
    path, reference = long_sweep
    out = str(tmp_path / "out")
    ray.init(num_cpus=2, include_dashboard=False)
    handler = signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal
    try:
        watcher = threading.Thread(target=hold_each_cell_after_an_epoch,
                                   args=(out, lambda: os.kill(os.getpid(), signal.SIGINT)))
        watcher.start()
        lines = []
        with pytest.raises(run.Interrupted, match="stopped after their epoch"):
            sweep.run_sweep(path, out, executor="ray", log=lines.append)
        watcher.join()
        assert "cancelling 2 ray task(s)" in "\n".join(lines)
        for name in CELLS:
            assert_resumable(out, name)
        lines.clear()
        rows = sweep.run_sweep(path, out, executor="ray", log=lines.append)
    finally:
        signal.signal(signal.SIGINT, handler)
        ray.shutdown()
    assert [r["cell"] for r in rows] == CELLS
    assert all(f"{name}: exit 0, done" in "\n".join(lines) for name in CELLS)
    assert [rundir.read_summary(os.path.join(out, name))["sessions"] for name in CELLS] == [2, 2]
    assert_equals_uninterrupted(out, reference)


def test_two_processes_racing_for_one_cell_train_it_once(tmp_path):
    """Two `ampo sweep --cell` processes started together on one cell: one trains it, the other
    skips it (it is being trained, or already done), and the cell has one session."""
    path, out = write(tmp_path, SWEEP), str(tmp_path / "out")
    cmd = [sys.executable, "-m", "ampo_jax", "sweep", path, "--out", out, "--cell", CELLS[0]]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for _ in range(2)]
    texts = [p.communicate(timeout=DEADLINE_S)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], texts
    trained = [t for t in texts if f"{CELLS[0]}: starting" in t]
    skipped = [t for t in texts if f"{CELLS[0]}: being trained by pid" in t or f"{CELLS[0]}: done, skipped" in t]
    assert len(trained) == 1 and len(skipped) == 1, texts
    summary = rundir.read_summary(os.path.join(out, CELLS[0]))
    assert summary["complete"] and summary["sessions"] == 1
    assert not os.path.exists(locks.lock_path(out, CELLS[0]))


def test_a_cell_process_takes_the_sigint_that_stops_it_from_a_worker_that_ignores_or_blocks_it():
    """An engine job's cell process (``executors.start_cell``) starts with SIGINT at its default and
    unblocked, whatever its worker had (a background driver ignores SIGINT, a Ray worker blocks it): the
    SIGINT that stops the cell after its epoch must reach it. SIGUSR2 (submitit's) stays ignored."""
    def worker_then_cell():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGINT])
        executors._cell_signals()

    probe = ("import signal; print(signal.getsignal(signal.SIGINT) is signal.SIG_IGN, "
             "signal.getsignal(signal.SIGUSR2) is signal.SIG_IGN, signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, []))")
    for preexec, expected in ((worker_then_cell, "False True False"),
                              (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN), "True False False")):
        p = subprocess.run([sys.executable, "-c", probe], preexec_fn=preexec, capture_output=True, text=True, timeout=60)
        assert p.stdout.split() == expected.split(), p.stderr  # the second: the probe sees an inherited SIG_IGN


def test_a_lock_of_an_earlier_attempt_of_the_same_engine_job_is_taken_over(tmp_path, monkeypatch):
    """A requeued SLURM job (or retried Ray task) keeps its id: its own earlier attempt's lock, from
    any host, is stale; another job's lock from another host is held."""
    path = str(tmp_path / "cell.lock")
    rundir.write_json(path, dict(host="node-17", pid=4242, started="2026-12-15T00:00:00", job="submitit:99_1"))
    monkeypatch.delenv(executors.CELL_JOB_ENV, raising=False)
    assert locks.take_lock(path)["host"] == "node-17"  # outside an engine job: another host's lock holds
    monkeypatch.setenv(executors.CELL_JOB_ENV, "submitit:99_2")
    assert locks.take_lock(path)["job"] == "submitit:99_1"  # another job's: held
    monkeypatch.setenv(executors.CELL_JOB_ENV, "submitit:99_1")
    assert locks.take_lock(path) is None  # its own earlier attempt's: taken over
    assert locks.read_lock(path)["job"] == "submitit:99_1" and locks.read_lock(path)["pid"] == os.getpid()
    assert locks.take_lock(path)["pid"] == os.getpid()  # and now held by this process, even for the same job
    locks.release_lock(path)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("argv, message", [
    (["--executor", "slurm"], "unknown executor 'slurm'; valid: local, submitit, ray"),
    (["--cluster", "gpus=1"], "unknown [cluster] key 'gpus'; valid: gpus_per_cell"),
    (["--cluster", "timeout_min=0"], "[cluster] timeout_min must be an integer > 0, got 0"),
    (["--cluster", "partition"], "--cluster 'partition': expected KEY=VALUE"),
])
def test_bad_executor_or_cluster_flags_are_one_line_errors(tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    for extra in ([], ["--dry-run"]):
        with pytest.raises(SystemExit) as exit_:
            cli.main(["sweep", write(tmp_path, SWEEP), "--out", str(out), *argv, *extra])
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and message in err and len(err.strip().splitlines()) == 1
        assert not out.exists()


@pytest.mark.parametrize("table, message", [
    ("[cluster]\ngpu = 1", "unknown [cluster] key 'gpu'"),
    ("[cluster]\ncpus_per_cell = -2", "[cluster] cpus_per_cell must be a number > 0, got -2"),
    ("[cluster]\nsubmitit_cluster = \"pbs\"", "[cluster] submitit_cluster must be one of slurm, local, got 'pbs'"),
    ("cluster = 3", "[cluster] must be a table, got 3"),
])
def test_bad_cluster_tables_are_one_line_errors(tmp_path, capsys, table, message):
    text = SWEEP.replace("[[variants]]", table + "\n\n[[variants]]", 1)
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_:
        cli.main(["sweep", write(tmp_path, text), "--out", str(out)])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("engine", ["submitit", "ray"])
def test_a_missing_engine_is_a_one_line_error_and_nothing_is_written(tmp_path, capsys, monkeypatch, engine):
    monkeypatch.setitem(sys.modules, engine, None)  # `import ray` now raises ImportError
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_:
        cli.main(["sweep", write(tmp_path, SWEEP), "--out", str(out), "--executor", engine])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.strip().splitlines()) == 1
    assert f"--executor {engine} needs {engine}: pip install 'ampo_jax[cluster]'" in err
    assert not out.exists()


@pytest.mark.parametrize("argv, message", [
    (["--executor", "ray", "--workers", "2"], "--workers is for --executor local"),
    (["--executor", "submitit", "--cell", CELLS[0]], "--executor submitit does not apply to it"),
    (["--executor", "submitit", "--cluster", "slurm_acount=x"], "submitit's SLURM executor has no parameter 'acount'"),
    (["--executor", "submitit", "--cluster", "gpus_per_cell=0.5"], "gpus_per_cell must be a whole number for submitit"),
])
def test_executor_options_that_do_not_fit_are_one_line_errors(tmp_path, capsys, argv, message):
    pytest.importorskip(argv[1])
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_:
        cli.main(["sweep", write(tmp_path, SWEEP), "--out", str(out), *argv])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_the_cluster_table_and_flags_become_the_sbatch_header(tmp_path, monkeypatch):
    """[cluster] keys, with --cluster flags over them, as the SLURM job's #SBATCH lines (submitit
    renders the script; a stand-in srun on PATH is all its SLURM executor needs to be built)."""
    submitit = pytest.importorskip("submitit")
    text = SWEEP.replace("[[variants]]", '[cluster]\ngpus_per_cell = 2\ncpus_per_cell = 8\nmem_gb = 40\n'
                         'timeout_min = 240\npartition = "gpu"\nslurm_account = "proj"\n\n[[variants]]', 1)
    spec, _ = sweep.load(write(tmp_path, text))
    table = sweep.check_executor(spec, "submitit", executors.parse_cluster_flags(["timeout_min=60", "slurm_qos=high",
                                                                                  "submitit_cluster=slurm"]))
    assert table == dict(gpus_per_cell=2, cpus_per_cell=8, mem_gb=40, timeout_min=60, partition="gpu",
                         slurm_account="proj", slurm_qos="high", submitit_cluster="slurm")
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "srun").write_text("#!/bin/sh\nexit 0\n")
    (tmp_path / "bin" / "srun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{tmp_path / 'bin'}:{os.environ['PATH']}")
    ex, delay = executors.submitit_executor(submitit, str(tmp_path / "out"), table, "ampo-s")
    assert ex.cluster == "slurm" and delay == executors.DEFAULTS["signal_delay_s"] == 90
    header = {line for line in ex._executor._make_submission_file_text("CMD", "x").splitlines()
              if line.startswith("#SBATCH")}
    assert {"#SBATCH --gpus-per-node=2", "#SBATCH --cpus-per-task=8", "#SBATCH --mem=40GB", "#SBATCH --time=60",
            "#SBATCH --partition=gpu", "#SBATCH --account=proj", "#SBATCH --qos=high", "#SBATCH --nodes=1",
            "#SBATCH --ntasks-per-node=1", "#SBATCH --job-name=ampo-s", "#SBATCH --signal=USR2@90"} <= header
    assert f"#SBATCH --output={tmp_path / 'out' / 'submitit'}/%j_0_log.out" in header


def test_the_engines_workers_import_no_jax_to_run_a_cell():
    """submitit's task and Ray's worker unpickle CellTask / ray_cell from ampo_jax.executors: that
    module stays light (the cell's own process imports jax)."""
    probe = ("import sys, pickle, ampo_jax.executors as e; pickle.loads(pickle.dumps(e.CellTask(['sweep']))); "
             "print(sorted(m for m in ('jax', 'jaxlib', 'flax', 'ampo_jax.sweep', 'ampo_jax.run') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("exited", [False, True])
def test_stop_cell_returns_while_the_interrupted_thread_holds_popens_lock(exited):
    """submitit calls ``CellTask.checkpoint`` from its SIGUSR2 handler, which can interrupt the
    task's ``proc.poll()`` with Popen's (non-reentrant) wait lock held: a ``proc.wait()`` there never
    returned, and the preempted job hung with its finished cell an unreaped zombie (seen twice on
    a Zen 5 EPYC, where a smoke cell ends within a second). Here the lock is held while
    ``stop_cell`` runs, for a cell still running (it exits 130 on SIGINT) and one already exited."""
    child = ("import signal, sys, time; signal.signal(signal.SIGINT, lambda *a: sys.exit(130)); "
             "print('ready', flush=True); time.sleep(0 if sys.argv[1] == '1' else 60)")
    proc = subprocess.Popen([sys.executable, "-c", child, str(int(exited))], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    if exited:
        deadline = time.time() + 10
        while time.time() < deadline and open(f"/proc/{proc.pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z":
            time.sleep(0.01)
    result = {}
    with proc._waitpid_lock:  # as the interrupted proc.poll() holds it
        stopper = threading.Thread(target=lambda: result.update(code=executors.stop_cell(proc, 5.0)), daemon=True)
        stopper.start()
        stopper.join(15)
        assert not stopper.is_alive(), "stop_cell blocked on Popen's lock"
    assert result["code"] == (0 if exited else 130)
    assert proc.poll() == result["code"]  # the Popen agrees once the lock is free
    proc.stdout.close()
