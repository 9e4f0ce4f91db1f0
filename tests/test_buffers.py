"""Ring buffer: wrap-around, fill level, uniform sampling over filled slots only."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ampo_jax import buffers


def test_ring_buffer_wraps_and_keeps_the_newest_items():
    buf = buffers.init(5, {"x": jnp.zeros(2), "y": jnp.zeros((), jnp.int32)})
    for i in range(7):
        buf = buffers.add_one(buf, {"x": jnp.full(2, float(i)), "y": jnp.int32(i)})
    assert int(buf.size) == 5 and int(buf.ptr) == 2
    assert sorted(np.asarray(buf.data["y"]).tolist()) == [2, 3, 4, 5, 6]
    buf = buffers.add(buf, {"x": jnp.ones((3, 2)), "y": jnp.array([7, 8, 9])})
    assert sorted(np.asarray(buf.data["y"]).tolist()) == [5, 6, 7, 8, 9]


def test_sampling_is_uniform_over_filled_slots_only():
    buf = buffers.init(100, jnp.zeros((), jnp.int32))
    buf = buffers.add(buf, jnp.arange(10, dtype=jnp.int32))
    draws = np.asarray(jax.jit(buffers.sample, static_argnums=2)(buf, jax.random.key(0), 50_000))
    counts = np.bincount(draws, minlength=100)
    assert counts[10:].sum() == 0
    np.testing.assert_allclose(counts[:10] / 50_000, 0.1, atol=0.01)


def test_non_positive_capacity_is_refused():
    with pytest.raises(ValueError, match="capacity must be a positive integer, got 0"):
        buffers.init(0, jnp.zeros(()))
