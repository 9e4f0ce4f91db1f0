"""``run_bench``: every part of ``ampo bench`` in one invocation, then bench.json and bench.md."""

from __future__ import annotations

import os
import time
from typing import Callable, Optional

from ampo_jax import envs
from ampo_jax.bench import BenchError, epochs, harness, phases, plans, report


def check_out_dir(out_dir: str, overwrite: bool) -> None:
    for name in ("bench.json", "bench.md"):
        path = os.path.join(out_dir, name)
        if os.path.exists(path) and not overwrite:
            raise BenchError(f"{path} exists; pass --overwrite to replace it, or another --out")
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise BenchError(f"--out {out_dir} is a file, not a folder")


def check_env(name: str) -> None:
    if name not in envs.ENV_NAMES:
        raise BenchError(f"unknown env {name!r}; valid: {', '.join(envs.ENV_NAMES)}")


def run_bench(out_dir: str, quick: bool = False, env_name: str = "hopper", epoch_env: Optional[str] = None,
              overwrite: bool = False, log: Callable[[str], None] = print) -> dict:
    """Measure everything and write ``out_dir/bench.json`` and ``bench.md`` (``report.write``). The
    phases run at ``env_name``'s paper preset, the planner step on ``env_name`` at the pets presets;
    the epoch parts at ``epoch_env``'s smoke preset (default: inverted_pendulum with ``quick``, else
    ``env_name``)."""
    check_env(env_name)
    epoch_env = epoch_env or ("inverted_pendulum" if quick else env_name)
    check_env(epoch_env)
    check_out_dir(out_dir, overwrite)
    t0 = time.perf_counter()
    repeats = 1 if quick else 3
    result = dict(quick=quick, load_before=harness.load(), machine=harness.machine_info())
    log(f"ampo bench{' --quick' if quick else ''}: load average {result['load_before']}")
    result["matmul"] = dict(large=harness.matmul_gflops(2048, 4 if quick else 8, repeats + 1),
                            small=harness.matmul_gflops(256, 64, 5 * repeats))
    log(f"matmul limit: {result['matmul']['large']['gflops']:.1f} GFLOP/s (2048 wide), "
        f"{result['matmul']['small']['gflops']:.1f} GFLOP/s (256 wide)")
    result["phases"] = phases.bench_phases(env_name, quick, repeats, log)
    result["planner"] = plans.bench_planner(env_name, repeats, result["matmul"], log)
    result["epochs"] = epochs.bench_epochs(epoch_env, (1, 2) if quick else (1, 2, 4, 8), 3 if quick else 10, log)
    result["load_after"] = harness.load()
    result["wall_s"] = time.perf_counter() - t0
    result["targets"] = report.targets(result)
    report.write(out_dir, result)
    log(f"wrote {os.path.join(out_dir, 'bench.json')} and bench.md in {result['wall_s']:.0f} s")
    return result
