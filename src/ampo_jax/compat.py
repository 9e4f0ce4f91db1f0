"""The one place that bridges API differences across the tested jax range (jax/jaxlib 0.10.2 to
0.12.1; pyproject.toml). Code that meets such a difference imports the name from here, and
``tests/test_compat.py`` checks that it behaves the same on whichever jax is installed.

What moved, and what did not (checked on 0.10.2, 0.11.2 and 0.12.1):

- ``jax.make_mesh``: its first parameter was ``axis_shapes`` up to 0.10 and is ``axis_sizes`` from
  0.11 on, so a call that names it breaks on one side. :func:`make_mesh` passes it by position.
  The default axis types (``Explicit``) are the same on all three.
- ``jax.sharding.SingleDeviceSharding``: deprecated in 0.12 (a ``DeprecationWarning`` at each
  use), in favour of ``jax.sharding.make_single_device_sharding``, which 0.10.2 and 0.11.2 have too
  and which returns an equal sharding: :func:`single_device_sharding`.
- ``jax.shard_map(f, *, out_specs, in_specs, mesh, axis_names, check_vma)`` has the same signature
  and behaviour on all three: use it directly (the test guards it).
- Everything else this package calls (``jax.tree``, ``jax.random``, ``lax``, flax ``struct``,
  optax, orbax's ``CheckpointManager``) ran unchanged across the range.
"""

from __future__ import annotations

from typing import Optional, Sequence

import jax


def make_mesh(axis_sizes: Sequence[int], axis_names: Sequence[str], *,
              axis_types: Optional[tuple] = None, devices: Optional[Sequence] = None) -> jax.sharding.Mesh:
    """``jax.make_mesh`` on every jax of the range: the sizes and names go by position (the first
    parameter's name changed in 0.11), the rest by keyword as before."""
    return jax.make_mesh(tuple(axis_sizes), tuple(axis_names), axis_types, devices=devices)



def single_device_sharding(device) -> jax.sharding.Sharding:
    """The sharding that puts a whole array on ``device``, without the class that jax 0.12 deprecates."""
    return jax.sharding.make_single_device_sharding(device)


__all__ = ["make_mesh", "single_device_sharding"]
