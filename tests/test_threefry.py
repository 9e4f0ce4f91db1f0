"""The CPU lowering of jax's threefry hash (``ampo_jax.threefry``): Random123's known answers, a NumPy
Threefry-2x32 on random keys and counters, and jax's samplers drawing the same bits as stock jax."""

import os
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import threefry2x32_p

from ampo_jax import threefry

# Random123's known-answer vectors for threefry2x32_20: (key, counter) -> output
KNOWN = [((0x00000000, 0x00000000), (0x00000000, 0x00000000), (0x6B200159, 0x99BA4EFE)),
         ((0xFFFFFFFF, 0xFFFFFFFF), (0xFFFFFFFF, 0xFFFFFFFF), (0x1CB996FC, 0xBB002BE7)),
         ((0x13198A2E, 0x03707344), (0x243F6A88, 0x85A308D3), (0xC4923A9C, 0x483DF7A0))]


def numpy_threefry(k1, k2, x1, x2):
    """Threefry-2x32, 20 rounds, straight from its definition (uint32 arrays)."""
    u = np.uint32
    rotl = lambda v, d: (v << u(d)) | (v >> u(32 - d))
    ks = [k1, k2, k1 ^ k2 ^ u(threefry.KEY_PARITY)]
    x = [x1 + ks[0], x2 + ks[1]]
    for group in range(5):
        for d in threefry.ROTATIONS[group % 2]:
            x[0] = x[0] + x[1]
            x[1] = x[0] ^ rotl(x[1], d)
        x = [x[0] + ks[(group + 1) % 3], x[1] + ks[(group + 2) % 3] + u(group + 1)]
    return x


def cpu_hash(*args):
    return jax.jit(lambda *a: threefry2x32_p.bind(*a), backend="cpu")(*(jnp.asarray(a, jnp.uint32) for a in args))


def test_the_lowering_is_registered_for_the_cpu():
    text = jax.jit(lambda k: jax.random.bits(k, (8,))).lower(jax.random.PRNGKey(0)).as_text()
    assert "stablehlo.and" in text  # the masked shift amounts: stock jax's lowering has no `and`


def test_known_answers():
    for key, counter, out in KNOWN:
        got = cpu_hash(np.uint32(key[0]), np.uint32(key[1]), np.uint32(counter[0]), np.uint32(counter[1]))
        assert tuple(int(v) for v in got) == out
        with np.errstate(over="ignore"):
            assert tuple(int(v) for v in numpy_threefry(*(np.uint32(v) for v in key + counter))) == out


def test_random_keys_and_counters_match_numpy():
    rng = np.random.default_rng(0)
    args = [rng.integers(0, 2 ** 32, size=(50, 200), dtype=np.uint32) for _ in range(4)]
    got = cpu_hash(*args)
    with np.errstate(over="ignore"):
        want = numpy_threefry(*args)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(np.asarray(g), w)


DRAWS = """
import jax, jax.numpy as jnp, numpy as np
keys = jax.random.split(jax.random.PRNGKey(3), 4)
f = jax.jit(jax.vmap(lambda k: (jax.random.normal(k, (1000,)), jax.random.uniform(k, (7, 200, 10)),
                                jax.random.truncated_normal(k, -2.0, 2.0, (200, 10)),
                                jax.random.randint(k, (64,), 0, 5000), jax.random.permutation(k, 300),
                                jax.random.key_data(jax.random.split(k, 5)))))
np.savez(OUT, *[np.asarray(x) for x in f(keys)])
"""


def test_jax_samplers_draw_what_stock_jax_draws():
    """The draws of a vmapped jitted program through this lowering equal stock jax's (a process that
    never imports ampo_jax), bit for bit."""
    with tempfile.TemporaryDirectory() as tmp:
        theirs, ours = os.path.join(tmp, "stock.npz"), os.path.join(tmp, "ours.npz")
        stock = DRAWS + "import sys; assert 'ampo_jax' not in sys.modules\n"
        subprocess.run([sys.executable, "-c", f"OUT = {theirs!r}\n" + stock], check=True, capture_output=True)
        exec(DRAWS, {"OUT": ours})
        a, b = np.load(theirs), np.load(ours)
        assert len(a.files) == len(b.files) == 6
        for name in a.files:
            np.testing.assert_array_equal(a[name], b[name])
