"""The smoke runs the fast tests share: inverted_pendulum on the "fast" env model, the smoke preset,
2 seeds, 4 epochs.

Most of ``make test``'s time is XLA compiling. A program's compile is paid once per process for a
jitted function and once per machine through the persistent compilation cache for the same program,
so every test that trains an algorithm end to end uses the one config below (whether it drives the
epochs itself through ``Trainer``, calls ``run.train`` or the CLI): each algorithm's init and
epoch programs are then compiled once for the whole suite, and the exploration and evaluation
programs (which depend only on the env, the seeds, the replay capacity and the policy's sizes) once
for every algorithm. The replay capacity is clipped to the run's length, so the number of epochs is
part of the programs' shapes: a test that needs fewer epochs runs fewer of the same 4-epoch config.

The env model is the "fast" one (Brax's model file, a tuned solver), not the default "gym": the
algorithm tests exercise the training pipeline, which treats the env as a plug-in, and the gym
model's programs take longer to compile (a smoke MBPO run's init, exploration, epoch and evaluation
programs: 64 s on gym, 39 s on fast, from an empty cache, 2-core EPYC). The gym models are checked
against MuJoCo C in tests/test_envs.py and tests/test_gym_reference.py, and tests/test_cli.py trains
SAC end to end on the default model. The tests that compare two programs of one run to float
rounding (seeds sharded over devices, a vmapped study against its separate runs) had their per-epoch
bounds measured on this model too.
"""

import os

import jax
import numpy as np

from ampo_jax import config, envs, run, rundir
from ampo_jax.trainer import Trainer

ENV, PRESET, SEEDS, EPOCHS = "inverted_pendulum", "smoke", 2, 4
ENV_MODEL = "fast"
# the same, as `ampo train` arguments (add --algo and --out)
ARGS = ["--env", ENV, "--preset", PRESET, "--seeds", str(SEEDS), "--epochs", str(EPOCHS),
        "--set", f"env_model={ENV_MODEL}"]


def smoke_config(algo: str, overrides: dict | None = None, **top) -> config.Config:
    """The shared smoke config of ``algo`` (``top``: seeds, epochs or seed, where a test needs others)."""
    return config.resolve(ENV, algo, PRESET, {"env_model": ENV_MODEL, **(overrides or {})},
                          **{"seeds": SEEDS, "epochs": EPOCHS, **top})




class SmokeRun(tuple):
    """(config, trainer, states, metrics) of ``run_epochs``; ``epoch_programs``: how many epoch
    programs the trainer had compiled when the run ended (read then: the run releases them,
    tests/conftest.py says why)."""

    epoch_programs: int


def run_epochs(algo: str, epochs: int, overrides: dict | None = None) -> SmokeRun:
    """The first ``epochs`` epochs of ``algo``'s shared smoke run, driven one at a time: the config,
    the trainer, the state (host copy) before each epoch and after the last, and each epoch's metrics
    of seed 0."""
    cfg = smoke_config(algo, overrides)
    trainer = Trainer(cfg, envs.from_config(cfg))
    ts = trainer.start()
    states, metrics = [], []
    for e in range(epochs):
        states.append(jax.tree.map(np.asarray, ts))
        ts, m = trainer.run_epoch(ts, e)
        metrics.append(jax.tree.map(lambda x: float(x[0]), m))
    states.append(jax.tree.map(np.asarray, ts))
    result = SmokeRun((cfg, trainer, states, metrics))
    result.epoch_programs = trainer.epoch_programs
    trainer.release()  # the fixtures live all session: keep their programs' memory maps from piling up
    return result


def whole_run(cfg: config.Config, folder) -> str:
    """``cfg`` trained by ``run.train`` into ``folder/whole``, uninterrupted (a resume test's reference)."""
    out = str(folder / "whole")
    run.train(cfg, out, log=lambda line: None)
    return out


def text(run_dir: str, name: str = rundir.METRICS) -> str:
    """A run folder's file, as text."""
    with open(os.path.join(run_dir, name)) as f:
        return f.read()


def crash_and_resume(cfg: config.Config, out: str) -> str:
    """``cfg`` trained into ``out``, killed right after epoch 2 of 4 is logged, then resumed to the end."""
    import pytest

    with pytest.raises(Crash):
        run.train(cfg, out, log=crash_after("epoch 2/4"))
    run.train(cfg, out, resume=True, log=lambda line: None)
    return out


def refusal(algo: str, args: list, out, capsys) -> str:
    """``ampo train`` of ``algo``'s smoke preset on inverted_pendulum with ``args``, which must exit
    with code 2 and write nothing at ``out``; returns what it printed on stderr."""
    import pytest

    from ampo_jax import cli

    with pytest.raises(SystemExit) as exit_:
        cli.main(["train", "--env", ENV, "--algo", algo, "--preset", PRESET, "--out", str(out)] + list(args))
    assert exit_.value.code == 2
    assert not out.exists()
    return capsys.readouterr().err


class Crash(Exception):
    pass


def crash_after(epoch_line):
    """A log that stops the process, as a kill would, right after ``epoch_line`` is printed."""

    def log(line):
        if line.startswith(epoch_line):
            raise Crash(line)

    return log
