"""Seeds scaling and training epochs at a paper preset on one accelerator, within a time budget.

Part 1, seeds scaling: for each count in ``--seeds`` (default 1,2,4,8,16), in a child process of its
own (so each count's peak memory is its own, and one that runs out of memory does not end the rest):
the initial exploration, the epoch program's compile (lowering + XLA, cold: each child starts with an
empty compilation cache), then epochs 0 and 1 (epoch 0 adapts for the AMPO variants; epoch 1 is
the steady state before the adaptation stop epoch), and the device's peak memory (``memory_stats``;
peak RSS on a CPU). A count is skipped when the time left is less than twice what the last count
took.

Part 2, training: ``ampo train`` of ``--train-seeds`` seeds (default: the largest count that ran)
for as many epochs as fit in the time left (``--train-epochs`` at most), killed at the budget; its
metrics.csv gives the epochs done and the eval return per epoch.

Writes OUT/gpu_scaling.json and OUT/gpu_scaling.md (the tables docs/benchmarks.md takes), and prints
each line as it goes. On a CPU, try it at the smoke preset:

    python experiments/gpu_scaling.py --out runs/gpu --env inverted_pendulum --preset smoke --seeds 1,2 --budget-s 600

Usage: python experiments/gpu_scaling.py --out DIR [--env hopper] [--algo ampo] [--preset paper]
       [--seeds 1,2,4,8,16] [--budget-s 780] [--train-seeds N] [--train-epochs 100]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time

CHILD_FLAG = "--child"


def child(spec: dict) -> dict:
    """One seed count: exploration, compile, epochs 0 and 1, peak memory."""
    import jax

    from ampo_jax import config as config_lib, cost, envs
    from ampo_jax.trainer import Trainer
    from ampo_jax.bench import harness

    cfg = config_lib.resolve(spec["env"], spec["algo"], spec["preset"], seeds=spec["seeds"])
    env = envs.from_config(cfg)
    trainer = Trainer(cfg, env)
    t = time.perf_counter()
    ts = harness.ready(trainer.start())
    start_s = time.perf_counter() - t
    program = trainer.compile(ts)
    epochs = []
    for e in range(2):
        t = time.perf_counter()
        ts, metrics = harness.ready(program(ts, jax.numpy.int32(e)))
        epochs.append(time.perf_counter() - t)
    device = jax.devices()[0]
    return dict(seeds=cfg.seeds, device=f"{device.platform} {device.device_kind}", start_s=start_s,
                lower_s=program.lower_s, compile_s=program.compile_s, evaluate_compile_s=program.evaluate_compile_s,
                epoch0_s=epochs[0], epoch1_s=epochs[1], state_bytes=cost.nbytes(ts),
                device_peak_bytes=harness.device_peak_bytes(), peak_rss_bytes=harness.peak_rss(),
                eval_return=[float(x) for x in metrics["eval_return"]])


def run_child(spec: dict, timeout: float) -> dict:
    env = dict(os.environ, AMPO_JAX_CACHE_DIR=tempfile.mkdtemp(prefix="gpu_scaling_cache_"))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    try:
        proc = subprocess.run([sys.executable, __file__, CHILD_FLAG, json.dumps(spec)], env=env,
                              capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return dict(seeds=spec["seeds"], error=f"over the {timeout:.0f} s left")
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        return dict(seeds=spec["seeds"], error=f"exit {proc.returncode}: {tail[:300]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def mib(n) -> str:
    return "-" if n is None else f"{n / 2 ** 20:,.0f}"


def scaling_table(rows: list) -> list[str]:
    ok = [r for r in rows if "error" not in r]
    base = ok[0]["epoch1_s"] / ok[0]["seeds"] if ok else None
    lines = ["| seeds | exploration s | compile s (lower + XLA) | eval compile s | epoch 0 s | epoch 1 s | "
             "s per seed-epoch | vs 1 seed per seed | peak device MiB | peak RSS MiB | state MiB |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['seeds']} | {r['error']} |||||||||")
            continue
        per = r["epoch1_s"] / r["seeds"]
        lines.append(f"| {r['seeds']} | {r['start_s']:.1f} | {r['lower_s'] + r['compile_s']:.1f} | "
                     f"{r['evaluate_compile_s']:.1f} | {r['epoch0_s']:.1f} | {r['epoch1_s']:.1f} | {per:.2f} | "
                     f"{base / per:.2f}x | {mib(r['device_peak_bytes'])} | {mib(r['peak_rss_bytes'])} | "
                     f"{mib(r['state_bytes'])} |")
    return lines


def train(args, seeds: int, budget: float) -> dict:
    """``ampo train`` for as many epochs as fit in ``budget`` seconds: epochs done, eval returns."""
    out = os.path.join(args.out, f"train_{args.env}_{args.algo}_{seeds}seeds")
    cmd = [sys.executable, "-m", "ampo_jax", "train", "--env", args.env, "--algo", args.algo, "--preset",
           args.preset, "--seeds", str(seeds), "--epochs", str(args.train_epochs), "--out", out, "--overwrite",
           "--checkpoint-every", "0", "--progress", "off"]
    t = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=budget)
        code, tail = proc.returncode, (proc.stdout + proc.stderr).strip().splitlines()[-1:]
    except subprocess.TimeoutExpired:
        code, tail = None, ["stopped at the time budget"]
    wall = time.perf_counter() - t
    rows = []
    if os.path.exists(os.path.join(out, "metrics.csv")):
        with open(os.path.join(out, "metrics.csv")) as f:
            rows = list(csv.DictReader(f))
    times = []
    if os.path.exists(os.path.join(out, "times.csv")):
        with open(os.path.join(out, "times.csv")) as f:
            times = [float(r["epoch_time_s"]) for r in csv.DictReader(f)]
    by_epoch = {}
    for r in rows:
        by_epoch.setdefault(int(r["epoch"]), []).append(float(r["eval_return"]))
    return dict(seeds=seeds, command=" ".join(cmd[1:]), exit=code, last_line=tail[0] if tail else "",
                wall_s=wall, epochs_done=len(by_epoch), epoch_times_s=times,
                eval_return_mean=[sum(v) / len(v) for _, v in sorted(by_epoch.items())])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--env", default="hopper")
    parser.add_argument("--algo", default="ampo")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--seeds", default="1,2,4,8,16")
    parser.add_argument("--budget-s", type=float, default=780.0, help="wall seconds for both parts")
    parser.add_argument("--train-seeds", type=int, default=None)
    parser.add_argument("--train-epochs", type=int, default=100)
    args = parser.parse_args()
    try:
        counts = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    if not counts or min(counts) < 1:
        parser.error(f"--seeds must be positive, got {args.seeds!r}")
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    left = lambda: args.budget_s - (time.perf_counter() - t0)  # noqa: E731
    rows, last = [], 0.0
    for n in counts:
        if left() < 2 * last:
            rows.append(dict(seeds=n, error=f"skipped: {left():.0f} s left, the last count took {last:.0f} s"))
            print(rows[-1], flush=True)
            continue
        t = time.perf_counter()
        rows.append(run_child(dict(env=args.env, algo=args.algo, preset=args.preset, seeds=n), max(left(), 1.0)))
        last = time.perf_counter() - t
        print(json.dumps(rows[-1]), flush=True)
    ran = [r["seeds"] for r in rows if "error" not in r]
    result = dict(env=args.env, algo=args.algo, preset=args.preset, budget_s=args.budget_s, scaling=rows)
    seeds = args.train_seeds or (max(ran) if ran else None)
    if seeds and left() > 60:
        result["train"] = train(args, seeds, left())
        print(json.dumps(result["train"]), flush=True)
    with open(os.path.join(args.out, "gpu_scaling.json"), "w") as f:
        json.dump(result, f, indent=1)
    lines = [f"{args.algo} on {args.env}, {args.preset} preset, device: "
             f"{next((r['device'] for r in rows if 'device' in r), '?')}", ""] + scaling_table(rows)
    if "train" in result:
        tr = result["train"]
        lines += ["", f"training, {tr['seeds']} seed(s): {tr['epochs_done']} epochs in {tr['wall_s']:.0f} s "
                  f"(epoch times {', '.join(f'{s:.1f}' for s in tr['epoch_times_s'])} s); eval return per epoch "
                  f"(mean over seeds) {', '.join(f'{v:.0f}' for v in tr['eval_return_mean'])}"]
    with open(os.path.join(args.out, "gpu_scaling.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == CHILD_FLAG:
        import ampo_jax  # noqa: F401  (its XLA flags and cache settings, before jax starts)

        print(json.dumps(child(json.loads(sys.argv[2]))))
    else:
        main()
