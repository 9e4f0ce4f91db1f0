"""The host side of a run's programs: ``Trainer`` vmaps one seed's ``loop.make_train`` functions over
the seeds (and a vmapped study's points), shards them over devices, jits and compiles them, and
keeps the compiled epoch programs (``CompiledEpoch``). ``run.train`` drives it; tests and ``ampo
bench`` step epochs through it too."""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp

from ampo_jax import compat, study, xla
from ampo_jax.config import Config
from ampo_jax.envs import MjxEnv
from ampo_jax.learners.base import RunState, shared_part
from ampo_jax.loop import make_train


def seed_keys(base_seed: int, num_seeds: int) -> jax.Array:
    """Seed i of a run uses PRNGKey(base_seed + i): a 2-seed run's seed 1 is a 1-seed run of seed + 1."""
    return jnp.stack([jax.random.PRNGKey(base_seed + i) for i in range(num_seeds)])


EXPLORED = tuple(f.name for f in dataclasses.fields(RunState))  # what explore reads and writes


class CompiledEpoch(NamedTuple):
    """A run's two per-epoch programs compiled (``Trainer.compile``); calling it runs an epoch and its
    evaluation: ``(ts, epoch_index) -> (ts, metrics)``. Seconds: the epoch's lowering and XLA compile,
    the evaluation's lowering and compile together."""

    epoch: Any
    evaluate: Any
    lower_s: float
    compile_s: float
    evaluate_compile_s: float
    policy_state: Callable  # Program.policy_state
    study_values: tuple = ()  # (Trainer.study_values,) of a vmapped study: the epoch's last argument

    def __call__(self, ts, epoch_index):
        ts, metrics, eval_keys = self.epoch(ts, epoch_index, *self.study_values)
        return ts, {**metrics, **self.evaluate(self.policy_state(ts), eval_keys)}


SEED_AXIS = "seed"  # the mesh axis a run's seeds are sharded over


