"""Measure every MJX env: compile time, steps/s at batch 1 and 128, tuned versus XML solver settings.

    python experiments/env_speed.py --out runs/env_speed          # all envs (about 10 min on 2 cores)
    python experiments/env_speed.py --envs hopper ant --out DIR   # a subset

For each env and each solver setting (the model file's own, and the tuned one ``ampo_jax.envs``
uses by default) it compiles one program that steps the env ``--steps`` times with uniform random
actions (auto-reset on, so fallen robots restart instead of drifting into NaNs), reports cold compile
time apart from steady-state throughput, and checks that tuning keeps the dynamics sane: the mean
reward per step and the fraction of terminal steps of the random policy under both settings, and the
one-step deviation: from the same 128 visited states and actions, the relative difference
||d_tuned - d_xml|| / ||d_xml|| of the observation change d = s' - s (what a dynamics model fits). Writes
``env_speed.json`` and ``env_speed.md`` to ``--out``. The persistent compilation cache is off here so
that compile times are cold.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys

os.environ.setdefault("AMPO_JAX_CACHE_DIR", "off")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from ampo_jax import envs  # noqa: E402
from ampo_jax.bench.harness import call_timed, compile_timed, load  # noqa: E402

SOLVERS = ("xml", "tuned")


def solver(name, kind):
    """The model file's own solver options, or the tuned ones ``envs.make`` uses for ``name``."""
    return envs.XML_DEFAULTS if kind == "xml" else envs.ENVS[name][1]


def make_rollout(env, batch, steps):
    """The program (``compile_timed`` jits it): ``steps`` random-action steps of ``batch`` env slots
    (batch 1 = unbatched)."""

    def rollout(key):
        reset_key, act_key = jax.random.split(key)
        if batch == 1:
            state, step = env.reset(reset_key), env.step
            shape = (env.spec.act_dim,)
        else:
            state, step = jax.vmap(env.reset)(jax.random.split(reset_key, batch)), jax.vmap(env.step)
            shape = (batch, env.spec.act_dim)

        def body(carry, k):
            state, reward, terminal = carry
            state = step(state, jax.random.uniform(k, shape, minval=-1.0, maxval=1.0))
            return (state, reward + state.reward.sum(), terminal + state.terminated.sum()), None

        zero = jnp.zeros((), jnp.float32)
        (state, reward, terminal), _ = jax.lax.scan(
            body, (state, zero, zero), jax.random.split(act_key, steps))
        return reward / (batch * steps), terminal / (batch * steps), jnp.isfinite(state.obs).all()

    return rollout


def measure(name, solver_name, batch, steps, repeats):
    env = envs.make(name, solver=solver(name, solver_name))
    fn = make_rollout(env, batch, steps)
    key = jax.random.key(0)
    compiled, compile_s = compile_timed(fn, key)
    call_timed(lambda: compiled(key))  # warm-up
    runs = [call_timed(lambda r=r: compiled(jax.random.key(r + 1))) for r in range(repeats)]
    out, times = runs[-1][0], [s for _, s in runs]
    best = min(times)
    reward, terminal, finite = (float(x) for x in out)
    return {
        "env": name, "solver": solver_name, "batch": batch, "steps": steps,
        "compile_s": round(compile_s, 2), "steps_per_s": round(batch * steps / best, 1),
        "mean_reward": round(reward, 4), "terminal_fraction": round(terminal, 4), "finite": bool(finite),
    }


def one_step_deviation(name, batch=128, warmup_steps=60):
    """Relative difference of s' - s between the tuned and the XML solver from the same states."""
    xml_env, tuned_env = (envs.make(name, solver=solver(name, k)) for k in SOLVERS)
    act_dim = xml_env.spec.act_dim

    @jax.jit
    def deviation(key):
        reset_key, walk_key, act_key = jax.random.split(key, 3)
        states = jax.vmap(xml_env.reset)(jax.random.split(reset_key, batch))

        def walk(states, k):  # visit varied states with the random policy (auto-reset keeps them sane)
            a = jax.random.uniform(k, (batch, act_dim), minval=-1.0, maxval=1.0)
            return jax.vmap(xml_env.step)(states, a), None

        states, _ = jax.lax.scan(walk, states, jax.random.split(walk_key, warmup_steps))
        actions = jax.random.uniform(act_key, (batch, act_dim), minval=-1.0, maxval=1.0)
        d_xml = jax.vmap(xml_env.step)(states, actions).next_obs - states.obs
        d_tuned = jax.vmap(tuned_env.step)(states, actions).next_obs - states.obs
        rel = jnp.linalg.norm(d_tuned - d_xml, axis=-1) / jnp.maximum(jnp.linalg.norm(d_xml, axis=-1), 1e-8)
        return jnp.median(rel), jnp.percentile(rel, 90)

    median, p90 = deviation(jax.random.key(0))
    return {"env": name, "median_rel_dev": round(float(median), 4), "p90_rel_dev": round(float(p90), 4)}


