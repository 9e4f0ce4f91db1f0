"""Training the dynamics ensemble (``dynamics``) on real transitions: the data prepared once per
training (bootstrap draws, standardization, the holdout split), minibatch passes with early stopping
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


def bootstrap_indices(key: jax.Array, num_members: int, capacity: int, n_train) -> jax.Array:
    """Each member's bootstrap: i.i.d. uniform draws from [0, n_train) with replacement, [E, capacity];
    entries t < n_train form member e's bootstrap sample (n_train may be traced)."""
    return jax.random.randint(key, (num_members, capacity), 0, n_train)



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


def _rows_step(params: ModelParams, opt_state, x: jax.Array, y: jax.Array, rows_b: jax.Array, valid: jax.Array,
               config: DynamicsConfig):
    """One Adam step of all members on their minibatches ``x[rows_b], y[rows_b]`` (rows_b [E, bs]),
    positions where ``valid`` [bs] is false masked out. Returns (params, opt_state, nll [E])."""
    params, opt_state, _, nll = nets.gradient_step(optimizer(config), model_loss, params, opt_state, x[rows_b],
                                                   y[rows_b], valid, config)
    return params, opt_state, nll


def _windows_step(params: ModelParams, opt_state, d: "TrainingData", rows_b: jax.Array, valid: jax.Array,
                  config: DynamicsConfig):
    """``_rows_step`` with a multi-step loss (``multistep_training_loss``): the windows start at the
    minibatch's rows. Returns (params, opt_state, nll [E], multistep [E])."""
    params, opt_state, _, (nll, ms) = nets.gradient_step(
        optimizer(config), multistep_training_loss, params, opt_state, d.x[rows_b], d.y[rows_b], valid,
        windows(d, rows_b, valid, config), d.normalizer, d.target_std, config)
    return params, opt_state, nll, ms


def minibatch_step(params: ModelParams, opt_state, x: jax.Array, y: jax.Array, rows: jax.Array, b, n_train,
                   config: DynamicsConfig):
    """One Adam step of all members: member e's minibatch ``b`` is rows ``rows[e, b*bs : (b+1)*bs]`` of
    the standardized inputs ``x [N, in]`` and targets ``y [N, out]``; positions >= ``n_train`` (the
    last, partial minibatch) are masked out. Returns (params, opt_state, nll [E])."""
    bs, N = config.batch_size, x.shape[0]
    p = b * bs + jnp.arange(bs)
    return _rows_step(params, opt_state, x, y, rows[:, jnp.minimum(p, N - 1)], p < n_train, config)


class TrainingData(NamedTuple):
    """One training's data, prepared once (``prepare``): standardized inputs ``x [N, in]`` and targets
    ``y [N, D]`` of every buffer row (rows >= size zeroed), each member's bootstrap rows
    ``train_rows [E, N]`` (the first ``n_train`` are its sample), the holdout ``xh [H, in]``,
    ``yh [H, D]`` (the first ``n_hold`` rows are used), the refit normalizer, the counts and the
    split's ``order [N]`` (the holdout is rows order[:n_hold], the training set the next n_train);
    with a multi-step loss also what its windows need."""

    x: jax.Array
    y: jax.Array
    train_rows: jax.Array
    xh: jax.Array
    yh: jax.Array
    normalizer: Normalizer
    n_train: jax.Array
    n_hold: jax.Array
    order: jax.Array
    # The multi-step loss's (``DynamicsConfig.multistep``; None otherwise): the raw inputs
    # x_raw [N, in] (rows >= size zeroed), cont [N] (``continues``), the floored target std [D]
    # over the training rows, and size.
    x_raw: Any = None
    cont: Any = None
    target_std: Any = None
    size: Any = None


