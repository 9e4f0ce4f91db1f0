"""Checkpoint and resume: an interrupted run, resumed to the end, writes the same metrics.csv as one
that never stopped; a checkpoint from another config or other code is refused."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from ampo_jax import checkpoint, cli, loop, rundir, run
import smoke_runs

# AMPO carries the most state (model, both buffers, critic and its optimizers); epoch 0 adapts and
# the later ones do not, so a resume crosses the adaptation switch. The shared smoke run (2 seeds,
# 4 epochs): its programs are compiled once for the suite.
ARGS = [*smoke_runs.ARGS, "--algo", "ampo"]
CFG = smoke_runs.smoke_config("ampo")


text = smoke_runs.text


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    return smoke_runs.whole_run(CFG, tmp_path_factory.mktemp("ckpt"))


def test_uninterrupted_run_leaves_one_checkpoint_of_the_last_epoch(uninterrupted):
    assert os.listdir(os.path.join(uninterrupted, rundir.CHECKPOINT_DIR)) == ["4"]
    summary = rundir.read_summary(uninterrupted)
    assert summary["complete"] and summary["epochs_done"] == 4 and summary["sessions"] == 1
    assert len(text(uninterrupted).splitlines()) == 1 + 4 * 2
    assert len(text(uninterrupted, "times.csv").splitlines()) == 1 + 4


def test_a_second_run_of_the_config_in_the_process_reuses_its_programs_and_equals_the_first(uninterrupted, tmp_path):
    """``run.train`` keeps its last run's programs: the same config again lowers and compiles
    nothing (no jax lowering or XLA compile event, not even an eager op's) and writes the same
    metrics; another config or ``run.release_programs`` drops them."""
    events = []

    def listen(event, duration, **kwargs):
        if event in ("/jax/core/compile/jaxpr_to_mlir_module_duration", "/jax/core/compile/backend_compile_duration"):
            events.append((event, kwargs.get("fun_name")))

    run.train(CFG, str(tmp_path / "first"), log=lambda line: None)  # the kept run is this file's CFG now
    lines = []
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        run.train(CFG, str(tmp_path / "again"), log=lines.append)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert any("programs reused from this process's last run" in line for line in lines), lines
    assert not any("epoch program compiled" in line for line in lines)
    assert events == [], events
    assert text(str(tmp_path / "again")) == text(uninterrupted)
    kept = dict(run._kept)
    other = smoke_runs.smoke_config("ampo", seed=3)
    with pytest.raises(smoke_runs.Crash):  # stopped before its programs are traced
        run.train(other, str(tmp_path / "other"), log=smoke_runs.crash_after("ampo on"))
    assert run._kept["key"][0] == other and run._kept["trainer"] is not kept["trainer"]
    run.release_programs()
    assert run._kept == {}
    run._kept.update(kept)  # CFG's programs again, for this file's later tests


def test_checkpoint_restores_every_leaf_of_the_state(ampo_run, tmp_path):
    cfg, trainer, states, _ = ampo_run  # the shared run: CFG, driven epoch by epoch
    assert cfg == CFG
    ts = jax.device_put(states[1])  # after epoch 0: the model, both buffers and the critic are all non-trivial
    ckpt = checkpoint.Checkpointer(str(tmp_path))
    ckpt.save(1, ts, {"rows": []})
    back = ckpt.restore(1, trainer.state_shapes())
    assert jax.tree.structure(back) == jax.tree.structure(ts)
    for a, b in zip(jax.tree.leaves(ts), jax.tree.leaves(back)):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_resume_after_a_crash_between_epochs_equals_the_uninterrupted_run(uninterrupted, tmp_path):
    out = str(tmp_path / "crashed")
    with pytest.raises(smoke_runs.Crash):
        run.train(CFG, out, log=smoke_runs.crash_after("epoch 2/4"))  # epoch 2's rows are written, its checkpoint is not
    assert len(text(out).splitlines()) == 1 + 2 * 2
    assert os.listdir(os.path.join(out, rundir.CHECKPOINT_DIR)) == ["1"]
    run.train(CFG, out, resume=True, log=lambda line: None)
    assert text(out) == text(uninterrupted)
    summary = rundir.read_summary(out)
    assert summary["complete"] and summary["sessions"] == 2
    assert [int(r.split(",")[0]) for r in text(out, "times.csv").splitlines()[1:]] == [0, 1, 2, 3]


def test_sigint_mid_epoch_stops_after_that_epoch_and_resume_equals_uninterrupted(uninterrupted, tmp_path, monkeypatch):
    out = str(tmp_path / "sigint")
    device_get, sent = jax.device_get, []

    def send_sigint_while_epoch_2_runs(tree):
        if isinstance(tree, dict) and "eval_return" in tree:  # the epoch's metrics: the host waits for them
            sent.append(all(x.is_ready() for x in jax.tree.leaves(tree)))
            if len(sent) == 2:
                os.kill(os.getpid(), signal.SIGINT)
        return device_get(tree)

    monkeypatch.setattr(jax, "device_get", send_sigint_while_epoch_2_runs)
    # as in a terminal (a test runner started in the background may have SIGINT ignored, and a run
    # then leaves it ignored)
    handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(run.Interrupted, match="after epoch 2 of 4"):
            run.train(CFG, out, log=lambda line: None)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is put back
    finally:
        signal.signal(signal.SIGINT, handler)
    assert sent == [False, False]  # both epochs' programs were still running when the host waited
    assert sorted(os.listdir(os.path.join(out, rundir.CHECKPOINT_DIR))) == ["2"]
    assert len(text(out).splitlines()) == 1 + 2 * 2
    summary = rundir.read_summary(out)
    assert not summary["complete"] and "--resume" in summary["stopped"]
    monkeypatch.undo()
    assert cli.main(["train", "--resume", "--out", out]) == 0  # alone: config.json says the rest
    assert text(out) == text(uninterrupted)


def assert_live_lines(lines, epochs):
    """The progress lines of the 4-epoch MBPO smoke run with the monitoring critic: two chunks of 25
    steps per 50-step epoch, the model phase, then the real steps, of each."""
    assert len(lines) == 4 * epochs
    assert [line.split(" | ")[0:2] for line in lines[4:8]] == [
        ["  epoch 2/4: model training, rollouts, W1 critic", "env steps 50"],
        ["  epoch 2/4: env steps, SAC updates", "env steps 50"],
        ["  epoch 2/4: model training, rollouts, W1 critic", "env steps 75"],
        ["  epoch 2/4: env steps, SAC updates", "env steps 75"]]
    assert "epoch ETA" in lines[-1] and "run ETA" in lines[-1] and "run ETA" in lines[7]
    assert "ETA" not in lines[4]  # the epoch's first point: nothing to extrapolate from yet


def test_live_progress_lines_name_each_chunk_phase_the_env_steps_and_the_etas():
    """The host end of the progress callback, fed the calls a 4-epoch MBPO smoke epoch program
    makes with the monitoring critic (epoch, steps done, phase at each of its 2 chunks; the slow
    test below and tests/test_devices.py see them come from inside a compiled epoch)."""
    cfg = smoke_runs.smoke_config("mbpo", {"adapt.monitor": "true"})
    lines = []
    live = run.Progress(cfg, lines.append, every_s=0.0)
    half = cfg.loop.epoch_length // 2
    for epoch in range(cfg.epochs):
        live.start_epoch(math.nan if epoch == 0 else 1.0)  # the run's mean epoch time, from epoch 2 on
        for steps in (0, half):
            for phase in (loop.PHASE_MODEL, loop.PHASE_REAL):
                live(np.int32(epoch), np.int32(steps), np.int32(phase))
                time.sleep(0.001)  # time passes: the ETAs extrapolate from it
    assert_live_lines(lines, cfg.epochs)
    assert "epoch ETA" in lines[2] and "run ETA" not in lines[2]  # epoch 1: no mean epoch time yet
    lines.clear()
    slow = run.Progress(cfg, lines.append, every_s=3600.0)
    slow.start_epoch(1.0)
    slow(np.int32(0), np.int32(half), np.int32(loop.PHASE_MODEL))
    assert lines == []  # at most one line per every_s


@pytest.mark.slow  # its epoch program has callbacks, so it is compiled in every run (never cached): about 50 s
def test_live_progress_reports_each_chunk_phase_from_inside_the_epoch(tmp_path):
    cfg = smoke_runs.smoke_config("mbpo", {"adapt.monitor": "true"})
    lines = []
    run.train(cfg, str(tmp_path / "live"), log=lines.append, progress=True, progress_every_s=0.0)
    live = [line for line in lines if line.startswith("  epoch")]
    assert_live_lines(live, cfg.epochs)
    assert json.load(open(tmp_path / "live" / "config.json"))["progress"] is True


def test_killed_mid_epoch_then_resumed_with_the_original_arguments_equals_uninterrupted(uninterrupted, tmp_path):
    out = str(tmp_path / "killed")
    cmd = [sys.executable, "-m", "ampo_jax", "train", *ARGS, "--out", out]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics = os.path.join(out, "metrics.csv")
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if os.path.exists(metrics) and len(text(out).splitlines()) >= 1 + 2:  # epoch 1 done
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert len(text(out).splitlines()) < 1 + 4 * 2, "the run finished before it could be killed"
    assert cli.main(["train", *ARGS, "--out", out, "--resume"]) == 0
    assert text(out) == text(uninterrupted)


def test_resuming_a_complete_run_changes_nothing(uninterrupted, capsys):
    before = text(uninterrupted)
    assert cli.main(["train", "--resume", "--out", uninterrupted]) == 0
    assert "already complete" in capsys.readouterr().out
    assert text(uninterrupted) == before


def test_resume_with_another_config_is_refused(uninterrupted, capsys):
    before = text(uninterrupted)
    with pytest.raises(SystemExit) as exit_:
        cli.main(["train", *ARGS, "--set", "sac.actor_lr=1e-4", "--out", uninterrupted, "--resume"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.strip().splitlines()) == 1
    assert "another config" in err and "sac.actor_lr: 0.0003 -> 0.0001" in err
    assert text(uninterrupted) == before


def test_a_checkpoint_from_other_code_is_refused_and_not_loaded(tmp_path, monkeypatch, capsys):
    out = str(tmp_path / "old")
    with pytest.raises(smoke_runs.Crash):
        run.train(CFG, out, log=smoke_runs.crash_after("epoch 1/4"))
    before = text(out)
    monkeypatch.setattr(checkpoint, "source_hash", lambda: "0123456789abcdef")
    with pytest.raises(SystemExit) as exit_:
        cli.main(["train", "--resume", "--out", out])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "other code" in err and "source" in err and "0123456789abcdef" in err
    assert text(out) == before


@pytest.mark.parametrize("args, message", [
    (["--resume", "--overwrite"], "pass one of them"),
    (["--checkpoint-every", "-1"], "--checkpoint-every: must be >= 0, got -1"),
])
def test_bad_resume_arguments_are_one_line_errors(args, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["train", *ARGS, "--out", str(tmp_path / "x"), *args])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err and len(err.strip().splitlines()) == 1


def test_resume_of_a_folder_without_a_run_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["train", "--resume", "--out", str(tmp_path)])
    assert exit_.value.code == 2 and "no ampo run to resume" in capsys.readouterr().err
