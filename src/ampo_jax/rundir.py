"""The run folder and the sweep folder: their file names, columns, writers and readers.

Every other module reads and writes these folders through this one. The user's view of them:
docs/usage.md, "The run folder". A run folder (``ampo train --out DIR``, or one cell of a sweep):

  config.json   the fully resolved config, versions of python/jax/jaxlib/flax/optax/mujoco, device,
                the command, and for a sweep cell its name and label (``sweep``)
  metrics.csv   one row per seed per epoch (columns: the learner's ``columns``, ``learners``), appended and flushed every
                epoch; an empty cell is a value that does not exist in that epoch
  times.csv     one row per epoch (``TIME_COLUMNS``): its wall-clock seconds and the run's wall time
  tb/           TensorBoard event files
  checkpoints/  the newest checkpoint (``checkpoint.Checkpointer``)
  summary.json  whether the run is complete, epochs done, clocks, the final eval returns

A vmapped study's folder (``ampo train --vmap``, ``run.train_study``) holds ``study.json`` (the study,
its points' labels and folders), ``summary.json`` (its program's), ``checkpoints/`` (every point's
state), and one run folder per point, named by its label (``sac.lr=1e-4``), whose config.json names
the study's folder and the point's label (``study``).

A sweep folder holds one run folder (or a vmapped study's folder) per cell and ``plan.json``,
``summary.csv`` and ``summary.md``; ``ampo plot`` writes ``figures/`` by default.

Every file written whole goes through ``atomic_path``: it is written to ``<path>.tmp`` beside the
target and renamed over it only once complete, so a reader (or a crash) never sees half a file and a
failed write leaves the previous file as it was. JSON files are written with ``indent=1``.

This module imports no jax (numpy only), so ``plot`` stays light.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import re
from typing import Iterable, Iterator, Optional

import numpy as np

# ----------------------------------------------------------------------------------------------
# File names
# ----------------------------------------------------------------------------------------------

CONFIG = "config.json"
STUDY = "study.json"  # a vmapped study's folder (``run.train_study``): its points are run folders inside it
METRICS = "metrics.csv"
TIMES = "times.csv"
SUMMARY = "summary.json"
TB_DIR = "tb"
CHECKPOINT_DIR = "checkpoints"
# a sweep folder's own files
PLAN = "plan.json"
SWEEP_SUMMARY_CSV = "summary.csv"
SWEEP_SUMMARY_MD = "summary.md"
FIGURES_DIR = "figures"
TMP_SUFFIX = ".tmp"

# ----------------------------------------------------------------------------------------------
# Columns
# ----------------------------------------------------------------------------------------------

SAC_METRICS = ("q_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean")
MODEL_METRICS = ("model_train_loss", "model_val_loss", "model_train_mse", "model_passes", "rollout_length",
                 "model_buffer_size", "rollout_terminal_frac", "compounding_error")
ADAPT_METRICS = ("wasserstein", "mmd", "adapt_steps", "critic_loss", "extractor_loss")
PHASES = ("env", "model", "rollout", "adapt", "sac", "plan", "trpo", "eval")  # the NaN guard names the phase that went bad

PLAN_METRICS = ("plan_return", "plan_iterations", "plan_elite_spread")  # a planner's (pets), per-step means
# pets: 1 where plan_return is in the task's known reward (planner.reward=known), 0 in the model's learned one
PLAN_REWARD_COLUMN = "plan_known_reward"
# slbo's, means over a stage's TRPO updates (columns trpo_<name>): KL(old || new), the surrogate's
# gain, the policy's entropy, the accepted share of the full step, the value loss, the virtual
# episodes' return
TRPO_METRICS = ("kl", "surrogate_gain", "entropy", "step_fraction", "value_loss", "virtual_return")
STAGE_MODEL_METRICS = ("model_train_loss", "model_val_loss", "model_train_mse", "compounding_error")  # of MODEL_METRICS (slbo)
ROLLOUT_METRICS = ("rollout_length", "model_buffer_size", "rollout_terminal_frac")  # of MODEL_METRICS
BASE_COLUMNS = ("seed", "epoch", "env_steps", "env_steps_total", "eval_return", "eval_return_std", "train_return",
                "train_episodes")
METRIC_COLUMNS = BASE_COLUMNS + tuple(f"sac_{m}" for m in SAC_METRICS)
# the columns the host fills in; the others are the epoch program's metrics of the same name
HOST_COLUMNS = ("seed", "epoch", "env_steps", "env_steps_total")
# times.csv: wall-clock per epoch, apart from metrics.csv, which is a pure function of config and code
TIME_COLUMNS = ("epoch", "env_steps", "epoch_time_s", "wall_time_s")


def cell(value: float):
    """A metrics.csv cell: the value, or empty where it does not exist (NaN)."""
    return value if math.isfinite(value) else ""


# ----------------------------------------------------------------------------------------------
# Errors, checks
# ----------------------------------------------------------------------------------------------


class RunDirError(ValueError):
    """The output folder cannot be used, or a file in it cannot be read; one line for the user."""


def is_run_dir(path: str) -> bool:
    """A run folder is one with a config.json (its metrics.csv may not be there yet)."""
    return os.path.isfile(os.path.join(path, CONFIG))


def folder_name(text: str) -> str:
    """``text`` made a safe folder name: each run of other characters than letters, digits and
    ``_.=+-`` becomes ``_`` (a sweep cell's name, a study point's folder)."""
    return re.sub(r"[^A-Za-z0-9_.=+-]+", "_", text).strip("_")


def is_study_dir(path: str) -> bool:
    """A vmapped study's folder is one with a study.json."""
    return os.path.isfile(os.path.join(path, STUDY))


