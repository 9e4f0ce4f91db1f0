"""What training N values of one setting as one vmapped program costs against N separate runs.

For each N of ``--values`` (default 1, 2, 4, 8) x ``--seeds`` seeds, on whatever device JAX picks:

- vmapped: one ``Trainer`` with ``study_values`` for N values of ``--key`` (default ``sac.lr``,
  which sets the actor's, the critics' and the temperature's step sizes), the members points x seeds
  on one vmapped axis;
- separate: one plain ``Trainer`` per value (that value's config, ``--seeds`` seeds), each
  started, compiled and run the same way; their times are summed.

Each run is timed in the parts of ``run.train``'s time: the exploration (``Trainer.start``: its init
and exploration programs compiled and run, ``init_steps`` random-policy steps), the epoch's lowering +
XLA compile (``lower_s + compile_s``), the evaluation's compile (``evaluate_compile_s``), then
``--epochs`` epochs, each with its evaluation, blocked on (``jax.block_until_ready`` on the state,
``jax.device_get`` on the metrics). The steady epoch time is the median of the epochs after the
first. Whole = exploration + both compiles + every epoch, the run's wall time.

The N values are N points of one grid of max(--values) values (log-uniform from ``--low`` to
``--high``, or ``--grid``), at indices round(linspace(0, max - 1, N)): N = 1 takes the low end, N = 2
both ends, and each N's values are grid values, so one separate run per grid value serves every N
that uses it (the run of a value does not depend on which N counts it): the script trains max(--values)
separate runs, not sum(--values). Each separate run's own times are in the JSON (``runs``).

In-process caches. The persistent compilation cache is off here, so every compile is real. Within
one process, jax reuses a traced or compiled program only for the same jitted function object and
the same argument shapes; each run makes its own env (``envs.make``: its jitted reset and step are
new objects) and its Trainer builds its programs from a new ``loop.make_train`` closure, so no
program is reused between runs. Checked (mbpo, inverted_pendulum smoke, one process): the lowered
epoch programs of sac.lr = 1e-4 and 1e-3 differ (the value is a constant baked into each), that of a
second 1e-4 run is the same text as the first's; the evaluation and exploration programs read no
study field and are the same text in every separate run, and yet each run's XLA compile of them took
as long as the first's (eval 20, 19, 16 s; explore 11, 10, 11 s, under load): jax keeps no
in-memory cache of compiled programs across jitted function objects, so every separate run pays all
three programs. With the persistent cache on (as ``ampo train`` has it) runs 2..N would take the
exploration and the evaluation from the cache and compile only their epoch:
``separate_cached_compile_s`` counts that case (every separate epoch compile and one evaluation
compile; the exploration stays in ``explore_s``). A warm-up before the first run (one env reset and
step, compiled and run: ``warm_up_s``) pays the process's one-time costs, which would otherwise fall
on vmapped N = 1.

Prints a markdown table and writes JSON with ``--out`` (the config of the first point, the grid,
every run's times, the machine, ``uptime`` load before and after).

At the defaults the script trains 12 runs (4 studies, 8 separate runs), mostly compiling: 18 min on 2
CPU cores, alone (load 0.3 before, 1.7 after: its own) as beside other work (load 4 falling to 2);
``--values 1,2,4`` trains 7 (about 9 min). ``--quick`` trains 4 small ones.

Usage: python experiments/vmap_study.py [--env hopper] [--algo mbpo] [--preset smoke] [--set KEY=VALUE ...]
       [--key sac.lr] [--low 1e-4] [--high 1e-3] [--values 1,2,4,8] [--seeds 1] [--epochs 3] [--quick] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("AMPO_JAX_CACHE_DIR", "off")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ampo_jax import config as config_lib  # noqa: E402
from ampo_jax import cost, envs, loop, rundir, study  # noqa: E402
from ampo_jax.trainer import Trainer  # noqa: E402
from ampo_jax.bench.harness import load, machine_info, median, ready  # noqa: E402

# On top of the smoke preset (50 real steps an epoch, 2 model trainings of at most 10 passes, 2
# evaluation episodes of 50 steps): the paper's networks and batches, hopper's rollout schedule (k = 1
# until epoch 5), G3 = 5 SAC updates per real step (the paper's 20 makes an epoch 10 s on 2 cores), a
# CPU-sized rollout batch, and model trainings that always run their pass cap (patience = max_passes),
# so every member and every separate run does the same work.
DEFAULT_SETS = {
    "loop.updates_per_step": "5",
    "sac.hidden_sizes": "256,256",
    "sac.batch_size": "256",
    "model.hidden_sizes": "200,200,200,200",
    "model.batch_size": "256",
    "model.patience": "10",
    "mbpo.rollout_batch_size": "1000",
    "mbpo.rollout_schedule": "5,45,1,20",
}
QUICK = dict(values="1,2", epochs=2)  # --quick: the plain smoke preset (no DEFAULT_SETS)


def grid(args) -> list[str]:
    """The value texts of the grid (max(--values) of them), as ``--set`` parses them."""
    size = max(args.values)
    if args.grid:
        texts = [t.strip() for t in args.grid.split(",")]
        if len(texts) < size:
            sys.exit(f"--grid lists {len(texts)} values, --values needs {size}")
        return texts[:size]
    texts = [f"{v:.3g}" for v in np.geomspace(args.low, args.high, size)]
    if len(set(texts)) < size:
        sys.exit(f"--low {args.low} and --high {args.high} give repeated values at 3 digits: {texts}")
    return texts


def indices(n: int, size: int) -> list[int]:
    """Which grid values a study of n values trains: n points spread over the grid, both ends in."""
    return sorted({int(round(i)) for i in np.linspace(0, size - 1, n)})


def warm_up(env_name: str) -> float:
    """Seconds to make the env and compile and run one reset and step: the process's one-time costs
    (the backend's start, MJX's host-side setup), paid here instead of by the first timed run."""
    t = time.perf_counter()
    env = envs.make(env_name)
    ready(env.step(env.reset(jax.random.PRNGKey(0)), jnp.zeros(env.spec.act_dim)))
    return time.perf_counter() - t


def measure(trainer: Trainer, epochs: int) -> dict:
    """Start, compile and run ``epochs`` epochs of ``trainer``; seconds of each part."""
    t0 = time.perf_counter()
    ts = ready(trainer.start())
    explore_s = time.perf_counter() - t0
    compiled = trainer.compile(ts)
    epoch_s, returns = [], None
    for e in range(epochs):
        t = time.perf_counter()
        ts, metrics = compiled(ts, np.int32(e))
        ready(ts)
        metrics = jax.device_get(metrics)
        epoch_s.append(time.perf_counter() - t)
        returns = np.asarray(metrics["eval_return"], np.float64).tolist()  # [members]
    return dict(explore_s=explore_s, compile_s=compiled.lower_s + compiled.compile_s, lower_s=compiled.lower_s,
                xla_compile_s=compiled.compile_s, evaluate_compile_s=compiled.evaluate_compile_s,
                epoch_s=epoch_s, steady_epoch_s=median(epoch_s[1:] or epoch_s),
                whole_s=time.perf_counter() - t0, final_eval_return=returns)


def resolver(args, sets: dict):
    return lambda overrides: config_lib.resolve(args.env, args.algo, args.preset, {**sets, **overrides},
                                                seeds=args.seeds, epochs=args.epochs)


def times_line(what: str, out: dict) -> str:
    """A run's log line: its exploration, compiles and epochs (``measure``)."""
    return (f"{what}: explore {out['explore_s']:.1f} s, compile {out['compile_s']:.1f} + eval "
            f"{out['evaluate_compile_s']:.1f} s, epochs {[round(s, 2) for s in out['epoch_s']]} s")


