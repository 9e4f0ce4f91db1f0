"""Vmapped studies (``ampo train --vmap``, ``run.train_study``): several values of a scalar setting
trained in one compiled program, on the seeds' vmapped axis.

The study trained here is AMPO's smoke run (on the "fast" env model, where the bounds below were
measured) over adapt.stop_epoch = 0, 1: point 0 (the smoke default, 0) is the shared smoke run's
program (tests/smoke_runs.py; test_devices.py's unsharded run's too), so its separate run is
compiled once for the suite; point 1 adapts in epochs 0 and 1, point 0 in epoch 0 only, so epoch 1
runs the adaptation's loop for some members and not others (the per-member predicate of
``learners.dyna.adaptation_switch``).

A point of the study equals its separate run (``run.train`` of the point's config) to float rounding
only, not bit for bit: the study compiles a batch of 4 members where a separate run has 2, which XLA
fuses differently, and a studied field is an array in the program where a separate run has a Python
constant. Training amplifies the rounding from epoch to epoch. Measured on this smoke study on the
"fast" env model (2 CPU cores, jax 0.10.2), the largest difference of a point's metric from its
separate run's, over both points and seeds (relative; eval_return: in steps, of at most 50):

  epoch                                              0         1         2         3
  SAC and model losses (LOSSES)                  1.5e-7    9.0e-5    2.0e-3    5.9e-2
  adaptation metrics (ADAPT) where finite        6.3e-5    3.2e-4      -         -     (MMD^2; the others <= 1.6e-5)
  eval_return                                    equal     equal     0.5       3

so the test asserts the losses within 1e-5 in epoch 0, 1e-3 in epoch 1, 2e-2 in epoch 2 and 0.25 in
epoch 3 (4 to 60 times what was seen: another CPU or XLA rounds differently, and the later epochs
amplify that); the adaptation metrics within 1e-3 (MMD^2, a difference of near-equal kernel means, also
within 1e-4 absolute; seen: 1.4e-5) and NaN in the very same cells (after a point's stop epoch); the
eval returns equal in epoch 0 and within 1 and 3 steps in epochs 1 and 2. Epoch 3's eval returns are
not compared: a return counts the steps an episode survives, so once the policies differ in the 4th
digit an episode can end anywhere (the same study of MBPO over sac.lr = 3e-4, 1e-3: losses 2.2e-7,
1.3e-5, 3.0e-4, 1.7e-2 in epochs 0 to 3, eval returns equal up to epoch 2, then 50 against 32.5).
Counts only control flow decides (the rows, env steps, model passes, rollout length, model
buffer fill, adaptation steps) are exact. A resumed study runs the very same program: exact.
"""

import csv
import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from ampo_jax import cli, config, cost, envs, loop, run, rundir, study
from ampo_jax.trainer import Trainer
import smoke_runs

ALGO = "ampo"
STUDY = study.parse_cli(["adapt.stop_epoch=0,1"], None)
POINTS = study.resolve(STUDY, lambda more: smoke_runs.smoke_config(ALGO, more))
LABELS = ["adapt.stop_epoch=0", "adapt.stop_epoch=1"]
SEEDS, EPOCHS = smoke_runs.SEEDS, smoke_runs.EPOCHS
LOSSES = ("sac_q_loss", "sac_actor_loss", "sac_alpha_loss", "sac_entropy", "sac_q_mean",
          "model_train_loss", "model_val_loss")
LOSS_RTOL = (1e-5, 1e-3, 2e-2, 0.25)  # per epoch (the module docstring)
ADAPT = {"wasserstein": 0.0, "mmd": 1e-4, "critic_loss": 0.0, "extractor_loss": 0.0}  # name: atol (rtol 1e-3)
RETURN_STEPS = (0, 1, 3)  # epochs 0-2: eval_return within this many steps; epoch 3 not compared
EXACT = ("seed", "epoch", "env_steps", "env_steps_total", "model_passes", "rollout_length",
         "model_buffer_size", "adapt_steps")
BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"  # every XLA compile, persistent-cache hits too

quiet = lambda line: None  # noqa: E731


def rows(run_dir):
    with open(os.path.join(run_dir, rundir.METRICS)) as f:
        return list(csv.DictReader(f))


