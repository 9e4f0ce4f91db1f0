"""The ``ampo`` command line (also ``python -m ampo_jax``). Thin: parse, resolve the config, hand over."""

from __future__ import annotations

import argparse
import sys

from ampo_jax import config as config_lib
from ampo_jax.envs import ENV_NAMES

EXIT_USAGE = 2
EXIT_NONFINITE = 3  # the NaN guard stopped the run


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit code 2."""

    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


def _set_keys_help() -> str:
    cfg = config_lib.Config()
    lines = ["--set keys (defaults shown before the preset and env tables apply):"]
    for name in config_lib.field_names(cfg):
        if name not in ("env", "algo", "preset"):
            lines.append(f"  {name} = {config_lib._get(cfg, name)!r}")
    for alias, targets in config_lib.ALIASES.items():
        lines.append(f"  {alias} sets {', '.join(targets)}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ampo", description="AMPO, MBPO and SAC in JAX with MJX environments.",
                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    train = sub.add_parser(
        "train", help="train seeds of one algorithm on one env, side by side in one compiled program",
        formatter_class=lambda prog: argparse.RawDescriptionHelpFormatter(prog, max_help_position=32),
        epilog=_set_keys_help())
    train.add_argument("--env", required=True, metavar="ENV", help=f"one of: {', '.join(ENV_NAMES)}")
    train.add_argument("--algo", default="sac", metavar="ALGO",
                       help=f"one of: {', '.join(config_lib.ALGOS)} (default: sac)")
    train.add_argument("--seeds", type=int, default=1, help="seeds trained side by side (default: 1)")
    train.add_argument("--seed", type=int, default=0, help="first seed; seed i is SEED + i (default: 0)")
    train.add_argument("--epochs", type=int, default=None,
                       help="epochs to train (default: the preset's: paper table, or 2 for smoke)")
    train.add_argument("--preset", default="paper", choices=config_lib.PRESETS,
                       help="paper: the AMPO paper's settings; mbpo: the MBPO paper's own G3 and rollout "
                       "schedule; smoke: tiny sizes for CI (default: paper)")
    train.add_argument("--out", required=True, metavar="DIR", help="run directory to write")
    train.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="override a config field by dotted name, e.g. sac.lr=1e-4 (repeatable)")
    train.add_argument("--overwrite", action="store_true",
                       help="replace DIR if it holds an earlier run (default: refuse a non-empty DIR)")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return _train(parser, args, argv)  # "train" is the only command so far


def _train(parser, args, argv) -> int:
    from ampo_jax import run

    try:
        if args.seeds is not None and args.seeds < 1:
            raise config_lib.ConfigError(f"--seeds must be a positive integer, got {args.seeds}")
        if args.epochs is not None and args.epochs < 1:
            raise config_lib.ConfigError(f"--epochs must be a positive integer, got {args.epochs}")
        cfg = config_lib.resolve(args.env, args.algo, args.preset, config_lib.parse_overrides(args.overrides),
                                 seeds=args.seeds, seed=args.seed, epochs=args.epochs)
        run.check_out_dir(args.out, args.overwrite)
    except (config_lib.ConfigError, run.RunDirError) as err:
        parser.error(str(err))
    try:
        run.train(cfg, args.out, overwrite=args.overwrite,
                  command=["ampo"] + list(sys.argv[1:] if argv is None else argv))
    except run.MemoryLimitError as err:  # raised before anything is written
        parser.error(str(err))
    except run.NonFiniteError as err:
        sys.stderr.write(f"ampo: error: {err}\n")
        return EXIT_NONFINITE
    return 0


if __name__ == "__main__":
    sys.exit(main())
