"""Measure every MJX env under both models: compile time, steps/s at batch 1 and 128.

    python experiments/env_speed.py --out runs/env_speed          # all envs, both models
    python experiments/env_speed.py --envs hopper ant --out DIR   # a subset

For each env and each model ("gym": Gym's model files, the default; "fast": Brax's with the tuned
solver) it compiles one program that steps the env ``--steps`` times with uniform random actions
(auto-reset on, so fallen robots restart instead of drifting into NaNs) and reports cold compile
time apart from steady-state throughput, with the random policy's mean reward per step and fraction
of terminal steps. Writes ``env_speed.json`` and ``env_speed.md`` to ``--out``. The persistent
compilation cache is off here so that compile times are cold. How far each model is from MuJoCo C
is measured by ``experiments/env_fidelity.py``.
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

from ampo_jax import envs, rundir  # noqa: E402
from ampo_jax.bench.harness import call_timed, compile_timed, load  # noqa: E402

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


def measure(name, model, batch, steps, repeats):
    env = envs.make(name, model=model)
    fn = make_rollout(env, batch, steps)
    key = jax.random.key(0)
    compiled, compile_s = compile_timed(fn, key)
    call_timed(lambda: compiled(key))  # warm-up
    runs = [call_timed(lambda r=r: compiled(jax.random.key(r + 1))) for r in range(repeats)]
    out, times = runs[-1][0], [s for _, s in runs]
    best = min(times)
    reward, terminal, finite = (float(x) for x in out)
    return {
        "env": name, "model": model, "batch": batch, "steps": steps,
        "compile_s": round(compile_s, 2), "steps_per_s": round(batch * steps / best, 1),
        "mean_reward": round(reward, 4), "terminal_fraction": round(terminal, 4), "finite": bool(finite),
    }


def to_markdown(rows, meta):
    lines = [
        f"Measured {meta['date']} on {meta['machine']} ({meta['device']}), jax {meta['jax']}, "
        f"mujoco {meta['mujoco']}; load average before the run: {meta['load_before']}, "
        f"after: {meta['load_after']}.",
        "",
        "| env | model | batch | compile s | steps/s | fast / gym | mean reward/step (random) | terminal fraction |",
        "|---|---|---|---|---|---|---|---|",
    ]
    by_key = {(r["env"], r["model"], r["batch"]): r for r in rows}
    for r in rows:
        gym = by_key.get((r["env"], "gym", r["batch"]))
        ratio = f"{r['steps_per_s'] / gym['steps_per_s']:.1f}x" if gym and r["model"] == "fast" else ""
        lines.append(
            f"| {r['env']} | {r['model']} | {r['batch']} | {r['compile_s']} | {r['steps_per_s']:.0f} | "
            f"{ratio} | {r['mean_reward']} | {r['terminal_fraction']} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=list(envs.ENV_NAMES), metavar="ENV",
                        help=f"envs to measure (default: all of {', '.join(envs.ENV_NAMES)})")
    parser.add_argument("--models", nargs="+", default=list(envs.MODELS), choices=list(envs.MODELS))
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
        for model in args.models:
            for batch, steps in ((1, args.steps), (128, args.batch_steps)):
                row = measure(name, model, batch, steps, args.repeats)
                rows.append(row)
                print(json.dumps(row), flush=True)
    meta["load_after"] = load()
    os.makedirs(args.out, exist_ok=True)
    rundir.write_json(os.path.join(args.out, "env_speed.json"), {"meta": meta, "rows": rows})
    text = to_markdown(rows, meta)
    rundir.write_text(os.path.join(args.out, "env_speed.md"), text)
    print(text)


if __name__ == "__main__":
    main()
