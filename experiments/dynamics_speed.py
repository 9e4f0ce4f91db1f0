"""Speed of the dynamics model at hopper sizes (obs 11, act 3), paper network (7 x 4 x 200, batch 256).

Measures, on whatever device JAX picks (CPU unless a GPU is visible):
  1. model training: samples/s = minibatch steps x 256 x 7 members / s, for a fixed number of passes
     (early stopping disabled so every run does the same work), compile time reported separately;
  2. model rollout step at batch 100,000: grouped elites (``dynamics.step``) versus all members for
     every sample (``dynamics.step_all_members``, the reference code's way), samples/s;
  3. the FLOP ratio of those two programs from XLA's cost analysis.

Usage: python experiments/dynamics_speed.py [--size 50000] [--passes 2] [--batch 100000] [--out FILE]
The persistent compilation cache is turned off here so compile times are real.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

os.environ.setdefault("AMPO_JAX_CACHE_DIR", "off")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ampo_jax import dynamics as dyn  # noqa: E402

OBS, ACT = 11, 3  # hopper


def load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def flops(compiled) -> float:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0]
    return float(ca["flops"])


def timed(fn, *args, repeats=1):
    """Median wall time of ``repeats`` calls (results blocked on)."""
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), ts


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=50_000, help="real transitions in the buffer (= capacity)")
    ap.add_argument("--passes", type=int, default=2, help="passes per timed training")
    ap.add_argument("--batch", type=int, default=100_000, help="rollout batch")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per rollout variant")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args()

    res = dict(device=str(jax.devices()[0]), jax=jax.__version__, cpus=os.cpu_count(),
               machine=platform.processor() or platform.machine(), load_before=load())
    rng = np.random.default_rng(0)
    f32 = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)

    # ----- 1. model training ----------------------------------------------------------------------
    cfg = dyn.DynamicsConfig(max_passes=args.passes, patience=args.passes)  # always `passes` passes
    state = dyn.init(jax.random.PRNGKey(0), OBS, ACT, cfg)
    n = args.size
    data = dyn.Transitions(obs=f32(n, OBS), act=f32(n, ACT), reward=f32(n), next_obs=f32(n, OBS))
    size = jnp.int32(n)
    train = jax.jit(dyn.train, static_argnames="config")
    t = time.perf_counter()
    compiled = train.lower(state, data, size, jax.random.PRNGKey(1), config=cfg).compile()
    res["train_compile_s"] = time.perf_counter() - t
    jax.block_until_ready(compiled(state, data, size, jax.random.PRNGKey(1)))  # warm-up
    t = time.perf_counter()
    _, m = jax.block_until_ready(compiled(state, data, size, jax.random.PRNGKey(2)))
    dt = time.perf_counter() - t
    steps = int(m["grad_steps"])
    res.update(train_size=n, train_passes=int(m["passes"]), train_grad_steps=steps, train_s=dt,
               train_ms_per_step=1e3 * dt / steps,
               train_samples_per_s=steps * cfg.batch_size * cfg.ensemble_size / dt)

    # ----- 2./3. rollout step ---------------------------------------------------------------------
    B = args.batch
    obs, act, key = f32(B, OBS), f32(B, ACT), jax.random.PRNGKey(3)
    for name, fn in (("grouped", dyn.step), ("all_members", dyn.step_all_members)):
        t = time.perf_counter()
        c = jax.jit(fn).lower(state, obs, act, key).compile()
        res[f"step_{name}_compile_s"] = time.perf_counter() - t
        res[f"step_{name}_gflop"] = flops(c) / 1e9
        jax.block_until_ready(c(state, obs, act, key))  # warm-up
        med, ts = timed(c, state, obs, act, key, repeats=args.repeats)
        res[f"step_{name}_s"] = med
        res[f"step_{name}_s_all"] = ts
        res[f"step_{name}_samples_per_s"] = B / med
    res["step_batch"] = B
    res["flop_ratio_all_over_grouped"] = res["step_all_members_gflop"] / res["step_grouped_gflop"]
    res["speedup_grouped"] = res["step_all_members_s"] / res["step_grouped_s"]
    res["load_after"] = load()

    print(f"device {res['device']}  jax {res['jax']}  cpus {res['cpus']}  "
          f"load(1/5/15 min) before {res['load_before']}  after {res['load_after']}")
    print(f"train: size {n}, {res['train_passes']} passes, {steps} minibatch steps in {dt:.2f} s "
          f"({res['train_ms_per_step']:.2f} ms/step) -> {res['train_samples_per_s']:,.0f} samples/s; "
          f"compile {res['train_compile_s']:.2f} s")
    for name in ("grouped", "all_members"):
        print(f"step {name:11s}: batch {B}, {res[f'step_{name}_s'] * 1e3:.1f} ms (median of {args.repeats}) "
              f"-> {res[f'step_{name}_samples_per_s']:,.0f} samples/s; {res[f'step_{name}_gflop']:.2f} GFLOP; "
              f"compile {res[f'step_{name}_compile_s']:.2f} s")
    print(f"FLOPs all-members / grouped = {res['flop_ratio_all_over_grouped']:.2f}; "
          f"wall-time speedup = {res['speedup_grouped']:.2f}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
