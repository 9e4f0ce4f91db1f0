"""Whole-epoch time of an algorithm over MBPO's, in one process, at chosen epoch indices.

Compiles each algorithm's epoch program (1 seed), runs the initial exploration, then times the
epoch program at each ``--epochs`` index ``--repeats`` times (best kept), each call on the state the
previous one left. Model trainings are capped at ``--set model.max_passes=N`` by default (5) so that
both algorithms do the same work outside the adaptation phase (early stopping makes pass counts
data-dependent). MBPO runs with its monitoring critic off (``adapt.monitor=false``): plain MBPO.

Usage: python experiments/epoch_time_ratio.py --env hopper --algo ampo --epochs 0 41 \
           --set loop.updates_per_step=2
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from ampo_jax import config as C
from ampo_jax import envs, loop


def epoch_seconds(algo, env_name, overrides, epochs, repeats):
    cfg = C.resolve(env_name, algo, "paper", overrides)
    trainer = loop.Trainer(cfg, envs.make(env_name))
    ts = jax.block_until_ready(trainer.start())
    t = time.perf_counter()
    program = trainer.epoch.lower(ts, np.int32(0)).compile()
    compile_s = time.perf_counter() - t
    out = {}
    for e in epochs:
        best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            ts, m = program(ts, np.int32(e))
            jax.block_until_ready(m)
            best = min(best, time.perf_counter() - t)
        out[e] = best
    return compile_s, out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="hopper")
    p.add_argument("--algo", default="ampo", choices=C.ADAPTING)
    p.add_argument("--epochs", type=int, nargs="+", default=[0, 41])
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--set", dest="overrides", action="append", default=[])
    args = p.parse_args()
    overrides = {"model.max_passes": "5", **C.parse_overrides(args.overrides)}
    print(f"load before: {os.getloadavg()[0]:.2f}")
    c_m, mbpo = epoch_seconds("mbpo", args.env, {**overrides, "adapt.monitor": "false"}, args.epochs, args.repeats)
    c_a, algo = epoch_seconds(args.algo, args.env, overrides, args.epochs, args.repeats)
    stop = C.resolve(args.env, args.algo, "paper", overrides).adapt.stop_epoch
    print(f"{args.env}, {overrides}; compile: mbpo {c_m:.1f} s, {args.algo} {c_a:.1f} s; stop epoch {stop}")
    print(f"| epoch index | adaptation | mbpo s | {args.algo} s | ratio |")
    print("|---|---|---|---|---|")
    for e in args.epochs:
        print(f"| {e} | {'on' if e <= stop else 'off'} | {mbpo[e]:.2f} | {algo[e]:.2f} | {algo[e] / mbpo[e]:.3f} |")
    print(f"load after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
