"""Whole-epoch time of an algorithm over MBPO's, in one process, at chosen epoch indices.

Compiles each algorithm's epoch program (1 seed), runs the initial exploration, then times the
epoch program at each ``--epochs`` index ``--repeats`` times (best kept), each call on the state the
previous one left. Model trainings are capped at ``--set model.max_passes=N`` by default (5) so that
both algorithms do the same work outside the adaptation phase (early stopping makes pass counts
data-dependent). MBPO runs with its monitoring critic off (``adapt.monitor=false``): plain MBPO.

Usage: python experiments/epoch_time_ratio.py --env hopper --algo ampo --epochs 0 41 \
           --set loop.updates_per_step=2
(``--preset smoke`` for a quick check of the script.)
"""

from __future__ import annotations

import argparse

import numpy as np

from ampo_jax import algorithms, envs, loop
from ampo_jax import config as C
from ampo_jax.trainer import Trainer
from ampo_jax.bench.harness import call_timed, load, ready

ADAPTING = [name for name in algorithms.NAMES if algorithms.get(name).adapts]


def epoch_seconds(algo, env_name, preset, overrides, epochs, repeats):
    """(compile s, {epoch index: best seconds}) of ``algo``'s epoch program, each call on the state the
    previous one left."""
    cfg = C.resolve(env_name, algo, preset, overrides)
    trainer = Trainer(cfg, envs.from_config(cfg))
    ts = ready(trainer.start())
    program, compile_s = call_timed(lambda: trainer.compile(ts))  # the epoch and its evaluation
    out = {}
    for e in epochs:
        best = float("inf")
        for _ in range(repeats):
            (ts, _), s = call_timed(lambda: program(ts, np.int32(e)))
            best = min(best, s)
        out[e] = best
    return compile_s, out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="hopper")
    p.add_argument("--algo", default="ampo", choices=ADAPTING)
    p.add_argument("--preset", default="paper", choices=C.PRESETS)
    p.add_argument("--epochs", type=int, nargs="+", default=[0, 41])
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--set", dest="overrides", action="append", default=[])
    args = p.parse_args()
    overrides = {"model.max_passes": "5", **C.parse_overrides(args.overrides)}
    print(f"load before: {load()}")
    c_m, mbpo = epoch_seconds("mbpo", args.env, args.preset, {**overrides, "adapt.monitor": "false"}, args.epochs,
                              args.repeats)
    c_a, algo = epoch_seconds(args.algo, args.env, args.preset, overrides, args.epochs, args.repeats)
    stop = C.resolve(args.env, args.algo, args.preset, overrides).adapt.stop_epoch
    print(f"{args.env}, {overrides}; compile: mbpo {c_m:.1f} s, {args.algo} {c_a:.1f} s; stop epoch {stop}")
    print(f"| epoch index | adaptation | mbpo s | {args.algo} s | ratio |")
    print("|---|---|---|---|---|")
    for e in args.epochs:
        print(f"| {e} | {'on' if e <= stop else 'off'} | {mbpo[e]:.2f} | {algo[e]:.2f} | {algo[e] / mbpo[e]:.3f} |")
    print(f"load after: {load()}")


if __name__ == "__main__":
    main()
