"""Fixed-capacity ring buffers: a pytree of arrays with a leading capacity axis, an insert pointer
and a fill level. Capacity is static (it sets the shapes); pointer and size are traced, so a buffer
filling up never recompiles anything. Sampling is uniform over the filled slots.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct


class Transition(NamedTuple):
    """One real or model transition (add leading axes for batches).

    ``terminated`` is 1 only when the MDP ended; a time-limit truncation is stored with
    terminated = 0 and its true ``next_obs``, so value targets bootstrap through it.
    """

    obs: jax.Array  # [obs_dim]
    act: jax.Array  # [act_dim]
    reward: jax.Array  # []
    next_obs: jax.Array  # [obs_dim]
    terminated: jax.Array  # [] float32 in {0, 1}


class BufferState(struct.PyTreeNode):
    data: Any  # pytree, leaves [capacity, ...]
    ptr: jax.Array  # [] int32, next slot to write
    size: jax.Array  # [] int32, number of filled slots (<= capacity)

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]


def init(capacity: int, example: Any) -> BufferState:
    """An empty buffer holding ``capacity`` items shaped like ``example`` (one item, no leading axis)."""
    if int(capacity) < 1:
        raise ValueError(f"buffer capacity must be a positive integer, got {capacity!r}")
    data = jax.tree.map(lambda x: jnp.zeros((int(capacity),) + jnp.shape(x), jnp.asarray(x).dtype), example)
    return BufferState(data=data, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def add(state: BufferState, items: Any) -> BufferState:
    """Append a batch of items (leaves [n, ...], n static, n <= capacity), overwriting the oldest."""
    capacity = state.capacity
    n = jax.tree.leaves(items)[0].shape[0]
    if n > capacity:
        raise ValueError(f"cannot add {n} items to a buffer of capacity {capacity}")
    idx = (state.ptr + jnp.arange(n)) % capacity
    data = jax.tree.map(lambda buf, x: buf.at[idx].set(x.astype(buf.dtype)), state.data, items)
    return BufferState(
        data=data,
        ptr=(state.ptr + n) % capacity,
        size=jnp.minimum(state.size + n, capacity).astype(jnp.int32),
    )


def add_one(state: BufferState, item: Any) -> BufferState:
    """Append one item (no leading axis)."""
    return add(state, jax.tree.map(lambda x: jnp.asarray(x)[None], item))


def sample(state: BufferState, key: jax.Array, batch_size: int) -> Any:
    """``batch_size`` items drawn uniformly with replacement from the filled slots (size must be > 0)."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))
    return jax.tree.map(lambda buf: buf[idx], state.data)
