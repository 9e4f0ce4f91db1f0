"""The ``ampo`` command line (also ``python -m ampo_jax``). Thin: parse, resolve the config, hand over."""

from __future__ import annotations

import argparse
import os
import sys

from ampo_jax import config as config_lib
from ampo_jax import exits
from ampo_jax.envs import ENV_NAMES


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit code 2."""

    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(exits.USAGE)


def ab_units() -> tuple:
    from ampo_jax.bench.ab import UNITS

    return UNITS


def _set_keys_help() -> str:
    cfg = config_lib.Config()
    lines = ["--set keys (defaults shown before the preset and env tables apply):"]
    for name in config_lib.field_names(cfg):
        if name not in ("env", "algo", "preset"):
            lines.append(f"  {name} = {config_lib.get_field(cfg, name)!r}")
    for alias, targets in config_lib.ALIASES.items():
        lines.append(f"  {alias} sets {', '.join(targets)}")
    return "\n".join(lines)


def _non_negative(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _devices(text: str):
    if text == "all":
        return text
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer or 'all', got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ampo", description="AMPO, MBPO and SAC in JAX with MJX environments.",
                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    train = sub.add_parser(
        "train", help="train seeds of one algorithm on one env, side by side in one compiled program",
        formatter_class=lambda prog: argparse.RawDescriptionHelpFormatter(prog, max_help_position=32),
        epilog=_set_keys_help())
    train.add_argument("--env", metavar="ENV", help=f"one of: {', '.join(ENV_NAMES)} (required unless --resume)")
    train.add_argument("--algo", default="sac", metavar="ALGO",
                       help=f"one of: {', '.join(config_lib.ALGOS)} (default: sac)")
    train.add_argument("--seeds", type=int, default=1, help="seeds trained side by side (default: 1)")
    train.add_argument("--seed", type=int, default=0, help="first seed; seed i is SEED + i (default: 0)")
    train.add_argument("--epochs", type=int, default=None,
                       help="epochs to train (default: the preset's: paper table, or 2 for smoke)")
    train.add_argument("--preset", default="paper", choices=config_lib.PRESETS,
                       help="paper: the AMPO paper's settings (pets: the PETS code's planner; slbo: the SLBO "
                       "code's stages); mbpo: the MBPO paper's own G3 and rollout schedule; cpu (pets and slbo "
                       "only): sizes 2 CPU cores can carry; "
                       "smoke: tiny sizes for CI (default: paper)")
    train.add_argument("--out", required=True, metavar="DIR", help="run directory to write")
    train.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="override a config field by dotted name, e.g. sac.lr=1e-4 (repeatable)")
    train.add_argument("--vmap", action="append", default=[], metavar="KEY=V1,V2,...",
                       help="a vmapped study: train these values of a scalar setting (e.g. sac.lr=1e-4,3e-4) "
                       "in one program beside the seeds, one run folder per value in DIR; a schedule value "
                       "(adapt.steps) is a:b:x:y (repeatable; see --vmap-mode)")
    train.add_argument("--vmap-mode", default=None, choices=("zip", "cross"),
                       help="how two or more --vmap keys combine: zip, the i-th values together; cross, "
                       "every combination (required with two or more keys)")
    train.add_argument("--overwrite", action="store_true",
                       help="replace DIR if it holds an earlier run (default: refuse a non-empty DIR)")
    train.add_argument("--resume", action="store_true",
                       help="continue the run in DIR from its last checkpoint: alone (its config.json "
                       "says the rest) or with the run's original arguments")
    train.add_argument("--checkpoint-every", type=_non_negative, default=1, metavar="N",
                       help="checkpoint every N epochs, the last one and on SIGINT; 0: only the last "
                       "and on SIGINT (default: 1)")
    train.add_argument("--progress", default="auto", choices=("auto", "on", "off"),
                       help="live progress lines inside long epochs (phase, env steps, ETA); a program "
                       "with them is not kept in JAX's compilation cache. auto: on unless --preset smoke "
                       "(default: auto)")
    train.add_argument("--devices", type=_devices, default="all", metavar="N|all",
                       help="shard the seeds over N local devices of the default backend (the seeds must "
                       "split evenly); all: every local device, or the most the seeds split over; a run may "
                       "resume on another N (default: all)")

    sweep = sub.add_parser("sweep", help="train every cell (env x algo x variant) of a sweep file; "
                           "finished cells are skipped, started ones resume")
    sweep.add_argument("file", metavar="FILE", help="a sweep file (TOML), e.g. experiments/main.toml")
    sweep.add_argument("--out", required=True, metavar="DIR", help="the sweep's folder: one run folder per cell")
    sweep.add_argument("--size", default="full", choices=("full", "smoke"),
                       help="full: the file's paper-scale cells; smoke: its [smoke] table (default: full)")
    sweep.add_argument("--dry-run", action="store_true",
                       help="print the plan (cells, status, memory, estimated time) and train nothing")
    sweep.add_argument("--checkpoint-every", type=_non_negative, default=1, metavar="N",
                       help="checkpoint every N epochs (default: 1)")
    sweep.add_argument("--progress", default="auto", choices=("auto", "on", "off"),
                       help="live progress lines inside long epochs (default: auto, as for train)")
    sweep.add_argument("--workers", type=int, default=1, metavar="N",
                       help="train up to N cells at once, each in a process of its own pinned to its share "
                       "of the CPUs (default: 1, one after another). On 2 CPU cores 2 workers finish small "
                       "cells about 2x sooner")
    sweep.add_argument("--executor", default="local", metavar="NAME",
                       help="where the cells run: local (this machine; see --workers), submitit (a SLURM job "
                       "array, requeued with resume on preemption or timeout) or ray (a Ray task per cell); "
                       "resources from the file's [cluster] table (default: local)")
    sweep.add_argument("--cluster", dest="cluster", action="append", default=[], metavar="KEY=VALUE",
                       help="set a [cluster] key over the file's, e.g. gpus_per_cell=1 or partition=gpu (repeatable)")
    sweep.add_argument("--ray-address", default=None, metavar="ADDR",
                       help="the Ray cluster of --executor ray (default: $RAY_ADDRESS, else a local Ray)")
    sweep.add_argument("--cell", default=None, metavar="NAME",
                       help="train only this cell (what each worker runs; also for spreading cells "
                       "over machines that share --out: a cell being trained elsewhere is skipped)")

    plot = sub.add_parser("plot", help="PNG figures (learning curves, model losses, compounding error, "
                          "W1, time ratio) from run and sweep folders")
    plot.add_argument("paths", nargs="+", metavar="DIR", help="run folders and sweep folders")
    plot.add_argument("--out", default=None, metavar="DIR",
                      help="where the PNGs go (default: DIR/figures of the first DIR)")
    plot.add_argument("--ci", default="std", choices=("std", "bootstrap"),
                      help="each line's band: std, the mean +- one std over seeds; bootstrap, the "
                      "interquartile mean with its 95%% bootstrap confidence interval (default: std)")
    bench = sub.add_parser("bench", help="throughput per phase (eager, per-step jit, compiled), the PETS planner "
                           "step, seeds scaling, FLOPs against the matmul limit, compile times; writes bench.json "
                           "and bench.md")
    bench.add_argument("--out", required=True, metavar="DIR", help="folder for bench.json and bench.md")
    bench.add_argument("--quick", action="store_true",
                       help="fewer units per mode and seeds 1, 2 only (a few minutes on 2 cores; for CI)")
    bench.add_argument("--env", default="hopper", metavar="ENV",
                       help=f"env of the paper-preset phases and the planner step, one of: {', '.join(ENV_NAMES)} "
                       "(default: hopper)")
    bench.add_argument("--epoch-env", default=None, metavar="ENV",
                       help="env of the smoke-size epoch (per-step vs compiled, seeds scaling, compile "
                       "times) (default: --env; inverted_pendulum with --quick, the fastest to compile)")
    bench.add_argument("--overwrite", action="store_true", help="replace DIR's bench.json and bench.md (ab.json "
                       "and ab.md with --ab)")
    bench.add_argument("--ab", action="append", default=None, metavar="ARM",
                       help="instead of the bench: time --unit under each arm given (one --ab per arm, at least two), "
                       "an arm being XLA_FLAGS and environment variables: --ab='' is the package default; write "
                       "--ab='--flag=v' or --ab flag=v (the leading dashes are added), and NAME=VALUE with an "
                       "upper-case NAME sets that variable (--ab AMPO_JAX_STOCK_THREEFRY=1); "
                       "each measurement a fresh process, arms interleaved; writes "
                       "ab.json and ab.md with min, median, quartiles and a verdict where the arms separate")
    bench.add_argument("--unit", default="model_step", choices=ab_units(),
                       help="with --ab: the unit to time (default: model_step); epoch is a whole epoch program of "
                       "--algo at --preset")
    bench.add_argument("--rounds", type=int, default=8, metavar="N",
                       help="with --ab: fresh processes per arm, interleaved (default: 8)")
    bench.add_argument("--calls", type=int, default=3, metavar="N",
                       help="with --ab: timed calls per process after a warm-up; its value is the best; 0: no "
                       "call, each process's value is its compile, an A/B of compile time (default: 3)")
    bench.add_argument("--algo", default="ampo", choices=config_lib.ALGOS, help="with --ab --unit epoch (default: ampo)")
    bench.add_argument("--preset", default="paper", choices=config_lib.PRESETS,
                       help="with --ab --unit epoch (default: paper)")
    bench.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="with --ab --unit epoch: a config override, as for train")
    bench.add_argument("--seeds", type=int, default=1, metavar="N",
                       help="with --ab --unit epoch: seeds vmapped in the epoch program (default: 1)")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return {"train": _train, "sweep": _sweep, "plot": _plot, "bench": _bench}[args.command](parser, args, argv)


def _carry_out(parser, action, usage_errors: tuple, interrupted: str = "ampo: {}") -> int:
    """Run ``action``: a usage error (raised before anything is written) is one line and exit 2,
    the NaN guard's stop exit 3, a SIGINT stop exit 130."""
    from ampo_jax import run

    try:
        action()
    except usage_errors as err:
        parser.error(str(err))
    except run.NonFiniteError as err:
        sys.stderr.write(f"ampo: error: {err}\n")
        return exits.NONFINITE
    except run.Interrupted as err:
        sys.stderr.write(interrupted.format(err) + "\n")
        return exits.INTERRUPTED
    return 0