def to_markdown(rows, meta, deviations=()):
    lines = [
        f"Measured {meta['date']} on {meta['machine']} ({meta['device']}), jax {meta['jax']}, "
        f"mujoco {meta['mujoco']}; load average before the run: {meta['load_before']}, "
        f"after: {meta['load_after']}.",
        "",
        "| env | solver | batch | compile s | steps/s | tuned / xml | mean reward/step (random) | terminal fraction |",
        "|---|---|---|---|---|---|---|---|",
    ]
    by_key = {(r["env"], r["solver"], r["batch"]): r for r in rows}
    for r in rows:
        xml = by_key.get((r["env"], "xml", r["batch"]))
        ratio = f"{r['steps_per_s'] / xml['steps_per_s']:.2f}x" if xml and r["solver"] == "tuned" else ""
        lines.append(
            f"| {r['env']} | {r['solver']} | {r['batch']} | {r['compile_s']} | {r['steps_per_s']:.0f} | "
            f"{ratio} | {r['mean_reward']} | {r['terminal_fraction']} |")
    if deviations:
        lines += ["", "One-step deviation of the tuned solver from the XML solver, relative, on s' - s "
                  "(128 random-policy states):", "", "| env | median | 90th percentile |", "|---|---|---|"]
        lines += [f"| {d['env']} | {d['median_rel_dev']} | {d['p90_rel_dev']} |" for d in deviations]
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=list(envs.ENV_NAMES), metavar="ENV",
                        help=f"envs to measure (default: all of {', '.join(envs.ENV_NAMES)})")
    parser.add_argument("--solvers", nargs="+", default=list(SOLVERS), choices=list(SOLVERS))
    parser.add_argument("--steps", type=int, default=1000, help="steps per program at batch 1 (default 1000)")
    parser.add_argument("--batch-steps", type=int, default=100, help="steps per program at batch 128 (default 100)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per program, best kept (default 3)")
    parser.add_argument("--out", required=True, help="output folder for env_speed.json and env_speed.md")
    args = parser.parse_args(argv)
    for name in args.envs:
        if name not in envs.ENVS:
            parser.error(f"unknown env {name!r}; valid names: {', '.join(envs.ENV_NAMES)}")
    for flag in ("steps", "batch_steps", "repeats"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag.replace('_', '-')} must be a positive integer, got {getattr(args, flag)}")

    import mujoco

    meta = {
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores", "device": str(jax.devices()[0]),
        "jax": jax.__version__, "mujoco": mujoco.__version__, "python": sys.version.split()[0],
        "load_before": load(),
    }
    rows = []
    for name in args.envs:
        for solver_name in args.solvers:
            for batch, steps in ((1, args.steps), (128, args.batch_steps)):
                row = measure(name, solver_name, batch, steps, args.repeats)
                rows.append(row)
                print(json.dumps(row), flush=True)
    deviations = []
    if set(args.solvers) == set(SOLVERS):
        for name in args.envs:
            deviations.append(one_step_deviation(name))
            print(json.dumps(deviations[-1]), flush=True)
    meta["load_after"] = load()
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "env_speed.json"), "w") as f:
        json.dump({"meta": meta, "rows": rows, "one_step_deviation": deviations}, f, indent=1)
    with open(os.path.join(args.out, "env_speed.md"), "w") as f:
        f.write(to_markdown(rows, meta, deviations))
    print(to_markdown(rows, meta, deviations))


if __name__ == "__main__":
    main()
