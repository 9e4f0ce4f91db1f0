"""Training the dynamics ensemble (``dynamics``) on real transitions: the data prepared once per
training at a cost that follows the buffer's fill (the holdout split, the normalizer refit, each
member's bootstrap as a keyed hash), minibatch passes with early stopping
on the holdout MSE, and a fixed number of Adam steps (SLBO's stages).

``train`` is jittable with the config as a static argument (``jax.jit(train, static_argnames=
"config")``); buffer capacity is static, the fill level ``size`` is a traced int, so the buffer
filling up never recompiles.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ampo_jax import nets
from ampo_jax.dynamics import (DynamicsConfig, ModelParams, ModelState, Normalizer, continues, data_field,
                               holdout_mse, member_select, model_inputs, model_loss, model_targets,
                               multistep_training_loss, normalize, optimizer, rows_mse)


def _mix32(x: jax.Array) -> jax.Array:
    """A 32-bit integer hash, bijective on uint32 (C. Wellons' "lowbias32")."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def _feistel(x: jax.Array, keys: jax.Array, h: jax.Array) -> jax.Array:
    """A 4-round Feistel network: a keyed bijection of [0, 4^h) (x uint32 < 4^h, keys [4] uint32,
    h the halves' bit width, traced)."""
    mask = (jnp.uint32(1) << h) - 1
    left, right = x >> h, x & mask
    for i in range(4):
        left, right = right, left ^ (_mix32(right ^ keys[i]) & mask)
    return (left << h) | right


def random_permutation(keys: jax.Array, n, p: jax.Array) -> jax.Array:
    """perm(p) for positions p (int32 in [0, n), any shape) of a pseudo-random permutation of [0, n)
    keyed by ``keys`` ([4] uint32; ``n`` may be traced), in O(1) work per position, no sort: a
    Feistel network permutes [0, 4^h), the smallest such range holding [0, n) (so 4^h < 4n), and a
    position it maps past n is mapped again until it lands inside ("cycle walking", which keeps the
    map a bijection of [0, n)); on average fewer than 4 rounds of the network per position."""
    n = jnp.maximum(jnp.asarray(n, jnp.int32), 1).astype(jnp.uint32)
    bits = 32 - jax.lax.clz(n - 1)  # ceil(log2 n); 0 for n = 1
    h = jnp.maximum((bits + 1) // 2, 1).astype(jnp.uint32)
    x = _feistel(p.astype(jnp.uint32), keys, h)
    x = jax.lax.while_loop(lambda x: jnp.any(x >= n), lambda x: jnp.where(x >= n, _feistel(x, keys, h), x), x)
    return x.astype(jnp.int32)


def bootstrap_positions(seeds: jax.Array, n_train, t: jax.Array) -> jax.Array:
    """Member e's t-th bootstrap draw, a training position in [0, n_train): a keyed hash of (e, t)
    reduced mod n_train, so draws are i.i.d. uniform with replacement across t and members and any
    one of them costs O(1), with no [E, capacity] table. seeds [2, E] uint32 (``prepare``'s), t
    [1 or E, T] int32 -> [E, T] int32."""
    u = _mix32(_mix32(t.astype(jnp.uint32) ^ seeds[0][:, None]) + seeds[1][:, None])
    return (u % jnp.maximum(jnp.asarray(n_train, jnp.int32), 1).astype(jnp.uint32)).astype(jnp.int32)


_BLOCK = 4096  # rows per block of ``prepare``'s loops over the data

_AFFINE_LIMIT = 1 << 20  # (a * t) mod n in int32 is exact below this (see ``shuffle_order``)


def shuffle_order(key: jax.Array, num_members: int, capacity: int, n) -> jax.Array:
    """A fresh random order of [0, n) per member, [E, capacity] (entries t >= n are unused).

    A sort of [E, capacity] random keys per pass costs time that grows with the buffer's capacity
    whatever n is (docs/benchmarks.md, "Throughput and compile time, 2026-12-15"), so the order is a
    random affine permutation ``t -> (a t + c) mod n`` with a random stride a coprime to n and a
    random offset c, per member (``_affine_params``, ``_affine_order``): no sort. Each member's bootstrap
    rows are i.i.d. draws, so walking them in any order that changes every pass gives minibatches
    with the same distribution as a uniformly random shuffle. Capacities of 2^20 rows or more fall
    back to the sort.
    """
    if capacity >= _AFFINE_LIMIT:
        u = jax.random.uniform(key, (num_members, capacity))
        return jnp.argsort(jnp.where(jnp.arange(capacity) < n, u, 2.0), axis=-1).astype(jnp.int32)
    a, c, n = _affine_params(key, num_members, n)
    return _affine_order(a, c, n, jnp.arange(capacity, dtype=jnp.int32)[None, :])


def _affine_params(key: jax.Array, num_members: int, n):
    """``shuffle_order``'s random stride a [E] (coprime to n) and offset c [E], and n (at least 1)."""
    n = jnp.maximum(jnp.asarray(n, jnp.int32), 1)
    k_a, k_c = jax.random.split(key)
    candidates = jax.random.randint(k_a, (num_members, 32), 1, jnp.maximum(n, 2))
    coprime = jnp.gcd(candidates, n) == 1
    a = jnp.where(jnp.any(coprime, axis=-1), candidates[jnp.arange(num_members), jnp.argmax(coprime, axis=-1)], 1)
    c = jax.random.randint(k_c, (num_members,), 0, n)
    return a, c, n


def _affine_order(a: jax.Array, c: jax.Array, n: jax.Array, t: jax.Array) -> jax.Array:
    """Positions t [1 or E, T] of each member's order: (a t + c) mod n, exact in int32 -> [E, T]."""
    hi, lo = t >> 10, t & 1023  # a * t mod n = ((a * hi mod n) * 1024 + a * lo) mod n, all < 2^31
    at = (((a[:, None] * hi) % n) * 1024 % n + (a[:, None] * lo) % n) % n
    return (at + c[:, None]) % n


def batch(d: "TrainingData", rows: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The standardized inputs x [..., in] and the targets y [..., D] of buffer rows ``rows`` [...]
    (rows < size), gathered from the buffer and standardized with the training's normalizer."""
    obs, act = data_field(d.data, "obs")[rows], data_field(d.data, "act")[rows]
    y = model_targets(obs, data_field(d.data, "reward")[rows], data_field(d.data, "next_obs")[rows])
    return normalize(d.normalizer, model_inputs(obs, act)), y


def _rows_step(params: ModelParams, opt_state, d: "TrainingData", rows_b: jax.Array, valid: jax.Array,
               config: DynamicsConfig):
    """One Adam step of all members on their minibatches of buffer rows ``rows_b`` [E, bs], positions
    where ``valid`` [bs] is false masked out. Returns (params, opt_state, nll [E])."""
    params, opt_state, _, nll = nets.gradient_step(optimizer(config), model_loss, params, opt_state,
                                                   *batch(d, rows_b), valid, config)
    return params, opt_state, nll


def _windows_step(params: ModelParams, opt_state, d: "TrainingData", rows_b: jax.Array, valid: jax.Array,
                  config: DynamicsConfig):
    """``_rows_step`` with a multi-step loss (``multistep_training_loss``): the windows start at the
    minibatch's rows. Returns (params, opt_state, nll [E], multistep [E])."""
    params, opt_state, _, (nll, ms) = nets.gradient_step(
        optimizer(config), multistep_training_loss, params, opt_state, *batch(d, rows_b), valid,
        windows(d, rows_b, valid, config), d.normalizer, d.target_std, config)
    return params, opt_state, nll, ms


def minibatch_step(params: ModelParams, opt_state, d: "TrainingData", rows: jax.Array, b, config: DynamicsConfig):
    """One Adam step of all members: member e's minibatch ``b`` is buffer rows ``rows[e, b*bs :
    (b+1)*bs]`` (a pass's rows, ``pass_rows``) of the prepared data ``d``; positions >= ``n_train``
    (the last, partial minibatch) are masked out. Returns (params, opt_state, nll [E])."""
    bs, N = config.batch_size, rows.shape[-1]
    p = b * bs + jnp.arange(bs)
    return _rows_step(params, opt_state, d, rows[:, jnp.minimum(p, N - 1)], p < d.n_train, config)


class TrainingData(NamedTuple):
    """One training's data, prepared once (``prepare``) at a cost that follows the buffer's fill, not
    its capacity: the buffer's rows ``data`` themselves (obs, act, reward, next_obs, and terminated
    for a multi-step loss; read where a minibatch needs them, ``batch``), the split ``order`` (position
    p < size holds buffer row order[p]: the holdout is positions [0, n_hold), the training set the
    next n_train), the bootstrap's hash ``seeds`` [2, E] (``bootstrap_positions``), the refit
    normalizer, the holdout ``xh [H, in]``, ``yh [H, D]`` (the first ``n_hold`` rows are used), the
    counts and the fill ``size``; with a multi-step loss also the floored target std [D] over the
    training rows."""

    data: Any
    order: jax.Array
    seeds: jax.Array
    xh: jax.Array
    yh: jax.Array
    normalizer: Normalizer
    n_train: jax.Array
    n_hold: jax.Array
    size: jax.Array
    target_std: Any = None  # the multi-step loss's (``DynamicsConfig.multistep``; None otherwise)


def prepare(data, size, key: jax.Array, config: DynamicsConfig) -> TrainingData:
    """Steps 1-3 of ``train``: the holdout split, the normalizer refit on the training inputs and each
    member's bootstrap. ``data``, ``size`` as in ``train``; ``key`` is ``train``'s first split key pair.
    Every loop here runs over the filled rows, in blocks, so a training's set-up costs O(size)."""
    E = config.ensemble_size
    obs = data_field(data, "obs")
    N, obs_dim = obs.shape[0], obs.shape[-1]
    H = min(config.max_holdout, N)  # static holdout slots; the first n_hold are used
    size = jnp.clip(jnp.asarray(size, jnp.int32), 1, N)
    n_hold = jnp.minimum(jnp.floor(size.astype(jnp.float32) * config.holdout_ratio).astype(jnp.int32),
                         config.max_holdout)
    n_hold = jnp.minimum(n_hold, size - 1)  # keep at least one training row
    n_train = size - n_hold
    k_perm, k_boot = key

    # 1. split: a random permutation of the filled rows (``random_permutation``), tabulated.
    order = _split_order(jax.random.bits(k_perm, (4,), jnp.uint32), size, N)

    # 2. normalizer on the training inputs (and the multi-step loss's target std on its targets).
    def values(rows):
        o, a = obs[rows], data_field(data, "act")[rows]
        x = model_inputs(o, a)
        if not config.multistep:
            return x
        return jnp.concatenate([x, model_targets(o, data_field(data, "reward")[rows],
                                                 data_field(data, "next_obs")[rows])], axis=-1)

    mean, std = training_moments(values, order, n_hold, n_train)
    in_dim = data_field(data, "act").shape[-1] + obs_dim
    floored = lambda s, floor: jnp.where(s < floor, 1.0, s)
    normalizer = Normalizer(mean=mean[:in_dim], std=floored(std[:in_dim], config.input_std_floor))
    target_std = floored(std[in_dim:], config.target_std_floor) if config.multistep else None

    # 3. bootstrap: member e's t-th training sample is position n_hold + bootstrap_positions(e, t).
    seeds = jax.random.bits(k_boot, (2, E), jnp.uint32)
    d = TrainingData(data=data, order=order, seeds=seeds, xh=None, yh=None, normalizer=normalizer,
                     n_train=n_train, n_hold=n_hold, size=size, target_std=target_std)
    xh, yh = batch(d, order[:H])
    return d._replace(xh=xh, yh=yh)


def _split_order(keys: jax.Array, size, N: int) -> jax.Array:
    """``random_permutation(keys, size, p)`` for every position p < size, [ceil(N / B) * B] int32 (the
    entries from size on hold 0), written block by block for the ceil(size / B) blocks that hold one."""
    B = min(_BLOCK, N)

    def block(i, order):
        p = i * B + jnp.arange(B, dtype=jnp.int32)
        inside = p < size
        rows = jnp.where(inside, random_permutation(keys, size, jnp.where(inside, p, 0)), 0)
        return jax.lax.dynamic_update_slice(order, rows, (i * B,))

    return jax.lax.fori_loop(0, (size + B - 1) // B, block, jnp.zeros((-(-N // B) * B,), jnp.int32))


def training_moments(values, order: jax.Array, start, n) -> tuple[jax.Array, jax.Array]:
    """Per-dim mean and (population) std of ``values(rows)`` ([B, D] for buffer rows [B]) over the rows
    order[start : start + n], n >= 1: two passes (the mean, then the squared deviations from it) over
    ceil(n / B) blocks of rows. Returns ([D], [D])."""
    B = min(_BLOCK, order.shape[0])

    def block_sum(f):
        def body(i, total):
            j = i * B + jnp.arange(B)
            v = values(order[jnp.minimum(start + j, order.shape[0] - 1)])
            return total + jnp.sum(jnp.where((j < n)[:, None], f(v), 0.0), axis=0)
        dims = jax.eval_shape(values, order[:B]).shape[-1]
        return jax.lax.fori_loop(0, (n + B - 1) // B, body, jnp.zeros((dims,), jnp.float32)) / n

    mean = block_sum(lambda v: v)
    return mean, jnp.sqrt(block_sum(lambda v: jnp.square(v - mean)))


def windows(d: TrainingData, rows_b: jax.Array, valid: jax.Array, config: DynamicsConfig) -> tuple:
    """The multi-step loss's windows starting at buffer rows rows_b [E, B] (``valid`` [B] as a
    minibatch's): rows i, ..., i + H - 1 of the buffer as (obs_w, act_w, y_w, cont_w, valid_w) of
    ``multistep_loss``, [E, B, H, ...]; a step past the last filled row is not valid (and reads zeros).
    cont_w is ``continues`` at those rows alone."""
    obs = data_field(d.data, "obs")
    N = obs.shape[0]
    rows_w = rows_b[..., None] + jnp.arange(config.multistep_h)  # [E, B, H]
    idx = jnp.minimum(rows_w, N - 1)
    filled = rows_w < d.size
    keep = lambda v: jnp.where(filled.reshape(filled.shape + (1,) * (v.ndim - filled.ndim)), v, 0.0)
    obs_w = keep(obs[idx])
    y_w = keep(model_targets(obs[idx], data_field(d.data, "reward")[idx], data_field(d.data, "next_obs")[idx]))
    return obs_w, keep(data_field(d.data, "act")[idx]), y_w, continues(d.data, d.size, idx), valid[:, None] & filled


def num_minibatches(d: TrainingData, config: DynamicsConfig) -> jax.Array:
    """Adam steps per pass: ceil(n_train / batch)."""
    return (d.n_train + config.batch_size - 1) // config.batch_size


def training_keys(key: jax.Array) -> tuple[tuple, jax.Array]:
    """``train``'s split of its key: ((k_perm, k_boot) for ``prepare``, the passes' key)."""
    k_perm, k_boot, k_loop = jax.random.split(key, 3)
    return (k_perm, k_boot), k_loop


def capacity(d: TrainingData) -> int:
    """The buffer's rows N (static)."""
    return data_field(d.data, "obs").shape[0]


def draw_rows(d: TrainingData, draws: jax.Array) -> jax.Array:
    """The buffer rows of bootstrap draws ``draws`` [1 or E, T] (member e's draw numbers): [E, T]."""
    return d.order[d.n_hold + bootstrap_positions(d.seeds, d.n_train, draws)]


def pass_rows(d: TrainingData, key: jax.Array, config: DynamicsConfig) -> jax.Array:
    """The buffer rows [E, N] one pass walks in minibatches: each member's bootstrap draws in a fresh
    order (``shuffle_order``; only the first n_train entries are used)."""
    return draw_rows(d, shuffle_order(key, config.ensemble_size, capacity(d), d.n_train))


def train_pass(params: ModelParams, opt_state, d: TrainingData, key: jax.Array, config: DynamicsConfig,
               num_steps=None):
    """One pass (step 4 of ``train``): every member walks a fresh shuffle of its bootstrap in
    minibatches (the rows of ``pass_rows``); ``num_steps`` (may be traced) stops after that many
    minibatches (default: all, ``num_minibatches``). Returns (params, opt_state, mean minibatch NLL
    [E], mean minibatch multi-step loss [E]; NaN when the loss has none).

    Below 2^20 buffer rows each minibatch's rows are computed from the affine shuffle directly (the
    same rows ``pass_rows`` lists, so the same numbers), rather than listing all [E, capacity] of
    them every pass: that per-pass work grew with the buffer's capacity, not with its fill."""
    E, bs, N = config.ensemble_size, config.batch_size, capacity(d)
    num_batches = num_minibatches(d, config) if num_steps is None else num_steps
    if N >= _AFFINE_LIMIT:
        rows = pass_rows(d, key, config)
        minibatch = lambda b: rows[:, jnp.minimum(b * bs + jnp.arange(bs), N - 1)]
    else:
        a, c, n = _affine_params(key, E, d.n_train)
        minibatch = lambda b: draw_rows(d, _affine_order(a, c, n, jnp.minimum(b * bs + jnp.arange(bs), N - 1)[None, :]))

    def step(b, carry):
        params, opt_state, nll_sum, ms_sum = carry
        valid = b * bs + jnp.arange(bs) < d.n_train
        if config.multistep:
            params, opt_state, nll, ms = _windows_step(params, opt_state, d, minibatch(b), valid, config)
        else:
            params, opt_state, nll = _rows_step(params, opt_state, d, minibatch(b), valid, config)
            ms = 0.0
        return params, opt_state, nll_sum + nll, ms_sum + ms

    zero = jnp.zeros((E,))
    params, opt_state, nll_sum, ms_sum = jax.lax.fori_loop(0, num_batches, step, (params, opt_state, zero, zero))
    count = jnp.maximum(num_batches, 1)
    ms_mean = ms_sum / count if config.multistep else jnp.full((E,), jnp.nan)
    return params, opt_state, nll_sum / count, ms_mean


def train(state: ModelState, data, size, key: jax.Array, config: DynamicsConfig):
    """Train on the first ``size`` rows of ``data`` until holdout early stopping (MBPO's procedure).

    data: a ``buffers.Transition`` (or any pytree or mapping with its obs, act, reward and next_obs),
    capacity N (static). size: int32 scalar, traced or not, 1 <= size <= N
    (clipped into that range; pass it as a ``jnp.int32`` every time, since a Python int and an array
    are different jit signatures).
    1. A random permutation of [0, size) splits holdout (first n_hold = min(floor(ratio*size),
       max_holdout)) from training rows (n_train = size - n_hold). Rows >= size are masked out with
       ``where`` before any arithmetic, so they may hold garbage or NaN without effect.
    2. The normalizer is refit on the training inputs; params and Adam state continue (warm start).
    3. Each member draws its own bootstrap: n_train row indices with replacement.
    4. A pass = ceil(n_train / batch) Adam steps; each member walks a fresh shuffle of its bootstrap
       (the last minibatch is partial, masked). After each pass: holdout MSE per member; a member
       improved if MSE < (1 - threshold) * its last improved MSE; stop when no member improved for
       more than ``patience`` passes, or after ``max_passes``.
    5. Each member's weights are restored to its pass with the lowest holdout MSE (the true minimum;
       the reference code keeps the last pass that beat its snapshot by > 1%, which can be slightly
       worse); the shared log-variance bounds and the Adam state keep their final values, as in the
       reference code. Elites = the ``num_elites`` members with the lowest holdout MSE after restore.
    Returns (state, metrics) with metrics: passes, grad_steps, stopped_early, n_train, n_holdout,
    train_nll [E] (mean over the last pass), multistep_loss (the last pass's mean multi-step loss,
    averaged over members; NaN when ``config.loss`` is "nll"), the one-step errors of ``mse_metrics``
    (holdout and training MSE per member and over the elites, the elites) and holdout_mse_history
    [history_length, E] if configured (NaN after the end). With a multi-step loss (``config.loss``)
    each minibatch step also unrolls H-step windows from its rows (``multistep_training_loss``);
    early stopping stays on the one-step holdout MSE.
    """
    E = config.ensemble_size
    _check_state(state, config)
    prepare_keys, k_loop = training_keys(key)
    d = prepare(data, size, prepare_keys, config)

    def one_pass(c):
        key, k_shuf = jax.random.split(c["key"])
        params, opt_state, train_nll, train_ms = train_pass(c["params"], c["opt_state"], d, k_shuf, config)
        mse = holdout_mse(params, d.xh, d.yh, d.n_hold)
        improved = mse < (1.0 - config.improvement_threshold) * c["ref_mse"]
        better = mse < c["best_mse"]
        out = dict(
            key=key, params=params, opt_state=opt_state,
            best_params=member_select(better, params, c["best_params"]),
            best_mse=jnp.where(better, mse, c["best_mse"]),
            ref_mse=jnp.where(improved, mse, c["ref_mse"]),
            since=jnp.where(jnp.any(improved), 0, c["since"] + 1),
            passes=c["passes"] + 1,
            train_nll=train_nll,
            train_multistep=train_ms,
        )
        if config.history_length > 0:
            out["history"] = c["history"].at[c["passes"]].set(mse, mode="drop")
        return out

    def keep_going(c):
        return (c["passes"] < config.max_passes) & (c["since"] <= config.patience)

    inf = jnp.full((E,), jnp.inf)
    carry = dict(
        key=k_loop, params=state.params, opt_state=state.opt_state, best_params=state.params,
        best_mse=inf, ref_mse=inf, since=jnp.zeros((), jnp.int32), passes=jnp.zeros((), jnp.int32),
        train_nll=jnp.full((E,), jnp.nan), train_multistep=jnp.full((E,), jnp.nan),
    )
    if config.history_length > 0:
        carry["history"] = jnp.full((config.history_length, E), jnp.nan)
    return _finish(jax.lax.while_loop(keep_going, one_pass, carry), d, config)


def _check_state(state: ModelState, config: DynamicsConfig) -> None:
    if state.params.decoder["w"].shape[0] != config.ensemble_size or state.elites.shape[0] != config.num_elites:
        raise ValueError("state was not initialized with this config (ensemble_size / num_elites)")


def train_steps(state: ModelState, data, size, n_steps, key: jax.Array, config: DynamicsConfig):
    """Exactly ``n_steps`` Adam minibatch steps (SLBO's fixed model steps between policy updates), no
    early stopping: ``train``'s steps 1-3 (same keys, so the same holdout split, normalizer refit and
    bootstraps), then passes of ``train_pass`` as in ``train`` (the same shuffles), the last one cut
    after the remaining steps. ``n_steps`` may be traced (a pass loop of traced length) or a Python
    int. No weights are restored; the elites are the ``num_elites`` members of lowest holdout MSE at
    the end (``trained_state``). Returns (state, metrics) with metrics: passes (begun), grad_steps,
    stopped_early (False), n_train, n_holdout, train_nll [E] and multistep_loss (means over the last
    pass's steps; multistep_loss averaged over members, NaN for loss "nll") and ``mse_metrics``:
    the keys of ``train``'s metrics.
    """
    _check_state(state, config)
    prepare_keys, k_loop = training_keys(key)
    return steps_on(state, prepare(data, size, prepare_keys, config), n_steps, k_loop, config)


def steps_on(state: ModelState, d: TrainingData, n_steps, key: jax.Array, config: DynamicsConfig):
    """``train_steps`` on data already prepared (``prepare``), ``key`` the passes' key: SLBO prepares
    a stage's data once and runs several rounds of steps on it. Same returns as ``train_steps``."""
    E = config.ensemble_size
    per_pass = num_minibatches(d, config)
    n_steps = jnp.maximum(jnp.asarray(n_steps, jnp.int32), 0)

    def one_pass(c):
        key, k_shuf = jax.random.split(c["key"])
        steps = jnp.minimum(per_pass, n_steps - c["done"])
        params, opt_state, nll, ms = train_pass(c["params"], c["opt_state"], d, k_shuf, config, steps)
        return dict(key=key, params=params, opt_state=opt_state, done=c["done"] + steps,
                    passes=c["passes"] + 1, train_nll=nll, train_multistep=ms)

    zero = jnp.zeros((), jnp.int32)
    c = jax.lax.while_loop(lambda c: c["done"] < n_steps, one_pass, dict(
        key=key, params=state.params, opt_state=state.opt_state, done=zero, passes=zero,
        train_nll=jnp.full((E,), jnp.nan), train_multistep=jnp.full((E,), jnp.nan)))
    new_state, mse = trained_state(c["params"], c["opt_state"], d, config)
    metrics = dict(passes=c["passes"], grad_steps=c["done"], stopped_early=jnp.asarray(False),
                   n_train=d.n_train, n_holdout=d.n_hold, train_nll=c["train_nll"],
                   multistep_loss=jnp.mean(c["train_multistep"]), **mse_metrics(new_state, mse, d))
    return new_state, metrics


def _finish(c: dict, d: TrainingData, config: DynamicsConfig):
    """Step 5 of ``train``: each member's best weights (a member that never had a finite holdout MSE
    keeps its warm-start weights; the shared log-variance bounds in best_params are the last pass's),
    the elites, the metrics."""
    new_state, mse = trained_state(c["best_params"], c["opt_state"], d, config)
    metrics = dict(passes=c["passes"], grad_steps=c["passes"] * num_minibatches(d, config),
                   stopped_early=c["since"] > config.patience, n_train=d.n_train, n_holdout=d.n_hold,
                   train_nll=c["train_nll"], multistep_loss=jnp.mean(c["train_multistep"]),
                   **mse_metrics(new_state, mse, d))
    if config.history_length > 0:
        metrics["holdout_mse_history"] = c["history"]
    return new_state, metrics


def mse_metrics(state: ModelState, mse: jax.Array, d: TrainingData) -> dict:
    """A training's one-step errors of the state it ends in: holdout_mse [E] (``mse``), elites [K],
    elite_holdout_mse, train_mse [E] (``rows_mse`` over the training set's first min(n_train, H)
    rows in the split's random order, H the holdout's slots: a uniform sample without replacement,
    not the bootstraps, at a cost that stays fixed as the buffer fills) and elite_train_mse (both
    means over the elites)."""
    train_mse = rows_mse(state.params, lambda rows: batch(d, rows), d.order, d.n_hold,
                         jnp.minimum(d.n_train, d.xh.shape[0]))
    elites = state.elites
    return dict(holdout_mse=mse, elites=elites, elite_holdout_mse=jnp.mean(mse[elites]), train_mse=train_mse,
                elite_train_mse=jnp.mean(train_mse[elites]))


def trained_state(params: ModelParams, opt_state, d: TrainingData, config: DynamicsConfig):
    """The model state a training ends in with these ``params``: the refit normalizer and the
    ``num_elites`` members of lowest holdout MSE as elites. Returns (state, holdout MSE [E])."""
    mse = holdout_mse(params, d.xh, d.yh, d.n_hold)
    elites = jnp.argsort(mse)[:config.num_elites].astype(jnp.int32)
    return ModelState(params=params, opt_state=opt_state, normalizer=d.normalizer, elites=elites), mse