def prepare(data, size, key: jax.Array, config: DynamicsConfig) -> TrainingData:
    """Steps 1-3 of ``train``: the holdout split, the normalizer refit on the training inputs and each
    member's bootstrap. ``data``, ``size`` as in ``train``; ``key`` is ``train``'s first split key pair."""
    E = config.ensemble_size
    obs, act = data_field(data, "obs"), data_field(data, "act")
    reward, next_obs = data_field(data, "reward"), data_field(data, "next_obs")
    N = obs.shape[0]
    H = min(config.max_holdout, N)  # static holdout slots; the first n_hold are used
    size = jnp.clip(jnp.asarray(size, jnp.int32), 1, N)
    n_hold = jnp.minimum(jnp.floor(size.astype(jnp.float32) * config.holdout_ratio).astype(jnp.int32),
                         config.max_holdout)
    n_hold = jnp.minimum(n_hold, size - 1)  # keep at least one training row
    n_train = size - n_hold
    k_perm, k_boot = key

    # 1. split: valid rows first in random order (rows >= size get key 2 > any uniform draw).
    ar = jnp.arange(N)
    valid = ar < size
    perm = jnp.argsort(jnp.where(valid, jax.random.uniform(k_perm, (N,)), 2.0))
    rank = jnp.zeros((N,), jnp.int32).at[perm].set(ar.astype(jnp.int32))  # position of row i in perm
    is_train = valid & (rank >= n_hold)

    # 2. normalizer on training inputs; garbage rows are zeroed before they touch arithmetic.
    x_raw = jnp.where(valid[:, None], model_inputs(obs, act), 0.0)
    y_all = jnp.where(valid[:, None], model_targets(obs, reward, next_obs), 0.0)
    w = is_train[:, None].astype(x_raw.dtype)
    mean, std = masked_moments(x_raw, w, n_train, config.input_std_floor)
    normalizer = Normalizer(mean=mean, std=std)
    x_all = jnp.where(valid[:, None], normalize(normalizer, x_raw), 0.0)
    hold_rows = perm[:H]

    # 3. bootstrap: member e's t-th training sample is row perm[n_hold + boot[e, t]], t < n_train.
    train_rows = perm[n_hold + bootstrap_indices(k_boot, E, N, n_train)]  # [E, N], all valid rows
    extra = {}
    if config.multistep:  # 4. what the windows of the multi-step loss read
        extra = dict(x_raw=x_raw, cont=continues(data, size), size=size,
                     target_std=masked_moments(y_all, w, n_train, config.target_std_floor)[1])
    return TrainingData(x=x_all, y=y_all, train_rows=train_rows, xh=x_all[hold_rows], yh=y_all[hold_rows],
                        normalizer=normalizer, n_train=n_train, n_hold=n_hold, order=perm, **extra)


def masked_moments(v: jax.Array, w: jax.Array, n, floor: float) -> tuple[jax.Array, jax.Array]:
    """Per-dim (mean, std) of the rows of v [N, D] with weight w [N, 1] in {0, 1} summing to n: [D]
    each; a dim with std < floor gets std 1 (the reference code's rule)."""
    mean = jnp.sum(v * w, axis=0) / n
    std = jnp.sqrt(jnp.sum(jnp.square(v - mean) * w, axis=0) / n)
    return mean, jnp.where(std < floor, 1.0, std)


def windows(d: TrainingData, rows_b: jax.Array, valid: jax.Array, config: DynamicsConfig) -> tuple:
    """The multi-step loss's windows starting at rows rows_b [E, B] (``valid`` [B] as a minibatch's):
    rows i, ..., i + H - 1 gathered from the prepared data as (obs_w, act_w, y_w, cont_w, valid_w) of
    ``multistep_loss``, [E, B, H, ...]; a step past the last filled row is not valid."""
    N, obs_dim = d.x.shape[0], d.y.shape[-1] - 1
    rows_w = rows_b[..., None] + jnp.arange(config.multistep_h)  # [E, B, H]
    idx = jnp.minimum(rows_w, N - 1)
    x_w = d.x_raw[idx]  # [E, B, H, in]
    valid_w = valid[:, None] & (rows_w < d.size)
    return x_w[..., :obs_dim], x_w[..., obs_dim:], d.y[idx], d.cont[idx], valid_w


