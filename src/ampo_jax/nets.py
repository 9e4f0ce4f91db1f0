"""The networks' building blocks: dense MLPs with an optional leading member axis, and one gradient step.

A network is a tuple of layers ``{"w": [*lead, in, out], "b": [*lead, out]}``. ``lead`` is empty for
a single network (the SAC actor) or one axis of independent members evaluated by one batched matmul
per layer: the twin critics (``[2, in, out]``), the dynamics ensemble and the adaptation critics
(``[E, in, out]``). Plain pytrees rather than Flax modules: AMPO swaps exactly the model's
``features`` subtree, and per-member selection (best weights, elites) is a ``where`` or a gather over
the leading axis (docs/design.md, "Networks").
"""

from __future__ import annotations

import math
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import optax

from ampo_jax import threefry  # noqa: F401  (jax.random's hash, compiled faster on CPU)

Initializer = Callable[[jax.Array, tuple], jax.Array]  # (key, shape [*lead, in, out]) -> weights


def glorot_uniform(key: jax.Array, shape: tuple) -> jax.Array:
    """Glorot-uniform on the last two axes, U(-l, l) with l = sqrt(6 / (fan_in + fan_out)) (Keras'
    Dense default, as in softlearning); leading axes get independent draws."""
    fan_in, fan_out = shape[-2], shape[-1]
    lim = math.sqrt(6.0 / (fan_in + fan_out))
    return jax.random.uniform(key, shape, jnp.float32, -lim, lim)


def truncated_normal(key: jax.Array, shape: tuple) -> jax.Array:
    """Truncated normal (two standard deviations) with std ``1 / (2 sqrt(fan_in))`` before truncation,
    the reference MBPO/AMPO code's dense initializer."""
    return jax.random.truncated_normal(key, -2.0, 2.0, shape) / (2.0 * math.sqrt(shape[-2]))


def mlp_init(key: jax.Array, sizes, init: Initializer, lead: tuple = ()) -> tuple:
    """Layers ``sizes[0] -> sizes[1] -> ... -> sizes[-1]``: weights from ``init`` (one key per layer,
    ``jax.random.split(key, len(sizes) - 1)``), biases 0; every leaf gets the ``lead`` axes."""
    keys = jax.random.split(key, len(sizes) - 1)
    return tuple({"w": init(k, lead + (n_in, n_out)), "b": jnp.zeros(lead + (n_out,), jnp.float32)}
                 for k, n_in, n_out in zip(keys, sizes[:-1], sizes[1:]))


def dense(layer: dict, h: jax.Array) -> jax.Array:
    """One layer: ``h @ w + b``. A single net: h [..., in] -> [..., out]. Members (w [M, in, out]):
    h [B, in] (the same inputs for every member) or [M, B, in] -> [M, B, out]."""
    w, b = layer["w"], layer["b"]
    if w.ndim == 2:
        return jnp.einsum("...i,io->...o", h, w) + b
    spec = "bi,mio->mbo" if h.ndim == 2 else "mbi,mio->mbo"
    return jnp.einsum(spec, h, w) + b[:, None, :]


def mlp_flops(sizes) -> int:
    """Matmul FLOPs (2 per multiply-add) of one row's forward pass through an MLP with these layer
    widths (``sizes``: input, hidden..., output); elementwise work not counted."""
    return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:]))


def mlp_apply(layers, x: jax.Array, activation: Callable, final_activation: Optional[Callable] = None) -> jax.Array:
    """The MLP: ``activation`` after every layer but the last, ``final_activation`` (if any) after it.
    Shapes as in ``dense``."""
    h = x
    for i, layer in enumerate(layers):
        h = dense(layer, h)
        act = activation if i < len(layers) - 1 else final_activation
        if act is not None:
            h = act(h)
    return h


def map_blocks(fn: Callable, args: tuple, block: int, axis: int = 0):
    """``fn(*args)`` for a row-wise ``fn`` (row i of every output depends only on row i of every
    argument, along ``axis``), computed ``block`` rows at a time in a ``lax.map``.

    Every block's intermediate activations stay in cache: on a CPU, a 100,000-row forward pass
    through 200-wide layers otherwise streams each [100000, 200] activation through memory once per
    elementwise op (blocks made the rollout's model forward 1.7x faster on 2 cores). Each row's
    arithmetic is that of one call as long as the matmul kernel does not change with the row count:
    on XLA:CPU, blocks of 64 rows or more give bit-identical results (tests/test_nets.py), tiny blocks
    can differ in the last bit. Rows are padded up to a multiple of ``block`` (the pad rows' outputs
    are dropped); inputs of at most ``block`` rows go through ``fn`` directly.
    """
    n = args[0].shape[axis]
    if n <= block:
        return fn(*args)
    nb = -(-n // block)

    def split(x):  # [..., n, ...] -> [nb, ..., block, ...]
        pad = [(0, 0)] * x.ndim
        pad[axis] = (0, nb * block - n)
        x = jnp.pad(x, pad)
        return jnp.moveaxis(x.reshape(x.shape[:axis] + (nb, block) + x.shape[axis + 1:]), axis, 0)

    def join(y):  # [nb, ..., block, ...] -> [..., n, ...]
        y = jnp.moveaxis(y, 0, axis)
        y = y.reshape(y.shape[:axis] + (nb * block,) + y.shape[axis + 2:])
        return jax.lax.slice_in_dim(y, 0, n, axis=axis)

    out = jax.lax.map(lambda xs: fn(*xs), tuple(split(x) for x in args))
    return jax.tree.map(join, out)


def apply_gradients(optimizer: optax.GradientTransformation, grads, opt_state, params):
    """The optimizer's update applied to ``params``: (params, opt_state)."""
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def gradient_step(optimizer: optax.GradientTransformation, loss_fn: Callable, params, opt_state, *args):
    """One optimizer step on ``loss_fn(params, *args) -> (loss, aux)``: (params, opt_state, loss, aux),
    loss and aux at the parameters before the step."""
    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, *args)
    params, opt_state = apply_gradients(optimizer, grads, opt_state, params)
    return params, opt_state, loss, aux
