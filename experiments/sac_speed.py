"""Speed of one SAC update at hopper sizes (obs 11, act 3), paper network (2 x 256 ReLU), batch 256.

Measures, on whatever device JAX picks (CPU unless a GPU is visible):
  1. updates/s of ``sac.update`` jitted and called once per update from Python (the batches are
     already on the device, cycled from a small pool, so no host transfer is timed);
  2. updates/s of N updates inside one ``lax.scan`` (the compiled way the epoch runs them; the N
     batches are an input array [N, 256, ...]);
  3. compile time of each, separately (``jit(...).lower(...).compile()``);
  4. FLOPs per update from XLA's cost analysis (and the analytic matmul count
     ``sac.flops_per_update``), the achieved GFLOP/s, and in the same run the GFLOP/s of two plain
     float32 matmul chains: 2048 x 2048 (large) and 256 x 256 (the width and batch of SAC's layers),
     with the ratio achieved / matmul;
  5. ``uptime`` load before and after.

Usage: python experiments/sac_speed.py [--python-updates 300] [--scan-updates 500] [--repeats 3] [--out FILE]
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

from ampo_jax import sac  # noqa: E402
from ampo_jax.bench.harness import compile_timed, cpu_name, load, matmul_gflops, median, ready, time_calls  # noqa: E402
from ampo_jax.bench.harness import xla_flops as flops  # noqa: E402
from ampo_jax.buffers import Transition  # noqa: E402

OBS, ACT = 11, 3  # hopper


def random_batches(key, n, batch):
    """n random batches stacked: each field [n, batch, ...] (cost does not depend on the values)."""
    ks = jax.random.split(key, 5)
    return Transition(
        obs=jax.random.normal(ks[0], (n, batch, OBS)),
        act=jax.random.uniform(ks[1], (n, batch, ACT), minval=-1.0, maxval=1.0),
        reward=jax.random.normal(ks[2], (n, batch)),
        next_obs=jax.random.normal(ks[3], (n, batch, OBS)),
        terminated=(jax.random.uniform(ks[4], (n, batch)) < 0.01).astype(jnp.float32),
    )


def single_updates(res, state, cfg, args):
    """1. A jitted single update called from Python on batches already on the device."""
    B = cfg.batch_size
    pool = random_batches(jax.random.PRNGKey(2), 8, B)
    pool = [jax.tree.map(lambda x: x[i], pool) for i in range(8)]  # 8 device batches, cycled
    key = jax.random.PRNGKey(1)
    update = functools.partial(sac.update, config=cfg)
    c1, res["single_compile_s"] = compile_timed(update, state, pool[0], key)
    res["xla_gflop_per_update"] = flops(c1) / 1e9
    res["analytic_matmul_gflop_per_update"] = sac.flops_per_update(OBS, ACT, cfg) / 1e9
    keys = list(jax.random.split(jax.random.PRNGKey(3), max(args.python_updates, 20)))
    s = state
    for i in range(20):  # warm-up
        s, _ = c1(s, pool[i % 8], keys[i])
    ready(s)

    def repeat():
        nonlocal s
        for i in range(args.python_updates):
            s, m = c1(s, pool[i % 8], keys[i])
        return s, m

    ts = time_calls(repeat, args.repeats)
    res["single_s_per_repeat"] = ts
    res["single_updates_per_s"] = args.python_updates / median(ts)


def scan_updates(res, state, cfg, args):
    """2. N updates inside one lax.scan."""
    N = args.scan_updates
    batches = random_batches(jax.random.PRNGKey(4), N, cfg.batch_size)
    scan_keys = jax.random.split(jax.random.PRNGKey(5), N)

    def run(state, batches, keys):
        def body(state, xs):
            state, m = sac.update(state, xs[0], xs[1], cfg)
            return state, m
        state, ms = jax.lax.scan(body, state, (batches, keys))
        return state, jax.tree.map(jnp.mean, ms)  # metrics leave as means, not per-update stacks

    c2, res["scan_compile_s"] = compile_timed(run, state, batches, scan_keys)
    # XLA's cost analysis counts a while-loop body once, not times its trip count: this is the
    # whole scan program's count, about one update's, recorded only to show that.
    res["scan_program_xla_gflop"] = flops(c2) / 1e9
    ready(c2(state, batches, scan_keys))  # warm-up
    out = [state, None]

    def repeat():
        out[:] = c2(out[0], batches, scan_keys)
        return out

    ts = time_calls(repeat, args.repeats)
    res["scan_updates"] = N
    res["scan_s_per_repeat"] = ts
    res["scan_updates_per_s"] = N / median(ts)
    res["scan_final_metrics"] = {k: float(v) for k, v in out[1].items()}


def report(res, args):
    g, N = res["xla_gflop_per_update"], res["scan_updates"]
    print(f"device {res['device']}  jax {res['jax']}  cpus {res['cpus']}")
    print(f"load before: {res['load_before']}\nload after:  {res['load_after']}")
    print(f"FLOPs/update: XLA {g:.3f} GFLOP (whole scan program {res['scan_program_xla_gflop']:.3f}: loop body counted once); "
          f"analytic matmul {res['analytic_matmul_gflop_per_update']:.3f} GFLOP")
    print(f"single jitted update from Python: {res['single_updates_per_s']:.1f} updates/s "
          f"({res['single_gflops']:.1f} GFLOP/s); compile {res['single_compile_s']:.2f} s; "
          f"repeats {[round(x, 3) for x in res['single_s_per_repeat']]} s per {args.python_updates}")
    print(f"{N} updates in one lax.scan: {res['scan_updates_per_s']:.1f} updates/s "
          f"({res['scan_gflops']:.1f} GFLOP/s); compile {res['scan_compile_s']:.2f} s; "
          f"repeats {[round(x, 3) for x in res['scan_s_per_repeat']]} s per {N}")
    for name in ("2048", "256"):
        mm = res[f"matmul_{name}"]
        print(f"matmul chain {name}x{name} x{mm['chain']}: {mm['gflops']:.1f} GFLOP/s "
              f"(median {mm['s'] * 1e3:.1f} ms for {mm['gflop']:.2f} GFLOP); "
              f"SAC scan / this = {res[f'scan_over_matmul_{name}']:.2f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--python-updates", type=int, default=300, help="timed Python-loop updates per repeat")
    ap.add_argument("--scan-updates", type=int, default=500, help="updates inside one lax.scan")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats of each variant (median reported)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args()

    cfg = sac.SACConfig()
    res = dict(device=str(jax.devices()[0]), jax=jax.__version__, cpus=os.cpu_count(), machine=cpu_name(),
               load_before=load(), obs_dim=OBS, act_dim=ACT, batch=cfg.batch_size, hidden=list(cfg.hidden_sizes))
    state = jax.jit(sac.init, static_argnums=(1, 2, 3))(jax.random.PRNGKey(0), OBS, ACT, cfg)
    single_updates(res, state, cfg, args)
    scan_updates(res, state, cfg, args)

    # ----- 3. achieved vs plain matmul GFLOP/s ----------------------------------------------------
    g = res["xla_gflop_per_update"]
    res["single_gflops"] = g * res["single_updates_per_s"]
    res["scan_gflops"] = g * res["scan_updates_per_s"]
    res["matmul_2048"] = matmul_gflops(2048, 4, args.repeats)
    res["matmul_256"] = matmul_gflops(256, 64, 10 * args.repeats)
    for name in ("2048", "256"):
        res[f"scan_over_matmul_{name}"] = res["scan_gflops"] / res[f"matmul_{name}"]["gflops"]
    res["load_after"] = load()
    report(res, args)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