def study_points(path: str) -> list[str]:
    """The run folders of a vmapped study's points, in the study's order."""
    return [os.path.join(path, folder) for folder in read_json(os.path.join(path, STUDY))["points"]]


def check_out_dir(path: str, overwrite: bool) -> None:
    """Refuse a non-empty folder unless ``overwrite``; never delete a folder that is not a run."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise RunDirError(f"--out {path!r} exists and is not a directory")
    if os.path.isdir(path) and os.listdir(path):
        if not overwrite:
            raise RunDirError(f"--out {path!r} exists and is not empty; pass --overwrite to replace it")
        if not (is_run_dir(path) or is_study_dir(path)):
            raise RunDirError(f"--out {path!r} is not empty and holds no {CONFIG} or {STUDY}: not replacing a "
                              "folder that is not an ampo run")


# ----------------------------------------------------------------------------------------------
# Writers
# ----------------------------------------------------------------------------------------------


@contextlib.contextmanager
def atomic_path(path: str) -> Iterator[str]:
    """Yield ``<path>.tmp`` to write the file into; on success rename it over ``path`` (one
    ``os.replace``), on an error remove it and re-raise, leaving any previous ``path`` untouched."""
    tmp = path + TMP_SUFFIX
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise


def write_text(path: str, text: str) -> None:
    """Replace ``path`` by ``text`` (atomically)."""
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        f.write(text)


def write_json(path: str, obj) -> None:
    """Replace ``path`` by ``obj`` as JSON with ``indent=1`` (atomically)."""
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        json.dump(obj, f, indent=1)


def write_csv(path: str, columns: Iterable[str], rows: Iterable[dict]) -> None:
    """Replace ``path`` by a CSV of ``rows`` (dicts keyed by ``columns``) with its header (atomically;
    resuming a run rewrites the rows kept so far)."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        out = csv.DictWriter(f, fieldnames=columns)
        out.writeheader()
        out.writerows(rows)


class CsvAppender:
    """Appends rows to a CSV that ``write_csv`` started, flushed after every ``write``: a run's
    metrics.csv and times.csv grow one epoch at a time, readable while the run goes on."""

    def __init__(self, path: str, columns: Iterable[str]):
        self._file = open(path, "a", newline="")
        self._out = csv.DictWriter(self._file, fieldnames=columns)

    def write(self, rows: Iterable[dict]) -> None:
        self._out.writerows(rows)
        self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "CsvAppender":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------
# Readers
# ----------------------------------------------------------------------------------------------


def read_json(path: str):
    """A JSON file as it is (``OSError``, ``ValueError`` as ``json`` raises them)."""
    with open(path) as f:
        return json.load(f)


def read_config(run_dir: str) -> dict:
    """A run folder's ``config.json`` (the ``config`` dict, versions, device, command, ...)."""
    path = os.path.join(run_dir, CONFIG)
    if not os.path.isfile(path):
        raise RunDirError(f"--out {run_dir!r} holds no ampo run to resume (no {CONFIG})")
    try:
        return read_json(path)
    except ValueError as err:
        raise RunDirError(f"{path}: not valid JSON ({err})") from None


def read_summary(run_dir: str) -> Optional[dict]:
    """A run folder's ``summary.json``, or None before the run has written one."""
    path = os.path.join(run_dir, SUMMARY)
    if not os.path.isfile(path):
        return None
    return read_json(path)


def read_csv(path: str) -> dict[str, np.ndarray]:
    """A numeric CSV as column -> float array; an empty cell (a value that does not exist in that
    epoch) or a missing one (a row cut short while the run writes it) is NaN, never zero."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    try:
        return {c: np.array([float(r[c]) if r[c] not in (None, "") else np.nan for r in rows])
                for c in reader.fieldnames or ()}
    except ValueError as e:
        raise RunDirError(f"{path}: expected numbers in every cell ({e})") from None


def has_metrics(run_dir: str) -> bool:
    return os.path.isfile(os.path.join(run_dir, METRICS))


def read_metrics(run_dir: str) -> dict[str, np.ndarray]:
    """``metrics.csv`` of a run folder: column -> [rows], one row per seed per epoch."""
    return read_csv(os.path.join(run_dir, METRICS))


def read_times(run_dir: str) -> Optional[dict[str, np.ndarray]]:
    """``times.csv`` of a run folder (column -> [epochs]), or None where the run has none (old runs)."""
    path = os.path.join(run_dir, TIMES)
    if not os.path.isfile(path):
        return None
    times = read_csv(path)
    return times if "epoch_time_s" in times else None


# ----------------------------------------------------------------------------------------------
# Formatting
# ----------------------------------------------------------------------------------------------


def format_bytes(n: float) -> str:
    """A size for a log line: ``1.50 GiB`` from 1 GiB up, else ``12.3 MiB``."""
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def format_duration(seconds: float) -> str:
    """A duration for a log line, to the second: ``1h05m`` from an hour up, else ``3m07s``."""
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"
