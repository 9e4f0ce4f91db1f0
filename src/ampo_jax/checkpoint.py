"""Checkpoints of a run (orbax-checkpoint): the full training state of all seeds, and the rows so far.

One checkpoint is ``RUN/checkpoints/<epochs done>/`` with two items:
  state  the vmapped training state of all seeds: every parameter and optimizer state, the model's
         normalizer, both buffers, the env states, RNG keys and counters (the learner's subclass of ``learners.base.RunState``)
  meta   JSON: epochs done, the ``metrics.csv`` and ``times.csv`` rows written so far, the run's
         identity (config, source hash, versions) and its host-side clocks

Orbax writes a checkpoint into a temporary folder and renames it when complete, so a run killed
while saving leaves the previous checkpoint as the latest; only the newest one is kept.

A checkpoint is restored only into the run that wrote it: ``identity`` (the resolved config, a hash
of this package's source and the versions of the libraries that shape numerics) must match, else
``CheckpointError`` names what differs. Resuming then gives the same ``metrics.csv`` as a run that
never stopped, because the epoch program is a pure function of the state and the epoch index.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Optional

import jax
import jax.numpy as jnp

from ampo_jax import compat, rundir


class CheckpointError(ValueError):
    """A checkpoint that cannot be used for this run; one line for the user."""


def source_hash() -> str:
    """SHA-256 (first 16 hex digits) of the package's Python sources and env model files."""
    root = os.path.dirname(os.path.abspath(__file__))
    digest = hashlib.sha256()
    for folder, dirs, files in sorted(os.walk(root)):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for name in sorted(files):
            if name.endswith((".py", ".xml")):
                path = os.path.join(folder, name)
                digest.update(os.path.relpath(path, root).encode() + b"\0")
                with open(path, "rb") as f:
                    digest.update(f.read() + b"\0")
    return digest.hexdigest()[:16]


def identity(config_dict: dict) -> dict:
    """What a checkpoint must share with the run that restores it (JSON-normalized)."""
    import jaxlib
    import mujoco

    ident = {"config": config_dict, "source": source_hash(), "jax": jax.__version__,
             "jaxlib": jaxlib.__version__, "mujoco": mujoco.__version__}
    return json.loads(json.dumps(ident))


def _flat(tree: Any, prefix: str = "") -> dict:
    if isinstance(tree, dict):
        out = {}
        for key, value in tree.items():
            out.update(_flat(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: tree}


def differences(stored: dict, current: dict, limit: int = 4) -> list[str]:
    """``name: stored -> current`` for each differing leaf of two identities (at most ``limit``)."""
    a, b = _flat(stored), _flat(current)
    lines = [f"{name.removeprefix('config.')}: {a.get(name)!r} -> {b.get(name)!r}"
             for name in sorted(set(a) | set(b)) if a.get(name) != b.get(name)]
    return lines[:limit] + ([f"and {len(lines) - limit} more"] if len(lines) > limit else [])


def _leaf_name(index: int) -> str:
    return f"leaf_{index:05d}"


def _stored_leaves(tree: Any) -> dict:
    """The leaves orbax stores, by their index in the flattened tree. Orbax refuses zero-size arrays
    (MJX keeps some, e.g. a model without actuators' activations); those are rebuilt on restore."""
    return {_leaf_name(i): x for i, x in enumerate(jax.tree.leaves(tree)) if x.size}


class Checkpointer:
    """Saves and restores the checkpoints of one run folder (synchronously: the epoch program
    donates the state's buffers, so a save must be complete before the next epoch starts)."""

    def __init__(self, run_dir: str):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = os.path.join(os.path.abspath(run_dir), rundir.CHECKPOINT_DIR)
        self.manager = ocp.CheckpointManager(
            self.directory, item_names=("state", "meta"),
            options=ocp.CheckpointManagerOptions(max_to_keep=1, enable_async_checkpointing=False,
                                                 create=True))

    def latest(self) -> Optional[int]:
        """Epochs done at the newest complete checkpoint, or None."""
        return self.manager.latest_step()

    def save(self, epochs_done: int, state: Any, meta: dict) -> None:
        args = self._ocp.args
        self.manager.save(epochs_done, args=args.Composite(state=args.StandardSave(_stored_leaves(state)),
                                                           meta=args.JsonSave(meta)), force=True)
        self.manager.wait_until_finished()

    def read_meta(self, epochs_done: int) -> dict:
        args = self._ocp.args
        return self.manager.restore(epochs_done, args=args.Composite(meta=args.JsonRestore()))["meta"]

    def restore(self, epochs_done: int, like: Any) -> Any:
        """The state saved at ``epochs_done``, restored into the shapes, dtypes and shardings of
        ``like`` (a pytree of arrays or ``jax.ShapeDtypeStruct``; without a sharding: the first
        device). A state saved sharded over N devices restores onto any other sharding, 1 device
        included: orbax stores each array whole."""
        device = compat.single_device_sharding(jax.devices()[0])
        target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(
            x.shape, x.dtype, sharding=getattr(x, "sharding", None) or device), like)
        args = self._ocp.args
        stored = self.manager.restore(
            epochs_done, args=args.Composite(state=args.StandardRestore(_stored_leaves(target))))["state"]
        leaves, treedef = jax.tree.flatten(target)
        return treedef.unflatten([stored[_leaf_name(i)] if x.size else
                                  jax.device_put(jnp.zeros(x.shape, x.dtype), x.sharding)
                                  for i, x in enumerate(leaves)])

    def close(self) -> None:
        self.manager.close()
