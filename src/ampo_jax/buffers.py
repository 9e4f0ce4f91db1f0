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


def distinct_indices(key: jax.Array, groups: int, k: int, n) -> jax.Array:
    """[groups, k] indices in [0, n) (``n`` may be traced), each group a uniformly random k-subset
    drawn without replacement (Floyd's algorithm: for j = n - k, ..., n - 1 take t ~ U{0..j}, or j
    itself if t is taken already). Costs k small steps, not a permutation of n. If n < k no group
    can be distinct: then they are drawn with replacement."""
    n = jnp.maximum(jnp.asarray(n, jnp.int32), 1)
    k_floyd, k_small = jax.random.split(key)
    keys = jax.random.split(k_floyd, k)

    def body(i, chosen):  # chosen [groups, k]: the first i columns are filled
        j = n - k + i
        t = jax.random.randint(keys[i], (groups,), 0, jnp.maximum(j + 1, 1))
        taken = jnp.any(chosen == t[:, None], axis=-1)
        return chosen.at[:, i].set(jnp.where(taken, j, t))

    chosen = jax.lax.fori_loop(0, k, body, jnp.full((groups, k), -1, jnp.int32))
    return jnp.where(n >= k, chosen, jax.random.randint(k_small, (groups, k), 0, n))


def sample_distinct(state: BufferState, key: jax.Array, groups: int, k: int) -> Any:
    """``groups`` minibatches of ``k`` items, each drawn uniformly without replacement from the
    filled slots (``distinct_indices``): leaves [groups * k, ...], group by group."""
    idx = distinct_indices(key, groups, k, state.size).reshape(-1)
    return jax.tree.map(lambda buf: buf[idx], state.data)


def sample_recent_distinct(state: BufferState, key: jax.Array, groups: int, k: int, window) -> Any:
    """``sample_distinct`` over the newest ``min(size, window)`` items (``sample_recent``'s pool)."""
    age = distinct_indices(key, groups, k, recent_size(state, window)).reshape(-1)
    idx = (state.ptr - 1 - age) % state.capacity
    return jax.tree.map(lambda buf: buf[idx], state.data)


def add_masked(state: BufferState, items: Any, mask: jax.Array) -> BufferState:
    """Append the items whose ``mask`` is true (leaves [n, ...], mask [n]), in order, overwriting the
    oldest. Shapes stay static: the rows that are kept are scattered to consecutive slots, the others
    to an out-of-range slot that the scatter drops. Needs n <= capacity."""
    capacity = state.capacity
    n = mask.shape[0]
    if n > capacity:
        raise ValueError(f"cannot add {n} items to a buffer of capacity {capacity}")
    rank = jnp.cumsum(mask.astype(jnp.int32)) - 1
    count = jnp.sum(mask.astype(jnp.int32))
    idx = jnp.where(mask, (state.ptr + rank) % capacity, capacity)
    data = jax.tree.map(lambda buf, x: buf.at[idx].set(x.astype(buf.dtype), mode="drop"), state.data, items)
    return BufferState(
        data=data,
        ptr=(state.ptr + count) % capacity,
        size=jnp.minimum(state.size + count, capacity).astype(jnp.int32),
    )


def recent_size(state: BufferState, window) -> jax.Array:
    """How many items ``sample_recent`` draws from: the newest ``min(size, window)``."""
    return jnp.minimum(state.size, jnp.asarray(window, jnp.int32))


def sample_recent(state: BufferState, key: jax.Array, batch_size: int, window) -> Any:
    """``batch_size`` items drawn uniformly with replacement from the newest ``min(size, window)``
    (``window`` may be traced): a FIFO pool of that size, as MBPO resizes its model pool to the current
    rollout length, without reallocating. Needs a non-empty buffer."""
    n = jnp.maximum(recent_size(state, window), 1)
    age = jax.random.randint(key, (batch_size,), 0, n)
    idx = (state.ptr - 1 - age) % state.capacity
    return jax.tree.map(lambda buf: buf[idx], state.data)