def _train(parser, args, argv) -> int:
    from ampo_jax import checkpoint, run, rundir, study

    def action():
        if args.seeds is not None and args.seeds < 1:
            raise config_lib.ConfigError(f"--seeds must be a positive integer, got {args.seeds}")
        if args.epochs is not None and args.epochs < 1:
            raise config_lib.ConfigError(f"--epochs must be a positive integer, got {args.epochs}")
        if args.resume and args.overwrite:
            raise config_lib.ConfigError("--resume continues DIR and --overwrite replaces it: pass one of them")
        if args.env is None and not args.resume:
            raise config_lib.ConfigError("the following arguments are required: --env")
        st = study.parse_cli(args.vmap, args.vmap_mode)
        if args.env is None and rundir.is_study_dir(args.out):
            st, configs = run.load_study(args.out)
        elif args.env is None:
            st, configs = None, [run.load_run_config(args.out)]
        else:
            overrides = config_lib.parse_overrides(args.overrides)

            def resolve(more):
                return config_lib.resolve(args.env, args.algo, args.preset, dict(overrides, **more),
                                          seeds=args.seeds, seed=args.seed, epochs=args.epochs)

            if st is not None:
                study.check_overrides(st, overrides)
            configs = study.resolve(st, resolve) if st is not None else [resolve({})]
        options = dict(overwrite=args.overwrite, resume=args.resume, checkpoint_every=args.checkpoint_every,
                       progress=run.wants_progress(args.progress, configs[0]), devices=args.devices,
                       command=["ampo"] + list(sys.argv[1:] if argv is None else argv))
        if st is None:
            run.train(configs[0], args.out, **options)
        else:
            run.train_study(st, configs, args.out, **options)

    # train raises these before it writes anything: a folder it may not use, a resume it refuses, a
    # run that cannot fit in memory
    return _carry_out(parser, action, (config_lib.ConfigError, run.RunDirError, checkpoint.CheckpointError,
                                       run.MemoryLimitError))


