"""The model metrics of runs as tables with intervals (``ampo plot`` writes them beside its figures).

The AMPO paper's mechanism claims are about the model, epoch by epoch: a lower one-step loss on
training and validation data than MBPO's (its Fig. 3a), a lower compounding error (Fig. 3b) and a
smaller W1 distance between the features of real and simulated inputs. ``mechanism_rows`` gives, for
every env, metric, env-steps value and model-based curve label, the interquartile mean over the
label's pooled seeds with its 95% percentile bootstrap interval, and for each label beside the
env's ``mbpo`` label the probability that one of its runs, drawn at random, does better than one of
MBPO's at that step (lower for the errors and W1, higher for the return), with its bootstrap
interval (``stats.improvement_ci``). ``write`` puts them in ``mechanism.csv`` (one row per value)
and ``mechanism.md`` (one table per env and metric, env steps across).
"""

from __future__ import annotations

import math
import os
from typing import Optional

from ampo_jax import rundir, stats

REFERENCE = "mbpo"  # the label every other label is compared with
# (column, name, which way is better: "lower", "higher" or None for a count with no better side)
MECHANISM = (
    ("model_train_mse", "one-step training MSE of the elites", "lower"),
    ("model_val_loss", "one-step holdout MSE of the elites", "lower"),
    ("compounding_error", "compounding error", "lower"),
    ("wasserstein", "W1 estimate, real vs simulated features", "lower"),
    ("model_passes", "model passes per training", None),
    ("eval_return", "eval return", "higher"),
)
CSV_COLUMNS = ("env", "metric", "env_steps", "label", "seeds", "iqm", "ci_low", "ci_high", "p_better",
               "p_low", "p_high")
FILES = ("mechanism.csv", "mechanism.md")


def mechanism_rows(values: dict) -> list[dict]:
    """The rows of ``CSV_COLUMNS`` for ``values``: env -> curve label -> column -> {env steps: the
    finite values of the label's pooled seeds there} (``plot.table_values``); p_better and its
    interval are None for the reference label, for a metric with no better side and where the
    reference has no value at that step."""
    rows = []
    for env, labels in values.items():
        for column, _, better in MECHANISM:
            reference = labels.get(REFERENCE, {}).get(column, {})
            for label, columns in labels.items():
                for steps, v in sorted(columns.get(column, {}).items()):
                    low, high = stats.bootstrap_ci(v)
                    p = (None,) * 3
                    if better and label != REFERENCE and steps in reference:
                        ref = reference[steps]
                        p = stats.improvement_ci(*((ref, v) if better == "lower" else (v, ref)))
                    rows.append(dict(env=env, metric=column, env_steps=int(steps), label=label, seeds=len(v),
                                     iqm=float(stats.iqm(v)), ci_low=low, ci_high=high, p_better=p[0],
                                     p_low=p[1], p_high=p[2]))
    return rows


def _number(v: Optional[float]) -> str:
    return "nan" if v is None or not math.isfinite(v) else f"{v:.3g}"


def markdown(rows: list[dict]) -> str:
    """``mechanism.md``: per env and metric a table, env steps across; a label's cell is its IQM
    [95% interval] (n seeds), and each label but the reference has a row P(label better than mbpo)."""
    names = {column: (name, better) for column, name, better in MECHANISM}
    out = ["# Model metrics by env step",
           "",
           "IQM over seeds [95% percentile bootstrap interval] (seeds); P(... better than mbpo): the",
           "probability that a run of the label, drawn at random, is better than one of mbpo at that step",
           "(lower for the errors and W1, higher for the return) [its bootstrap interval].",
           ""]
    for env in dict.fromkeys(r["env"] for r in rows):
        out += [f"## {env}", ""]
        for column, (name, better) in names.items():
            mine = [r for r in rows if r["env"] == env and r["metric"] == column]
            if not mine:
                continue
            steps = sorted({r["env_steps"] for r in mine})
            cell = {(r["label"], r["env_steps"]): r for r in mine}
            out += [f"**{name}** (`{column}`{', ' + better + ' is better' if better else ''})", "",
                    "| env steps | " + " | ".join(f"{s:,}" for s in steps) + " |",
                    "|---" * (len(steps) + 1) + "|"]
            labels = list(dict.fromkeys(r["label"] for r in mine))
            for label in labels:
                out.append(f"| {label} | " + " | ".join(
                    f"{_number(c['iqm'])} [{_number(c['ci_low'])}, {_number(c['ci_high'])}] ({c['seeds']})"
                    if (c := cell.get((label, s))) else "" for s in steps) + " |")
            for label in labels:
                if any(cell[(label, s)]["p_better"] is not None for s in steps if (label, s) in cell):
                    out.append(f"| P({label} better than {REFERENCE}) | " + " | ".join(
                        f"{c['p_better']:.2f} [{c['p_low']:.2f}, {c['p_high']:.2f}]"
                        if (c := cell.get((label, s))) and c["p_better"] is not None else "" for s in steps) + " |")
            out.append("")
    return "\n".join(out)


def write(values: dict, out_dir: str) -> Optional[list[str]]:
    """Write ``mechanism.csv`` and ``mechanism.md`` of ``values`` (as ``mechanism_rows``'s) into
    ``out_dir``, each atomically; None, and nothing written, where there is no value."""
    rows = mechanism_rows(values)
    if not rows:
        return None
    csv_path, md_path = (os.path.join(out_dir, name) for name in FILES)
    rundir.write_csv(csv_path, CSV_COLUMNS, [{k: ("" if v is None else v) for k, v in r.items()} for r in rows])
    rundir.write_text(md_path, markdown(rows) + "\n")
    return [csv_path, md_path]