def column(table, name, epoch=None):
    return np.array([float(r[name] or "nan") for r in table if epoch is None or int(r["epoch"]) == epoch])


def point_dirs(out):
    return [os.path.join(out, rundir.folder_name(label)) for label in LABELS]


@pytest.fixture(scope="module")
def vmapped(tmp_path_factory):
    """The study trained uninterrupted by ``run.train_study``, watching its compiles: the Trainers
    made, each ``Trainer.compile`` (members, the state's leading dims), and every XLA compile
    (backend compile event) by when it happened: before, inside, or after ``Trainer.compile``."""
    out = str(tmp_path_factory.mktemp("study") / "study")
    seen = {"trainers": [], "compiled": [], "xla": []}
    phase = ["start"]
    init, compile_ = Trainer.__init__, Trainer.compile

    def counting_init(self, *args, **kwargs):
        seen["trainers"].append(self)
        init(self, *args, **kwargs)

    def counting_compile(self, ts):
        phase[0] = "compile"
        try:
            return compile_(self, ts)
        finally:
            phase[0] = "epochs"
            seen["compiled"].append((self.points, self.members, {x.shape[0] for x in jax.tree.leaves(ts)}))

    def listen(event, duration, **kwargs):
        if event == BACKEND_COMPILE:
            seen["xla"].append((phase[0], kwargs.get("fun_name")))

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(Trainer, "__init__", counting_init)
            mp.setattr(Trainer, "compile", counting_compile)
            run.train_study(STUDY, POINTS, out, log=quiet)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    return out, seen


@pytest.fixture(scope="module")
def separate(tmp_path_factory):
    """Each point's config trained alone by ``run.train`` (point 0's is the shared smoke run)."""
    folder = tmp_path_factory.mktemp("separate")
    outs = []
    for i, cfg in enumerate(POINTS):
        outs.append(str(folder / f"point{i}"))
        run.train(cfg, outs[-1], log=quiet)
    return outs


@pytest.fixture(scope="module")
def resumed(tmp_path_factory):
    """The study killed right after epoch 2 of 4 is logged, then resumed by ``ampo train --resume
    --out DIR`` alone (the CLI reads the study from study.json)."""
    out = str(tmp_path_factory.mktemp("resumed") / "study")
    with pytest.raises(smoke_runs.Crash):
        run.train_study(STUDY, POINTS, out, log=smoke_runs.crash_after("epoch 2/4"))
    crashed = {"checkpoints": os.listdir(os.path.join(out, rundir.CHECKPOINT_DIR)),
               "lines": [len(smoke_runs.text(d).splitlines()) for d in point_dirs(out)]}
    assert cli.main(["train", "--resume", "--out", out]) == 0
    return out, crashed


# ---- the study's points and their separate runs ----------------------------------------------


def test_the_points_configs_are_the_separate_runs_and_point_0_is_the_shared_smoke_run():
    assert STUDY.labels() == LABELS and STUDY.fields == ["adapt.stop_epoch"]
    assert POINTS[0] == smoke_runs.smoke_config(ALGO)  # test_devices' program too
    assert POINTS[1] == smoke_runs.smoke_config(ALGO, {"adapt.stop_epoch": "1"})
    assert (POINTS[0].adapt.stop_epoch, POINTS[1].adapt.stop_epoch) == (0, 1)


def test_the_study_folder_holds_study_json_its_summary_and_one_run_folder_per_value(vmapped):
    out, _ = vmapped
    assert rundir.is_study_dir(out)
    assert set(os.listdir(out)) == {rundir.STUDY, rundir.SUMMARY, rundir.CHECKPOINT_DIR, *LABELS}
    saved = rundir.read_json(os.path.join(out, rundir.STUDY))
    assert saved["study"] == {"keys": ["adapt.stop_epoch"], "values": [["0", "1"]], "mode": "zip"}
    assert saved["labels"] == LABELS and rundir.study_points(out) == point_dirs(out)
    summary = rundir.read_summary(out)
    assert summary["complete"] and summary["points"] == 2 and summary["epochs_done"] == EPOCHS
    assert set(summary["final_eval_return_mean"]) == set(LABELS)
    loaded, configs = run.load_study(out)
    assert loaded == STUDY and configs == POINTS
    for label, d, cfg in zip(LABELS, point_dirs(out), POINTS):
        assert {rundir.CONFIG, rundir.METRICS, rundir.TIMES, rundir.SUMMARY, rundir.TB_DIR} <= set(os.listdir(d))
        assert rundir.read_config(d)["study"] == {"dir": "..", "label": label, "points": 2}
        point_summary = rundir.read_summary(d)
        assert point_summary["complete"] and point_summary["study_points"] == 2
        assert point_summary["final_eval_return_mean"] == summary["final_eval_return_mean"][label]