def num_minibatches(d: TrainingData, config: DynamicsConfig) -> jax.Array:
    """Adam steps per pass: ceil(n_train / batch)."""
    return (d.n_train + config.batch_size - 1) // config.batch_size


def training_keys(key: jax.Array) -> tuple[tuple, jax.Array]:
    """``train``'s split of its key: ((k_perm, k_boot) for ``prepare``, the passes' key)."""
    k_perm, k_boot, k_loop = jax.random.split(key, 3)
    return (k_perm, k_boot), k_loop


def pass_rows(d: TrainingData, key: jax.Array, config: DynamicsConfig) -> jax.Array:
    """The bootstrap rows [E, N] one pass walks in minibatches: each member's bootstrap in a fresh
    order (``shuffle_order``; only the first n_train entries are used)."""
    order = shuffle_order(key, config.ensemble_size, d.x.shape[0], d.n_train)
    return jnp.take_along_axis(d.train_rows, order, axis=-1)


def train_pass(params: ModelParams, opt_state, d: TrainingData, key: jax.Array, config: DynamicsConfig,
               num_steps=None):
    """One pass (step 4 of ``train``): every member walks a fresh shuffle of its bootstrap in
    minibatches (the rows of ``pass_rows``); ``num_steps`` (may be traced) stops after that many
    minibatches (default: all, ``num_minibatches``). Returns (params, opt_state, mean minibatch NLL
    [E], mean minibatch multi-step loss [E]; NaN when the loss has none).

    Below 2^20 buffer rows each minibatch's rows are computed from the affine shuffle directly (the
    same rows ``pass_rows`` lists, so the same numbers), rather than listing all [E, capacity] of
    them every pass: that per-pass work grew with the buffer's capacity, not with its fill."""
    E, bs, N = config.ensemble_size, config.batch_size, d.x.shape[0]
    num_batches = num_minibatches(d, config) if num_steps is None else num_steps
    if N >= _AFFINE_LIMIT:
        rows = pass_rows(d, key, config)
        minibatch = lambda b: rows[:, jnp.minimum(b * bs + jnp.arange(bs), N - 1)]
    else:
        a, c, n = _affine_params(key, E, d.n_train)
        minibatch = lambda b: jnp.take_along_axis(
            d.train_rows, _affine_order(a, c, n, jnp.minimum(b * bs + jnp.arange(bs), N - 1)[None, :]), axis=-1)

    def step(b, carry):
        params, opt_state, nll_sum, ms_sum = carry
        valid = b * bs + jnp.arange(bs) < d.n_train
        if config.multistep:
            params, opt_state, nll, ms = _windows_step(params, opt_state, d, minibatch(b), valid, config)
        else:
            params, opt_state, nll = _rows_step(params, opt_state, d.x, d.y, minibatch(b), valid, config)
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
    elite_holdout_mse, train_mse [E] (``rows_mse`` over the training set, not the bootstraps) and
    elite_train_mse (both means over the elites)."""
    train_mse = rows_mse(state.params, d.x, d.y, d.order, d.n_hold, d.n_train)
    elites = state.elites
    return dict(holdout_mse=mse, elites=elites, elite_holdout_mse=jnp.mean(mse[elites]), train_mse=train_mse,
                elite_train_mse=jnp.mean(train_mse[elites]))


def trained_state(params: ModelParams, opt_state, d: TrainingData, config: DynamicsConfig):
    """The model state a training ends in with these ``params``: the refit normalizer and the
    ``num_elites`` members of lowest holdout MSE as elites. Returns (state, holdout MSE [E])."""
    mse = holdout_mse(params, d.xh, d.yh, d.n_hold)
    elites = jnp.argsort(mse)[:config.num_elites].astype(jnp.int32)
    return ModelState(params=params, opt_state=opt_state, normalizer=d.normalizer, elites=elites), mse
