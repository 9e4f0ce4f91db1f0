"""How far each env model is from Gym's tasks on MuJoCo C: the side-by-side table of docs/environments.md.

    python experiments/env_fidelity.py --out runs/env_fidelity                 # all envs, both models
    python experiments/env_fidelity.py --envs hopper --steps 1000 --out DIR    # longer runs

For each env and model ("gym", the default, and "fast") it steps our env and Gymnasium's task
(MuJoCo C) side by side from the same 5 start states under the same uniform random actions
(``ampo_jax.envs.reference.compare``; each episode until its first termination in either) and
reports the largest observation difference after 1 and after 10 steps, the largest reward difference
over the first 10 steps, the first step at which each run's observations differ by more than 1e-2,
and whether both simulators end each episode at the same step. Writes ``env_fidelity.json`` and
``env_fidelity.md`` to ``--out``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os

import numpy as np

from ampo_jax import envs, rundir
from ampo_jax.envs import reference


def measure(name: str, model: str, steps: int) -> dict:
    traj = reference.compare(name, steps, envs.make(name, model=model, episode_length=max(steps, 1000)))
    err = traj.obs_error()
    reward_err = np.abs(traj.reward[:10] - traj.ref_reward[:10])
    ours, theirs = traj.first_termination(True), traj.first_termination(False)
    return {
        "env": name, "model": model, "steps": steps,
        "obs_err_1": float(np.nanmax(err[0])),
        "obs_err_10": float(np.nanmax(err[9])) if not np.isnan(err[9]).all() else None,
        "reward_err_10": float(np.nanmax(reward_err)),
        "first_divergence": traj.first_divergence(1e-2),
        "terminated_at": ours, "reference_terminated_at": theirs,
        "same_termination": ours == theirs,
    }


def _num(x):
    return "-" if x is None else f"{x:.1e}"


def to_markdown(rows: list[dict], date: str) -> str:
    lines = [f"Measured {date}; 5 start states, uniform random actions, each episode until its first "
             "termination (`None`: no divergence or no termination within the run).", "",
             "| env | model | max obs diff, step 1 | step 10 | max reward diff, steps 1-10 | "
             "first step obs differ > 1e-2 (per start) | terminal step ours / MuJoCo C |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        term = ("same: " + str(r["terminated_at"]) if r["same_termination"]
                else f"{r['terminated_at']} / {r['reference_terminated_at']}")
        lines.append(f"| {r['env']} | {r['model']} | {_num(r['obs_err_1'])} | {_num(r['obs_err_10'])} | "
                     f"{_num(r['reward_err_10'])} | {r['first_divergence']} | {term} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=list(envs.ENV_NAMES), choices=list(envs.ENV_NAMES),
                        metavar="ENV", help=f"envs to compare (default: all of {', '.join(envs.ENV_NAMES)})")
    parser.add_argument("--models", nargs="+", default=list(envs.MODELS), choices=list(envs.MODELS))
    parser.add_argument("--steps", type=int, default=100, help="steps per run (default 100)")
    parser.add_argument("--out", required=True, help="output folder for env_fidelity.json and env_fidelity.md")
    args = parser.parse_args(argv)
    if args.steps < 10:
        parser.error(f"--steps must be at least 10, got {args.steps}")
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    rows = []
    for name in args.envs:
        for model in args.models:
            rows.append(measure(name, model, args.steps))
            print(json.dumps(rows[-1]), flush=True)
    os.makedirs(args.out, exist_ok=True)
    rundir.write_json(os.path.join(args.out, "env_fidelity.json"), {"date": date, "rows": rows})
    text = to_markdown(rows, date)
    rundir.write_text(os.path.join(args.out, "env_fidelity.md"), text)
    print(text)


if __name__ == "__main__":
    main()