class Trainer:
    """The host side: the vmapped-over-seeds, jitted-once functions of one run.

    ``devices`` (default: the first local device): with more than one, the seed axis of every state
    leaf is split into equal blocks over a 1-D mesh of them (``NamedSharding(mesh, P("seed"))``), and
    each program is the same vmapped function inside ``jax.shard_map``: a device runs its block of
    seeds on its own, with no communication (seeds never interact).

    ``study_values`` (a vmapped study, ``study.member_values``): {field: [points x seeds, ...]}. The
    axis then holds every point's ``config.seeds`` seeds, point-major, with the same seed keys for
    each point; ``init`` and ``epoch`` take the values as their last argument and read them in place
    of the config's fields (``study.traced``). The exploration and the evaluation read none of them."""

    def __init__(self, config: Config, env: MjxEnv, progress: Optional[Callable] = None,
                 devices: Optional[Sequence] = None, study_values: Optional[dict] = None):
        self.config = config
        self._programs: dict = {}  # program's compiled programs, by state type
        self._state_shapes = None
        self.points = len(next(iter(study_values.values()))) // config.seeds if study_values else 1
        self.members = self.points * config.seeds
        self.devices = list(devices) if devices else jax.local_devices()[:1]
        if self.members % len(self.devices):
            raise ValueError(f"{self.members} seeds do not split evenly over {len(self.devices)} devices")
        sharded = len(self.devices) > 1
        if sharded:
            self.mesh = compat.make_mesh((len(self.devices),), (SEED_AXIS,), devices=self.devices)
            self.sharding = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec(SEED_AXIS))
        else:
            self.mesh, self.sharding = None, compat.single_device_sharding(self.devices[0])
        axis = SEED_AXIS if sharded else None
        program = make_train(config, env, progress, axis)
        self.policy_state = program.policy_state
        self.explore = self._over_seeds(program.explore, (0,), donate=True)  # on shared_part(ts): one program for every algorithm
        self.evaluate = self._over_seeds(program.evaluate_metrics, (0, 0))
        if not study_values:
            self.study_values = ()
            self.init = self._over_seeds(program.init, (0,))
            self.epoch = self._over_seeds(program.epoch, (0, None), donate=True)
            return

        def member(values):
            return make_train(study.traced(config, values), env, progress, axis)

        self.study_values = (jax.device_put({k: jnp.asarray(v) for k, v in study_values.items()}, self.sharding),)
        self.init = self._over_seeds(lambda key, values: member(values).init(key), (0, 0))
        self.epoch = self._over_seeds(lambda ts, e, values: member(values).epoch(ts, e), (0, None, 0), donate=True)

    def _over_seeds(self, fn: Callable, in_axes: tuple, donate: bool = False):
        """``fn`` of one seed, vmapped over the seed axis (``in_axes``, one per argument: 0, or None
        for an unbatched one), shard_mapped over the mesh if there is one, and jitted."""
        batched = jax.vmap(fn, in_axes=in_axes)
        if self.mesh is not None:
            spec = jax.sharding.PartitionSpec
            batched = jax.shard_map(batched, mesh=self.mesh, out_specs=spec(SEED_AXIS), check_vma=False,
                                    in_specs=tuple(spec() if a is None else spec(SEED_AXIS) for a in in_axes))
        return jax.jit(batched, donate_argnums=0 if donate else ())

    def compile(self, ts) -> CompiledEpoch:
        """The epoch and evaluation programs for states shaped like ``ts``, compiled and timed."""
        t = time.perf_counter()
        epoch, compile_s = xla.compile_and_time(self.epoch.trace(ts, jnp.int32(0), *self.study_values))
        t_epoch = time.perf_counter()  # tracing and lowering: the rest of t_epoch - t
        # eval keys: shaped like the state's
        evaluate = xla.compile(self.evaluate.trace(self.policy_state(ts), ts.key))
        return CompiledEpoch(epoch, evaluate, (t_epoch - t) - compile_s, compile_s, time.perf_counter() - t_epoch,
                             self.policy_state, self.study_values)

    def start(self) -> Any:
        keys = jnp.tile(seed_keys(self.config.seed, self.config.seeds), (self.points, 1))
        ts = self.init(jax.device_put(keys, self.sharding), *self.study_values)
        explored = self.explore(shared_part(ts))
        return ts.replace(**{name: getattr(explored, name) for name in EXPLORED})

    def state_shapes(self) -> Any:
        """The shapes, dtypes and shardings of ``start()``'s state, computed (traced) once without
        running it."""
        if self._state_shapes is None:
            shapes = jax.eval_shape(self.start)
            self._state_shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=self.sharding),
                                              shapes)
        return self._state_shapes

    def program(self, ts) -> CompiledEpoch:
        """The programs ``compile`` makes for states typed like ``ts``, compiled once per state type
        and kept (``epoch_programs`` counts them)."""
        leaves, treedef = jax.tree.flatten(ts)
        signature = (treedef, tuple(jax.typeof(x) for x in leaves))
        if signature not in self._programs:
            self._programs[signature] = self.compile(ts)
        return self._programs[signature]

    def run_epoch(self, ts, epoch_index: int):
        """One epoch and its evaluation -> (ts, metrics), by ``program(ts)``: a caller stepping epochs
        itself runs, and caches, the very programs ``run.train`` runs."""
        return self.program(ts)(ts, jnp.asarray(epoch_index, jnp.int32))

    @property
    def epoch_programs(self) -> int:
        """How many epoch programs ``program`` has compiled: one per state type it was called with."""
        return len(self._programs)

    def release(self) -> None:
        """Drops the programs ``program`` keeps (an XLA:CPU program holds thousands of memory maps;
        docs/troubleshooting.md); a later ``run_epoch`` compiles again, or reads the persistent cache."""
        self._programs.clear()
