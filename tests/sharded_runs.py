"""The shared AMPO smoke run with its seeds sharded over 2 devices, for ``test_devices.py``, which
runs this file in a process of its own with 2 forced host CPU devices
(``--xla_force_host_platform_device_count=2``: the device count is fixed when JAX starts).

``python tests/sharded_runs.py OUT`` writes into OUT:
  report.json  the sharding of every state leaf before and after a compiled epoch, and each live
               progress call of that epoch
  two/         the run trained on 2 devices, uninterrupted
  moved/       the run on 2 devices, killed after its second epoch's rows, resumed on 2 devices,
               killed after its third, resumed on 1 device to the end
"""

import json
import os
import sys
import time

import jax
import numpy as np

from ampo_jax import envs, run
from ampo_jax.trainer import Trainer
import smoke_runs


def leaf_shardings(tree) -> list:
    """Per leaf: its sharding's type, mesh axis of dim 0, device count, and dim 0 whole and per shard."""
    return [[type(x.sharding).__name__, getattr(x.sharding, "spec", [None])[0] if x.ndim else None,
             len(x.sharding.device_set), x.shape[0] if x.ndim else None,
             x.addressable_shards[0].data.shape[0] if x.ndim else None] for x in jax.tree.leaves(tree)]


def main(out: str) -> None:
    assert jax.device_count() == 2, jax.devices()
    t0 = time.perf_counter()
    cfg = smoke_runs.smoke_config("ampo")
    calls = []
    trainer = Trainer(cfg, envs.from_config(cfg), lambda *a: calls.append([int(x) for x in a]),
                           devices=jax.devices())
    ts = trainer.start()
    before = leaf_shardings(ts)
    program = trainer.compile(ts)
    ts, metrics = program(ts, np.int32(0))
    jax.block_until_ready(ts)
    report = dict(before=before, after=leaf_shardings(ts), progress=calls,
                  eval_return=np.asarray(metrics["eval_return"]).tolist())
    seconds = {"progress trainer": time.perf_counter() - t0}

    quiet = lambda line: None  # noqa: E731
    run.train(cfg, os.path.join(out, "two"), devices=2, log=quiet)
    seconds["two"] = time.perf_counter() - t0 - sum(seconds.values())
    moved = os.path.join(out, "moved")
    sessions = ((2, False, smoke_runs.crash_after("epoch 2/4")), (2, True, smoke_runs.crash_after("epoch 3/4")),
                (1, True, quiet))
    for devices, resume, log in sessions:
        try:
            run.train(cfg, moved, devices=devices, resume=resume, log=log)
        except smoke_runs.Crash:
            pass
        seconds[f"moved on {devices}"] = time.perf_counter() - t0 - sum(seconds.values())
    report["seconds"] = seconds  # how the test's time is spent (compiles, mostly)
    with open(os.path.join(out, "report.json"), "w") as f:
        json.dump(report, f)


if __name__ == "__main__":
    main(sys.argv[1])
