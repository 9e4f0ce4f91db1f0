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


def test_add_masked_stores_only_the_kept_rows_in_order_and_wraps():
    buf = buffers.init(6, {"y": jnp.zeros((), jnp.int32)})
    buf = buffers.add_masked(buf, {"y": jnp.arange(5)}, jnp.array([True, False, True, True, False]))
    assert (int(buf.size), int(buf.ptr)) == (3, 3)
    assert np.asarray(buf.data["y"])[:3].tolist() == [0, 2, 3]
    buf = buffers.add_masked(buf, {"y": jnp.arange(10, 15)}, jnp.array([True, True, False, True, True]))
    assert (int(buf.size), int(buf.ptr)) == (6, 1)
    assert np.asarray(buf.data["y"]).tolist() == [14, 2, 3, 10, 11, 13]  # 14 wrapped over the oldest
    same = buffers.add_masked(buf, {"y": jnp.arange(5)}, jnp.zeros(5, bool))
    assert np.asarray(same.data["y"]).tolist() == np.asarray(buf.data["y"]).tolist() and int(same.ptr) == 1


def test_sample_recent_draws_only_from_the_newest_window():
    buf = buffers.init(50, {"y": jnp.zeros((), jnp.int32)})
    buf = buffers.add(buf, {"y": jnp.arange(40)})
    buf = buffers.add(buf, {"y": jnp.arange(40, 70)})  # wraps: holds 20..69, newest 69 at slot 19
    draws = np.asarray(buffers.sample_recent(buf, jax.random.PRNGKey(0), 4000, 15)["y"])
    assert draws.min() == 55 and draws.max() == 69  # the newest 15, all of them hit
    assert len(np.unique(draws)) == 15
    assert int(buffers.recent_size(buf, 15)) == 15 and int(buffers.recent_size(buf, 500)) == 50
    everything = np.asarray(buffers.sample_recent(buf, jax.random.PRNGKey(1), 4000, 10**6)["y"])
    assert everything.min() == 20 and everything.max() == 69


def test_distinct_indices_are_uniform_subsets_without_replacement():
    """Floyd's algorithm against the count of every subset: 20,000 groups of k = 2 from n = 5 hit
    each of the 10 subsets about 2,000 times, and every group of a larger draw is distinct."""
    draw = jax.jit(buffers.distinct_indices, static_argnums=(1, 2))
    pairs = np.sort(np.asarray(draw(jax.random.PRNGKey(0), 20_000, 2, jnp.int32(5))), axis=-1)
    assert np.all(pairs[:, 0] < pairs[:, 1]) and pairs.min() >= 0 and pairs.max() < 5
    _, counts = np.unique(pairs[:, 0] * 5 + pairs[:, 1], return_counts=True)
    assert len(counts) == 10 and np.all(np.abs(counts / 20_000 - 0.1) < 0.01), counts
    big = np.asarray(draw(jax.random.PRNGKey(1), 7, 256, jnp.int32(300)))
    assert all(len(np.unique(row)) == 256 for row in big) and big.min() >= 0 and big.max() < 300
    small = np.asarray(draw(jax.random.PRNGKey(2), 3, 8, jnp.int32(4)))  # n < k: with replacement
    assert small.min() >= 0 and small.max() < 4


def test_sample_recent_distinct_stays_in_the_window_without_repeats():
    buf = buffers.init(50, {"y": jnp.zeros((), jnp.int32)})
    buf = buffers.add(buf, {"y": jnp.arange(40)})
    buf = buffers.add(buf, {"y": jnp.arange(40, 70)})  # holds 20..69
    rows = np.asarray(buffers.sample_recent_distinct(buf, jax.random.PRNGKey(3), 4, 15, 30)["y"]).reshape(4, 15)
    assert rows.min() >= 40 and rows.max() <= 69 and all(len(np.unique(r)) == 15 for r in rows)
    whole = np.asarray(buffers.sample_distinct(buf, jax.random.PRNGKey(4), 2, 50)["y"]).reshape(2, 50)
    assert all(sorted(r.tolist()) == list(range(20, 70)) for r in whole)  # k = n: every item once