def _sweep(parser, args, argv) -> int:
    from ampo_jax import checkpoint, executors, run, sweep

    def action():
        cluster = executors.parse_cluster_flags(args.cluster)
        if args.dry_run:
            spec, cells = sweep.load(args.file, args.size)
            sweep.check_executor(spec, args.executor, cluster)
            print(sweep.format_plan(sweep.plan_rows(cells, args.out)))
        else:
            sweep.run_sweep(args.file, args.out, size=args.size, progress=args.progress,
                            checkpoint_every=args.checkpoint_every, workers=args.workers, cell=args.cell,
                            executor=args.executor, cluster=cluster, ray_address=args.ray_address)

    return _carry_out(parser, action, (config_lib.ConfigError, sweep.SweepError, executors.ClusterError,
                                       run.RunDirError, run.MemoryLimitError, checkpoint.CheckpointError),
                      interrupted="ampo: sweep stopped: {}; the same command resumes the sweep")


def _plot(parser, args, argv) -> int:
    from ampo_jax import plot

    out = args.out or os.path.join(args.paths[0], "figures")
    try:
        written = plot.plot(args.paths, out, ci=args.ci)
    except plot.PlotError as err:
        parser.error(str(err))
    return 0 if written else 1


def _bench(parser, args, argv) -> int:
    from ampo_jax import bench

    try:
        if args.ab is not None:
            from ampo_jax.bench import ab

            try:
                overrides = config_lib.parse_overrides(args.overrides)
            except config_lib.ConfigError as err:
                raise bench.BenchError(str(err)) from None
            ab.run_ab(args.out, args.ab, args.unit, env_name=args.env, rounds=args.rounds, calls=args.calls,
                      algo=args.algo, preset=args.preset, overrides=overrides, seeds=args.seeds,
                      overwrite=args.overwrite)
        else:
            from ampo_jax.bench import suite

            suite.run_bench(args.out, quick=args.quick, env_name=args.env, epoch_env=args.epoch_env,
                            overwrite=args.overwrite)
    except bench.BenchError as err:
        parser.error(str(err))
    return 0


if __name__ == "__main__":
    sys.exit(main())