@pytest.mark.slow  # point 1's separate run is a program of its own (65 s from an empty cache)
def test_each_point_equals_its_separate_run_to_float_rounding(vmapped, separate):
    out, _ = vmapped
    for label, d, alone in zip(LABELS, point_dirs(out), separate):
        assert rundir.read_config(d)["config"] == rundir.read_config(alone)["config"], label
        got, want = rows(d), rows(alone)
        assert list(got[0]) == list(want[0])  # the same columns
        assert [[r[c] for c in EXACT] for r in got] == [[r[c] for c in EXACT] for r in want], label
        for e in range(EPOCHS):
            where = f"{label}, epoch {e}"
            for name in LOSSES:
                np.testing.assert_allclose(column(got, name, e), column(want, name, e), rtol=LOSS_RTOL[e],
                                           err_msg=f"{name}, {where}")
            for name, atol in ADAPT.items():  # NaN where a member did not adapt: the same cells
                np.testing.assert_allclose(column(got, name, e), column(want, name, e), rtol=1e-3, atol=atol,
                                           equal_nan=True, err_msg=f"{name}, {where}")
            if e < len(RETURN_STEPS):
                np.testing.assert_allclose(column(got, "eval_return", e), column(want, "eval_return", e),
                                           rtol=0, atol=RETURN_STEPS[e], err_msg=f"eval_return, {where}")