def vmapped_run(args, sets, values: list[str], log) -> dict:
    st = study.make({args.key: values}, None, "vmap_study")
    configs = study.resolve(st, resolver(args, sets))
    trainer = Trainer(configs[0], envs.from_config(configs[0]), study_values=study.member_values(configs, st.fields, args.seeds))
    out = measure(trainer, args.epochs)
    log(times_line(f"vmapped {len(values)}", out))
    return dict(out, values=values)


def separate_run(args, sets, value: str, log) -> dict:
    cfg = resolver(args, sets)({args.key: value})
    out = measure(Trainer(cfg, envs.from_config(cfg)), args.epochs)
    log(times_line(f"separate {args.key}={value}", out))
    return dict(out, value=value)


def compare(n: int, vm: dict, runs: list[dict]) -> dict:
    """One row: the vmapped study of n values against the sum of its values' separate runs."""
    total = lambda name: sum(r[name] for r in runs)  # noqa: E731
    vm_compile = vm["compile_s"] + vm["evaluate_compile_s"]
    sep_compile = total("compile_s") + total("evaluate_compile_s")
    row = dict(
        n=n, values=vm["values"],
        vmapped_explore_s=vm["explore_s"], vmapped_compile_s=vm["compile_s"],
        vmapped_evaluate_compile_s=vm["evaluate_compile_s"], vmapped_epoch_s=vm["steady_epoch_s"],
        vmapped_whole_s=vm["whole_s"],
        separate_explore_s=total("explore_s"), separate_compile_s=total("compile_s"),
        separate_evaluate_compile_s=total("evaluate_compile_s"), separate_epoch_s=total("steady_epoch_s"),
        separate_whole_s=total("whole_s"),
        # the persistent cache on: one exploration and one evaluation compile serve every separate run
        separate_cached_compile_s=total("compile_s") + runs[0]["evaluate_compile_s"],
        per_value_epoch_s=vm["steady_epoch_s"] / n,
    )
    row.update(
        compile_saved_s=sep_compile - vm_compile,
        compile_ratio=sep_compile / vm_compile,
        epoch_compile_ratio=row["separate_compile_s"] / row["vmapped_compile_s"],
        cached_compile_ratio=row["separate_cached_compile_s"] / vm_compile,
        epoch_ratio=row["separate_epoch_s"] / row["vmapped_epoch_s"],
        whole_ratio=row["separate_whole_s"] / row["vmapped_whole_s"],
    )
    return row


