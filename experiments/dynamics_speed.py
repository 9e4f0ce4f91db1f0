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
import functools
import json
import os

os.environ.setdefault("AMPO_JAX_CACHE_DIR", "off")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ampo_jax import dynamics as dyn
from ampo_jax import model_training as mt  # noqa: E402
from ampo_jax.bench.harness import call_timed, compile_timed, cpu_name, load, median, ready, time_calls, xla_flops  # noqa: E402
from ampo_jax.buffers import Transition  # noqa: E402

OBS, ACT = 11, 3  # hopper


def train_speed(res, args, f32):
    """1. A model training held at ``--passes`` passes: samples/s, compile apart."""
    cfg = dyn.DynamicsConfig(max_passes=args.passes, patience=args.passes)  # always `passes` passes
    state = dyn.init(jax.random.PRNGKey(0), OBS, ACT, cfg)
    n = args.size
    data = Transition(obs=f32(n, OBS), act=f32(n, ACT), reward=f32(n), next_obs=f32(n, OBS),
                      terminated=jnp.zeros((n,)))
    size = jnp.int32(n)
    compiled, res["train_compile_s"] = compile_timed(functools.partial(mt.train, config=cfg), state, data, size,
                                                     jax.random.PRNGKey(1))
    ready(compiled(state, data, size, jax.random.PRNGKey(1)))  # warm-up
    (_, m), dt = call_timed(lambda: compiled(state, data, size, jax.random.PRNGKey(2)))
    steps = int(m["grad_steps"])
    res.update(train_size=n, train_passes=int(m["passes"]), train_grad_steps=steps, train_s=dt,
               train_ms_per_step=1e3 * dt / steps,
               train_samples_per_s=steps * cfg.batch_size * cfg.ensemble_size / dt)
    return state


def rollout_speed(res, args, f32, state):
    """2./3. A rollout step at ``--batch``: grouped elites against all members, FLOPs by XLA."""
    B = args.batch
    obs, act, key = f32(B, OBS), f32(B, ACT), jax.random.PRNGKey(3)
    for name, fn in (("grouped", dyn.step), ("all_members", dyn.step_all_members)):
        c, res[f"step_{name}_compile_s"] = compile_timed(fn, state, obs, act, key)
        res[f"step_{name}_gflop"] = xla_flops(c) / 1e9
        ready(c(state, obs, act, key))  # warm-up
        ts = time_calls(lambda: c(state, obs, act, key), args.repeats)
        res[f"step_{name}_s"] = median(ts)
        res[f"step_{name}_s_all"] = ts
        res[f"step_{name}_samples_per_s"] = B / median(ts)
    res["step_batch"] = B
    res["flop_ratio_all_over_grouped"] = res["step_all_members_gflop"] / res["step_grouped_gflop"]
    res["speedup_grouped"] = res["step_all_members_s"] / res["step_grouped_s"]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=50_000, help="real transitions in the buffer (= capacity)")
    ap.add_argument("--passes", type=int, default=2, help="passes per timed training")
    ap.add_argument("--batch", type=int, default=100_000, help="rollout batch")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per rollout variant")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args()

    res = dict(device=str(jax.devices()[0]), jax=jax.__version__, cpus=os.cpu_count(), machine=cpu_name(),
               load_before=load())
    rng = np.random.default_rng(0)
    f32 = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)  # noqa: E731
    state = train_speed(res, args, f32)
    rollout_speed(res, args, f32, state)
    res["load_after"] = load()
    n, steps, dt, B = res["train_size"], res["train_grad_steps"], res["train_s"], res["step_batch"]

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