def test_each_point_adapts_up_to_its_own_stop_epoch_in_the_one_program(vmapped):
    out, _ = vmapped
    g2_per_epoch = POINTS[0].adapt.steps[0] * (POINTS[0].loop.epoch_length // POINTS[0].mbpo.model_train_freq)
    assert g2_per_epoch > 0
    for d, cfg in zip(point_dirs(out), POINTS):
        table = rows(d)
        for e in range(EPOCHS):
            adapts = e <= cfg.adapt.stop_epoch
            assert list(column(table, "adapt_steps", e)) == [g2_per_epoch if adapts else 0] * SEEDS, (d, e)
            for name in ADAPT:
                assert np.isfinite(column(table, name, e)).all() if adapts else np.isnan(column(table, name, e)).all()


def test_the_study_is_one_program_compiled_once_for_all_its_values(vmapped):
    out, seen = vmapped
    assert len(seen["trainers"]) == 1  # not one per value
    trainer = seen["trainers"][0]
    assert (trainer.points, trainer.members) == (2, 2 * SEEDS)
    assert seen["compiled"] == [(2, 2 * SEEDS, {2 * SEEDS})]  # one epoch program, every state leaf on 4 members
    inside = [name for when, name in seen["xla"] if when == "compile"]
    assert inside, "no XLA compile was observed (the listener did not fire)"
    assert [name for when, name in seen["xla"] if when == "epochs"] == []  # 4 epochs x 2 values: no compile
    summary = rundir.read_summary(out)
    assert summary["sessions"] == 1 and summary["epoch_compile_s"] > 0
    assert all(rundir.read_summary(d)["epoch_compile_s"] == summary["epoch_compile_s"] for d in point_dirs(out))


# ---- resume ----------------------------------------------------------------------------------


@pytest.mark.slow  # 30 s more; the same session code resumes a single run in test_checkpoint's fast tests
def test_a_resumed_study_equals_the_uninterrupted_one_in_every_point_folder(vmapped, resumed):
    (whole, _), (out, crashed) = vmapped, resumed
    # the crash: epoch 2's rows were written in each point folder, its checkpoint was not
    assert crashed == {"checkpoints": ["1"], "lines": [1 + 2 * SEEDS] * 2}
    for a, b in zip(point_dirs(out), point_dirs(whole)):
        assert smoke_runs.text(a) == smoke_runs.text(b)
        summary = rundir.read_summary(a)
        assert summary["complete"] and summary["sessions"] == 2
    assert rundir.read_summary(out)["sessions"] == 2
    assert os.listdir(os.path.join(out, rundir.CHECKPOINT_DIR)) == ["4"]


def test_resuming_a_study_folder_with_another_study_is_refused(vmapped, capsys):
    out, _ = vmapped
    before = {d: smoke_runs.text(d) for d in point_dirs(out)}
    with pytest.raises(SystemExit) as exit_:
        cli.main(["train", *smoke_runs.ARGS, "--algo", ALGO, "--vmap", "adapt.stop_epoch=0,2",
                  "--resume", "--out", out])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "was started with another study" in err and "Traceback" not in err
    assert {d: smoke_runs.text(d) for d in point_dirs(out)} == before


# ---- refusals --------------------------------------------------------------------------------


@pytest.mark.parametrize("algo, args, message", [
    ("mbpo", ["--vmap", "loop.updates_per_step=1,2"],
     "--vmap loop.updates_per_step: cannot be vmapped: G3 is the length of the update scan after each real step"),
    ("mbpo", ["--vmap", "mbpo.real_ratio=0.05,0.1"], "--vmap mbpo.real_ratio: cannot be vmapped: it splits each SAC batch"),
    ("mbpo", ["--vmap", "loop.eval_episodes=2,3"],
     "--vmap loop.eval_episodes: cannot be vmapped: it is static in the compiled program"),
    ("mbpo", ["--vmap", "sac.lrr=1e-4,1e-3"], "--vmap sac.lrr: no such config field"),
    ("mbpo", ["--vmap", "sac.lr=1e-4,1e-3", "--vmap", "sac.tau=0.005,0.01"],
     "--vmap: 2 keys (sac.lr, sac.tau) need a mode: zip (the i-th values together) or cross (every combination)"),
    ("mbpo", ["--vmap", "adapt.steps=1,2"], "--vmap adapt.steps: mbpo does not use adapt.steps, so its values would "
                                            "train the same program"),
    ("ampo", ["--vmap", "adapt.mmd_sigma_scale=1,2"], "--vmap adapt.mmd_sigma_scale: ampo does not use "
                                                      "adapt.mmd_sigma_scale"),
    ("mbpo", ["--vmap", "sac.lr=1e-4,1e-3", "--set", "sac.actor_lr=1e-4"],
     "--set sac.actor_lr and --vmap both set sac.actor_lr: give its values to --vmap only"),
    ("mbpo", ["--vmap", "sac.lr=1e-4,-1"], "--vmap point sac.lr=-1: sac.actor_lr must be > 0, got -1.0"),
    ("ampo", ["--vmap", "adapt.steps=2,0:30:2:4"], "--vmap adapt.steps: every point needs one count, or schedules "
                                                  "a,b,x,y alike (got 2 and 0,30,2,4)"),
    ("mbpo", ["--vmap-mode", "zip"], "--vmap-mode needs --vmap KEY=V1,V2,..."),
])
def test_a_study_that_cannot_be_one_program_is_one_line_exit_2_and_writes_nothing(algo, args, message, tmp_path, capsys):
    err = smoke_runs.refusal(algo, args, tmp_path / "study", capsys)
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


# ---- units: study.make / parse_cli, member_values, traced ------------------------------------


def test_zip_pairs_the_ith_values_and_labels_each_point():
    st = study.parse_cli(["sac.lr=1e-4,3e-4", "sac.tau=0.005,0.01"], "zip")
    assert st.points == [("1e-4", "0.005"), ("3e-4", "0.01")]
    assert st.labels() == ["sac.lr=1e-4,sac.tau=0.005", "sac.lr=3e-4,sac.tau=0.01"]
    assert st.fields == ["sac.actor_lr", "sac.critic_lr", "sac.alpha_lr", "sac.tau"]
    assert st.overrides(st.points[1]) == {"sac.lr": "3e-4", "sac.tau": "0.01"}
    assert study.Study.from_dict(json.loads(json.dumps(st.to_dict()))) == st


def test_cross_takes_every_combination_first_key_outermost():
    st = study.parse_cli(["sac.tau=0.005,0.01", "sac.gamma=0.9,0.95,0.99"], "cross")
    assert st.points == [("0.005", "0.9"), ("0.005", "0.95"), ("0.005", "0.99"),
                         ("0.01", "0.9"), ("0.01", "0.95"), ("0.01", "0.99")]
    assert st.labels()[:2] == ["sac.tau=0.005,sac.gamma=0.9", "sac.tau=0.005,sac.gamma=0.95"]
    assert study.parse_cli(["sac.tau=0.005,0.01", "sac.gamma=0.9"], "cross").points == [("0.005", "0.9"), ("0.01", "0.9")]


def test_one_key_is_zip_schedules_take_colons_and_toml_values_become_set_texts():
    assert study.parse_cli([], None) is None
    st = study.parse_cli(["adapt.steps=0:30:100:1000, 0:30:50:500"], None)
    assert st.mode == "zip" and st.values == (("0,30,100,1000", "0,30,50,500"),)
    made = study.make({"adapt.steps": [[0, 30, 2, 4], 3], "adapt.monitor": [True, False]}, "cross", "[vmap]")
    assert made.values == (("0,30,2,4", "3"), ("true", "false")) and len(made.points) == 4


@pytest.mark.parametrize("items, mode, message", [
    (["sac.lr=1e-4,3e-4", "sac.tau=0.005"], "zip",
     "--vmap: zip needs as many values for every key, got sac.lr 2, sac.tau 1"),
    (["sac.lr=1e-4,1e-4"], None, "--vmap: sac.lr lists a value twice (1e-4, 1e-4)"),
    (["sac.lr"], None, "--vmap expects KEY=V1,V2,..., got 'sac.lr'"),
    (["sac.lr=1e-4,"], None, "--vmap expects KEY=V1,V2,..., got 'sac.lr=1e-4,'"),
    (["sac.lr=1e-4", "sac.lr=3e-4"], None, "--vmap sac.lr is given twice"),
    (["sac.lr=1e-4"], "grid", "--vmap: unknown mode 'grid'; valid: zip, cross"),
    ([], "cross", "--vmap-mode needs --vmap KEY=V1,V2,..."),
])
def test_bad_vmap_arguments_are_one_message(items, mode, message):
    with pytest.raises(study.StudyError) as err:
        study.parse_cli(items, mode)
    assert str(err.value) == message
    assert isinstance(err.value, config.ConfigError)  # the CLI's usage error: exit 2


def test_member_values_are_point_major_floats_as_float32_ints_as_int32():
    st = study.parse_cli(["sac.lr=1e-4,1e-3", "adapt.stop_epoch=2,5", "adapt.steps=0:1:2:3,0:2:4:6"], "zip")
    configs = study.resolve(st, lambda more: smoke_runs.smoke_config(ALGO, more, seeds=3))
    values = study.member_values(configs, st.fields, 3)
    assert list(values) == st.fields
    for name in ("sac.actor_lr", "sac.critic_lr", "sac.alpha_lr"):
        assert values[name].dtype == np.float32
        np.testing.assert_array_equal(values[name], np.float32([1e-4] * 3 + [1e-3] * 3))
    assert values["adapt.stop_epoch"].dtype == np.int32 and list(values["adapt.stop_epoch"]) == [2, 2, 2, 5, 5, 5]
    steps = values["adapt.steps"]
    assert steps.dtype == np.int32 and steps.shape == (6, 4)
    assert steps[:3].tolist() == [[0, 1, 2, 3]] * 3 and steps[3:].tolist() == [[0, 2, 4, 6]] * 3


def test_traced_sets_the_fields_without_the_configs_checks():
    cfg = smoke_runs.smoke_config(ALGO, {"adapt.steps": "0,1,2,3"})  # a schedule: an [n] array becomes n scalars
    new = study.traced(cfg, {"sac.tau": np.float32(0.5), "adapt.learning_rate": -1.0,
                             "adapt.steps": np.int32([0, 2, 4, 6])})
    assert new.sac.tau == np.float32(0.5) and new.adapt.learning_rate == -1.0  # AdaptConfig refuses lr <= 0
    assert isinstance(new.adapt.steps, tuple) and [int(s) for s in new.adapt.steps] == [0, 2, 4, 6]
    assert cfg == smoke_runs.smoke_config(ALGO, {"adapt.steps": "0,1,2,3"})  # the original is untouched
    assert new.sac.gamma == cfg.sac.gamma and new.model == cfg.model and new.adapt.batch_size == cfg.adapt.batch_size
    with pytest.raises(ValueError, match="adapt.learning_rate"):
        dataclasses.replace(cfg.adapt, learning_rate=-1.0)

    def f(lr, steps):  # inside a traced program: a check would compare a tracer in Python
        t = study.traced(cfg, {"adapt.learning_rate": lr, "adapt.steps": steps})
        return t.adapt.learning_rate * 2, sum(t.adapt.steps)

    lr, total = jax.jit(f)(np.float32(0.25), np.int32([1, 2, 3, 4]))
    assert float(lr) == 0.5 and int(total) == 10
    with pytest.raises(jax.errors.TracerBoolConversionError):
        jax.jit(lambda lr: dataclasses.replace(cfg.adapt, learning_rate=lr).learning_rate)(np.float32(0.25))


# ---- the NaN guard and the memory check --------------------------------------------------------


def _flags(bad: dict, members: int) -> dict:
    """Fabricated per-member ``nonfinite_<phase>`` flags: ``bad`` maps a member to its bad phases."""
    return {f"nonfinite_{p}": np.float32([p in bad.get(i, ()) for i in range(members)]) for p in rundir.PHASES}


def test_the_nan_guard_names_the_value_and_the_seed():
    labels = ["sac.lr=1e-4", "sac.lr=1e-3"]
    cfg = smoke_runs.smoke_config("mbpo")  # 2 seeds from seed 0
    assert run.nonfinite_report(_flags({}, 4), cfg, 2, labels) is None
    msg = run.nonfinite_report(_flags({3: ("sac",)}, 4), cfg, 2, labels)
    assert msg == ("non-finite values in seed 1 of sac.lr=1e-3, phase sac, epoch 2: stopped; that epoch is not "
                   "written, metrics.csv holds epochs 0-1")
    msg = run.nonfinite_report(_flags({1: ("model", "rollout"), 2: ("env",)}, 4), cfg, 0, labels)
    assert msg.startswith("non-finite values in seed 1 of sac.lr=1e-4 (also seed 0 of sac.lr=1e-3), phase model/rollout, "
                          "epoch 0") and "holds no epochs" in msg
    later = smoke_runs.smoke_config("mbpo", seed=5)  # seeds 5 and 6
    assert "seed 5 of sac.lr=1e-3," in run.nonfinite_report(_flags({2: ("eval",)}, 4), later, 1, labels)
    assert "non-finite values in seed 6, phase eval" in run.nonfinite_report(_flags({1: ("eval",)}, 2), later, 1)


def test_a_study_that_cannot_fit_is_refused_naming_how_many_values_would(monkeypatch, tmp_path, capsys):
    cfg = smoke_runs.smoke_config("mbpo")  # 2 seeds
    env = envs.from_config(cfg)
    per_seed = cost.memory(cfg, env)["total"]
    monkeypatch.setattr(run.cost, "available_memory", lambda: (int(5.5 * per_seed / 0.9), "test memory"))  # 5 members fit
    lines = []
    got = run.check_memory(cfg, env, log=lines.append, points=2)
    assert got["seeds_total"] == 4 * per_seed and "2 values x 2 seed(s)" in lines[0]
    with pytest.raises(run.MemoryLimitError) as err:
        run.check_memory(cfg, env, log=quiet, points=3)
    assert str(err.value).startswith("3 values x 2 seed(s) of mbpo on inverted_pendulum need ")
    assert "at most 2 value(s) of 2 seed(s) fit" in str(err.value)
    # through the CLI: exit 2 before anything is written
    err = smoke_runs.refusal("mbpo", ["--seeds", "2", "--epochs", str(EPOCHS), "--vmap", "sac.lr=1e-4,3e-4,1e-3"],
                             tmp_path / "study", capsys)
    assert "3 values x 2 seed(s)" in err and "at most 2 value(s) of 2 seed(s) fit" in err
    assert len(err.strip().splitlines()) == 1