def table(res: dict) -> list[str]:
    c = res["config"]
    lines = [f"{c['algo']} {c['env']}, {res['key']} x {res['seeds']} seed(s), {res['epochs']} epochs "
             f"({c['loop']['epoch_length']} real steps each); {res['machine']['cpu']}, {res['machine']['cpu_count']} "
             f"cpus, {res['device']}; load before {res['load_before']}, after {res['load_after']}", "",
             "| N | compile s vmapped (epoch + eval) | compile s separate | saved s | separate / vmapped | "
             "epoch s vmapped | epoch s separate (sum) | per value s | separate / vmapped | "
             "whole s vmapped | whole s separate | separate / vmapped |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(
            f"| {r['n']} | {r['vmapped_compile_s']:.1f} + {r['vmapped_evaluate_compile_s']:.1f} | "
            f"{r['separate_compile_s']:.1f} + {r['separate_evaluate_compile_s']:.1f} | {r['compile_saved_s']:.1f} | "
            f"{r['compile_ratio']:.2f}x | {r['vmapped_epoch_s']:.2f} | {r['separate_epoch_s']:.2f} | "
            f"{r['per_value_epoch_s']:.2f} | {r['epoch_ratio']:.2f}x | {r['vmapped_whole_s']:.1f} | "
            f"{r['separate_whole_s']:.1f} | {r['whole_ratio']:.2f}x |")
    lines += ["", "Whole: exploration (init + explore compiled and run) + both compiles + every epoch. With the "
              "persistent cache on, the separate runs would share one exploration and one evaluation compile: "
              "compile s separate would be " + ", ".join(
                  f"{r['separate_cached_compile_s']:.1f} (N = {r['n']}, {r['cached_compile_ratio']:.2f}x)"
                  for r in res["rows"]) + "."]
    return lines


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="hopper")
    ap.add_argument("--algo", default="mbpo")
    ap.add_argument("--preset", default="smoke")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config override on top of the defaults (DEFAULT_SETS; none with --quick); repeatable")
    ap.add_argument("--key", default="sac.lr", help="the vmapped setting (study.VMAPPABLE, or sac.lr)")
    ap.add_argument("--low", type=float, default=1e-4, help="the grid's low end (log-uniform grid)")
    ap.add_argument("--high", type=float, default=1e-3, help="the grid's high end")
    ap.add_argument("--grid", default=None, help="the grid's values instead, comma-separated (an int key's)")
    ap.add_argument("--values", default="1,2,4,8", help="the study sizes N, comma-separated")
    ap.add_argument("--seeds", type=int, default=1, help="seeds per value")
    ap.add_argument("--epochs", type=int, default=3, help="epochs per run (steady = median after the first)")
    ap.add_argument("--quick", action="store_true", help="N = 1, 2, 2 epochs, the plain preset (a fast check)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args(argv)
    if args.quick:
        args.values, args.epochs = QUICK["values"], QUICK["epochs"]
    args.values = sorted({int(v) for v in args.values.split(",")})
    if args.values[0] < 1 or args.epochs < 1 or args.seeds < 1:
        ap.error("--values, --epochs and --seeds must be >= 1")
    return args


def main(argv=None, log=print) -> dict:
    args = parse_args(argv)
    sets = {} if args.quick else dict(DEFAULT_SETS)
    sets.update(config_lib.parse_overrides(args.set))
    study.check_overrides(study.make({args.key: ["0"]}, None, "--key"), sets)
    values = grid(args)
    cfg = resolver(args, sets)({})
    res = dict(machine=machine_info(), device=str(jax.devices()[0]), jax=jax.__version__, load_before=load(),
               argv=sys.argv[1:] if argv is None else list(argv), key=args.key, grid=values, seeds=args.seeds,
               epochs=args.epochs, sets=sets, config=config_lib.to_dict(cfg),
               memory_per_member=cost.memory(cfg, envs.from_config(cfg)))
    t0 = time.perf_counter()
    res["warm_up_s"] = warm_up(args.env)
    separate, vmapped = {}, {}
    for n in args.values:
        chosen = [values[i] for i in indices(n, len(values))]
        vmapped[n] = vmapped_run(args, sets, chosen, log)
        for v in chosen:
            if v not in separate:
                separate[v] = separate_run(args, sets, v, log)
    res["rows"] = [compare(n, vmapped[n], [separate[v] for v in vmapped[n]["values"]]) for n in args.values]
    res["runs"] = dict(vmapped={str(n): r for n, r in vmapped.items()}, separate=separate)
    res["wall_s"] = time.perf_counter() - t0
    res["load_after"] = load()
    log("\n".join(table(res)))
    log(f"script wall time {res['wall_s']:.0f} s")
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        rundir.write_json(args.out, res)
    return res


if __name__ == "__main__":
    main()
