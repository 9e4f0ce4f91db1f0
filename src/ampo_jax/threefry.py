"""jax's threefry hash on CPU, lowered so that LLVM compiles it in a fraction of the time; the same bits.

Every ``jax.random`` draw hashes its counters with Threefry-2x32 (20 rounds, 5 groups of 4). On CPU
jax lowers the hash as a rolled 5-step loop whose rotation amounts are loop-carried values, and an
XLA shift by a value must give 0 for amounts of 32 or more, so each of the 8 shifts of a round group
carries a loop-invariant test. At its default level 3, LLVM's non-trivial loop unswitching then
copies each of these kernels once per combination of those tests: up to 3 s of LLVM time for one
kernel of a [4, 7, 200, 10] weight draw, and in ``make run``'s programs 39% of the epoch program's
LLVM time and most of the init program's (docs/benchmarks.md, "Threefry's shifts").

``register()`` (run when this module is imported: ``ampo_jax.nets`` and ``ampo_jax.envs`` import it)
gives the CPU the same rolled loop with each shift amount masked to its low 5 bits (``d & 31``).
Threefry's rotations are 1..31, so masking changes no amount, and no value: every operation is on
uint32, exact. LLVM knows that a masked amount is below 32, drops the tests and has nothing to
unswitch. The same loop, with one ``and`` per shift more in the HLO, so XLA's own passes do not
grow (with the unrolled lowering jax uses on GPU they did: docs/benchmarks.md).
tests/test_threefry.py checks the hash against Random123's known answers and a NumPy Threefry-2x32 on random keys and counters, and that jax's
samplers give the same draws through it.
"""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np
from jax import lax

ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))  # Threefry-2x32's rotation constants (Salmon et al. 2011)
KEY_PARITY = 0x1BD11BDA
_registered = False


def _rotate_left(x, d):
    five_bits = np.uint32(31)
    return lax.shift_left(x, d & five_bits) | lax.shift_right_logical(x, (np.uint32(32) - d) & five_bits)


def _round_group(x, rotations):
    for d in rotations:
        x0 = x[0] + x[1]
        x = [x0, x0 ^ _rotate_left(x[1], d)]
    return x


def hash_2x32(key1, key2, x1, x2):
    """Threefry-2x32 of the counters (x1, x2) under the key (key1, key2), uint32 arrays: the rolled
    loop of jax's CPU lowering, shift amounts masked."""
    ks = [key1, key2, key1 ^ key2 ^ np.uint32(KEY_PARITY)]
    x = [x1 + ks[0], x2 + ks[1]]

    def group(i, state):
        x, ks, rotations = state
        x = _round_group(x, rotations[0])
        x = [x[0] + ks[0], x[1] + ks[1] + jnp.asarray(i + 1, dtype=np.uint32)]
        return x, ks[1:] + ks[:1], rotations[1:] + rotations[:1]

    rotations = [np.array(r, dtype=np.uint32) for r in ROTATIONS]
    x, _, _ = lax.fori_loop(0, 5, group, (x, ks[1:] + ks[:1], rotations))
    return tuple(x)


def register() -> None:
    """Lower jax's threefry primitive on CPU through ``hash_2x32`` (once per process), unless
    ``AMPO_JAX_STOCK_THREEFRY=1`` asks for jax's own lowering (the same bits, a slower compile)."""
    global _registered
    if _registered or os.environ.get("AMPO_JAX_STOCK_THREEFRY") == "1":
        return
    try:
        from jax.extend.random import threefry2x32_p
        from jax.interpreters import mlir
    except ImportError:  # a jax without these: its own lowering, the same bits, a slower compile
        return
    mlir.register_lowering(threefry2x32_p, mlir.lower_fun(hash_2x32, multiple_results=True), platform="cpu")
    _registered = True


register()
