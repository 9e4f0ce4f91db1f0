"""Bootstrapped ensemble of probabilistic MLPs: the dynamics model that MBPO and AMPO share.

Each of E members maps standardized ``x = [s, a]`` to a diagonal Gaussian over the targets
``y = [r, s' - s]`` (reward first). The network is split into

- ``features``: the hidden layers (4 x 200, swish), ``x -> h: [E, B, 200]``. AMPO's adaptation
  replaces this subtree (``ModelParams.features``) and nothing else;
- ``decoder``: one linear layer ``h -> (mean, raw log-variance)``, then the soft bounds with the
  learned ``max_logvar`` / ``min_logvar``, which belong to the decoder subtree.

The model is exactly ``decode(params.decoder, features(params.features, x))``. All E members live in
stacked weight arrays ``w: [E, in, out]`` and are evaluated with one batched matmul per layer.

The means are trained by the Gaussian NLL (``model_loss``), or with ``DynamicsConfig.loss`` by SLBO's
multi-step loss over H-step windows of real transitions, alone or added (``multistep_loss``).

Components follow the optax style: pure functions of pytrees (``init``, ``train``, ``step``), with
the numbers of docs/design.md ("Dynamics model") in ``DynamicsConfig``. ``train`` is jittable with the config as a
static argument (``jax.jit(train, static_argnames="config")``); buffer capacity is static, the fill
level ``size`` is a traced int, so the buffer filling up never recompiles.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import optax
from flax import struct

from ampo_jax import nets

# ----------------------------------------------------------------------------------------------
# Config, data, state
# ----------------------------------------------------------------------------------------------


LOSSES = ("nll", "multistep", "nll+multistep")  # ``DynamicsConfig.loss``


@dataclasses.dataclass(frozen=True)
class DynamicsConfig:
    """Every number of the dynamics model (docs/design.md). Frozen and hashable: a static arg."""

    ensemble_size: int = 7
    num_elites: int = 5
    hidden_sizes: tuple[int, ...] = (200, 200, 200, 200)  # swish after each; the last is the feature
    # L2 decay c * sum(W^2) / 2 per layer: the hidden layers, then the output (decoder) layer.
    weight_decays: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
    learning_rate: float = 1e-3  # Adam
    batch_size: int = 256
    holdout_ratio: float = 0.2  # holdout = min(floor(holdout_ratio * size), max_holdout)
    max_holdout: int = 5000
    improvement_threshold: float = 0.01  # a member improved if its holdout MSE fell by > 1% relative
    patience: int = 5  # stop when no member improved for more than `patience` consecutive passes
    max_passes: int = 1000  # safety cap on passes per training (the reference code has none)
    # Inputs standardized by the training inputs' mean/std; a dim with std < floor gets std 1 (the
    # reference code's rule with floor 1e-12; 1e-6 keeps float32 noise in a constant dim from being
    # magnified by 1e6).
    input_std_floor: float = 1e-6
    init_max_logvar: float = 0.5
    init_min_logvar: float = -10.0
    logvar_bound_coef: float = 0.01  # loss += coef * (sum max_logvar - sum min_logvar)
    history_length: int = 0  # > 0: metrics carry the per-pass holdout MSE [history_length, E]
    # What trains the means (docs/design.md, "The multi-step model loss (SLBO)"): "nll" the Gaussian
    # NLL; "multistep" SLBO's H-step loss alone (the log-variance head still fits the one-step
    # spread by the NLL, with the mean stop-gradiented); "nll+multistep" their sum.
    loss: str = "nll"
    multistep_h: int = 2  # H: transitions per window of the multi-step loss (SLBO's default 2)
    # The multi-step errors are divided by the targets' per-dim std over the training rows; a dim
    # with std < floor gets std 1 (the input normalizer's rule: a constant reward stays in its units).
    target_std_floor: float = 1e-6

    def __post_init__(self):
        if len(self.weight_decays) != len(self.hidden_sizes) + 1:
            raise ValueError("weight_decays needs one coefficient per hidden layer plus the output layer")
        if not 0 < self.num_elites <= self.ensemble_size:
            raise ValueError("need 0 < num_elites <= ensemble_size")
        if self.loss not in LOSSES:
            raise ValueError(f"model loss {self.loss!r} is not one of {', '.join(LOSSES)}")
        if isinstance(self.multistep_h, bool) or not isinstance(self.multistep_h, int) or self.multistep_h < 1:
            raise ValueError(f"multistep_h must be an integer >= 1, got {self.multistep_h!r}")

    @property
    def multistep(self) -> bool:
        """The loss includes SLBO's multi-step loss (``loss`` is "multistep" or "nll+multistep")."""
        return self.loss != "nll"


class Normalizer(struct.PyTreeNode):
    """Input standardization ``(x - mean) / std``; mean, std: [obs_dim + act_dim]."""

    mean: jax.Array
    std: jax.Array


class ModelParams(struct.PyTreeNode):
    """features: tuple of {"w": [E, in, out], "b": [E, out]} per hidden layer.
    decoder: {"w": [E, hidden, 2 * D], "b": [E, 2 * D], "max_logvar": [D], "min_logvar": [D]},
    D = 1 + obs_dim. The log-variance bounds are shared by all members (as in the reference code:
    one penalty term, and they are not part of the per-member best-weights snapshots)."""

    features: tuple
    decoder: dict


class ModelState(struct.PyTreeNode):
    """params, Adam state (persists across trainings: warm start), input normalizer, elites [K]."""

    params: ModelParams
    opt_state: Any
    normalizer: Normalizer
    elites: jax.Array


_MEMBER_KEYS = ("w", "b")  # decoder leaves with a leading ensemble axis (the bounds have none)


def _optimizer(config: DynamicsConfig) -> optax.GradientTransformation:
    return optax.adam(config.learning_rate)


def init(key: jax.Array, obs_dim: int, act_dim: int, config: DynamicsConfig) -> ModelState:
    """Fresh ensemble. Weights ~ truncated normal, std 1 / (2 sqrt(fan_in)), biases 0 (reference code)."""
    E, in_dim, out_dim = config.ensemble_size, obs_dim + act_dim, 1 + obs_dim
    sizes = (in_dim,) + tuple(config.hidden_sizes) + (2 * out_dim,)
    layers = nets.mlp_init(key, sizes, nets.truncated_normal, lead=(E,))
    decoder = dict(layers[-1])
    # dtype given explicitly: a weakly typed leaf would make the first train call compile twice.
    decoder["max_logvar"] = jnp.full((out_dim,), config.init_max_logvar, jnp.float32)
    decoder["min_logvar"] = jnp.full((out_dim,), config.init_min_logvar, jnp.float32)
    params = ModelParams(features=tuple(layers[:-1]), decoder=decoder)
    return ModelState(
        params=params,
        opt_state=_optimizer(config).init(params),
        normalizer=Normalizer(mean=jnp.zeros((in_dim,), jnp.float32), std=jnp.ones((in_dim,), jnp.float32)),
        elites=jnp.arange(config.num_elites, dtype=jnp.int32),
    )


# ----------------------------------------------------------------------------------------------
# The network and the paper's equations
# ----------------------------------------------------------------------------------------------


def features(feature_params, x: jax.Array) -> jax.Array:
    """Hidden layers: x [B, in] (same inputs for every member) or [E, B, in] -> h [E, B, hidden[-1]].

    ``feature_params`` is ``ModelParams.features`` (a whole ``ModelParams`` is also accepted).
    """
    if isinstance(feature_params, ModelParams):
        feature_params = feature_params.features
    return nets.mlp_apply(feature_params, x, jax.nn.swish, final_activation=jax.nn.swish)


def soft_bound_logvar(raw: jax.Array, min_logvar: jax.Array, max_logvar: jax.Array) -> jax.Array:
    """Soft log-variance bounds of PETS/MBPO; the result lies in (min, max + log1p(exp(min - max)))."""
    # lv = max - softplus(max - raw);  lv = min + softplus(lv - min)
    lv = max_logvar - jax.nn.softplus(max_logvar - raw)
    return min_logvar + jax.nn.softplus(lv - min_logvar)


def decode(decoder_params, h: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Output layer: h [E, B, hidden] -> (mean, logvar), each [E, B, D] over targets [r, s' - s].

    ``decoder_params`` is ``ModelParams.decoder`` (a whole ``ModelParams`` is also accepted).
    """
    if isinstance(decoder_params, ModelParams):
        decoder_params = decoder_params.decoder
    out = nets.dense(decoder_params, h)
    mean, raw = jnp.split(out, 2, axis=-1)
    return mean, soft_bound_logvar(raw, decoder_params["min_logvar"], decoder_params["max_logvar"])


def apply(params: ModelParams, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The model: ``decode(features(x))``; x [B, in] or [E, B, in] standardized -> mean, logvar [E, B, D]."""
    return decode(params.decoder, features(params.features, x))


def gaussian_nll(mean: jax.Array, logvar: jax.Array, target: jax.Array) -> jax.Array:
    """Elementwise Gaussian NLL without constants (PETS eq. / MBPO loss); same shape as the inputs."""
    # nll = (mu - y)^2 * exp(-lv) + lv
    return jnp.square(mean - target) * jnp.exp(-logvar) + logvar


def layer_decay(features: tuple, decoder_w: jax.Array, decays: tuple[float, ...]) -> jax.Array:
    """sum_l c_l * sum(W_l^2) / 2 over the hidden layers' and the decoder's weights, summed over
    members; one coefficient per layer (``DynamicsConfig`` checks the count)."""
    ws = [layer["w"] for layer in features] + [decoder_w]
    return sum(c * 0.5 * jnp.sum(jnp.square(w)) for c, w in zip(decays, ws))


def weight_decay_loss(params: ModelParams, config: DynamicsConfig) -> jax.Array:
    """L2 decay summed over members: sum_l c_l * sum(W_l^2) / 2 (weights only, as the reference code)."""
    return layer_decay(params.features, params.decoder["w"], config.weight_decays)


def logvar_bound_penalty(params: ModelParams, config: DynamicsConfig) -> jax.Array:
    """Keeps the learned bounds tight: coef * (sum max_logvar - sum min_logvar)."""
    d = params.decoder
    return config.logvar_bound_coef * (jnp.sum(d["max_logvar"]) - jnp.sum(d["min_logvar"]))


def model_loss(params: ModelParams, x: jax.Array, y: jax.Array, mask: jax.Array, config: DynamicsConfig):
    """Training loss. x [E, B, in] standardized, y [E, B, D], mask [B] (valid rows).

    Returns (total, nll [E]) with nll_e = masked mean over batch and dims of ``gaussian_nll`` and
    total = sum_e nll_e + weight_decay_loss + logvar_bound_penalty (one sum: members stay independent).
    """
    mean, logvar = apply(params, x)
    per_row = jnp.mean(gaussian_nll(mean, logvar, y), axis=-1)  # [E, B]
    count = jnp.maximum(jnp.sum(mask), 1)
    nll = jnp.sum(jnp.where(mask, per_row, 0.0), axis=-1) / count
    total = jnp.sum(nll) + weight_decay_loss(params, config) + logvar_bound_penalty(params, config)
    return total, nll


def _safe_sqrt(u: jax.Array) -> jax.Array:
    """sqrt(u) for u >= 0 with gradient 0 (not NaN) where u == 0."""
    pos = u > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, u, 1.0)), 0.0)


def multistep_loss(params: ModelParams, normalizer: Normalizer, obs_w: jax.Array, act_w: jax.Array,
                   y_w: jax.Array, cont_w: jax.Array, valid_w: jax.Array, target_std: jax.Array,
                   mean0: Optional[jax.Array] = None) -> jax.Array:
    """SLBO's multi-step loss (Luo et al. 2019; facebookresearch/slbo, slbo/loss/multi_step_loss.py) per
    member: [E]. Each member unrolls its mean prediction over its own windows of H real transitions.

    obs_w [E, B, H, obs_dim] real states s_{i+j} (raw), act_w [E, B, H, act_dim] real actions,
    y_w [E, B, H, 1 + obs_dim] true targets [r, s' - s] of rows i+j, cont_w [E, B, H] (row i+j
    continues into row i+j+1: ``continues``), valid_w [E, B, H] (step j counts; a window is counted
    iff its step 0 is valid), target_std [1 + obs_dim] (per-dim target std, floored).

    s_hat_0 = s_i; y_hat_j = mean(normalize([s_hat_j, a_{i+j}])); e_j = (y_hat_j - y_{i+j}) / std;
    l_j = sqrt(mean_dims e_j^2); s_hat_{j+1} = s_hat_j + ds_hat_j if row i+j continues, else the
    real s_{i+j+1} (SLBO's fallback at an episode's end). Unlike SLBO, whose reward is known, e_j
    includes the reward dim: our model predicts the reward too. The loss of a window is the mean of
    l_j over its valid steps, a member's loss the mean over its valid windows. Gradients flow
    through the unrolled predictions. H is static and small: the unroll is a Python loop.
    ``mean0`` [E, B, D], if given, is step 0's mean prediction, already computed from the same inputs
    (the training loss's one-step pass), so that step is not run twice.
    """
    H = obs_w.shape[2]
    s_hat = obs_w[:, :, 0]  # [E, B, obs_dim]
    step_losses = []
    for j in range(H):
        if j == 0 and mean0 is not None:
            mean = mean0
        else:
            mean, _ = apply(params, normalize(normalizer, model_inputs(s_hat, act_w[:, :, j])))  # [E, B, D]
        e = (mean - y_w[:, :, j]) / target_std
        step_losses.append(_safe_sqrt(jnp.mean(jnp.square(e), axis=-1)))  # l_j = ||e_j||_rms: [E, B]
        if j + 1 < H:
            s_hat = jnp.where(cont_w[:, :, j, None], s_hat + mean[..., 1:], obs_w[:, :, j + 1])
    losses = jnp.stack(step_losses, axis=-1)  # [E, B, H]
    steps = jnp.sum(valid_w, axis=-1)  # [E, B]
    # L = mean_windows (1 / H_valid) sum_j l_j
    window = jnp.sum(jnp.where(valid_w, losses, 0.0), axis=-1) / jnp.maximum(steps, 1)
    counted = valid_w[:, :, 0]
    return jnp.sum(jnp.where(counted, window, 0.0), axis=-1) / jnp.maximum(jnp.sum(counted, axis=-1), 1)


def multistep_training_loss(params: ModelParams, x: jax.Array, y: jax.Array, mask: jax.Array, windows: tuple,
                            normalizer: Normalizer, target_std: jax.Array, config: DynamicsConfig):
    """The training loss of ``loss`` "multistep" or "nll+multistep": x [E, B, in] standardized,
    y [E, B, D], mask [B] as ``model_loss``; windows = (obs_w, act_w, y_w, cont_w, valid_w) of
    ``multistep_loss`` for the same rows. Returns (total, (nll [E], multistep [E])) with
    total = sum_e (nll_e + multistep_e) + weight_decay_loss + logvar_bound_penalty. For "multistep"
    the NLL sees the mean stop-gradiented: the means learn from the multi-step loss alone, the
    log-variance head (and through it the shared features) from the NLL's spread term.
    """
    mean, logvar = apply(params, x)  # step 0 of the windows too: they start at these rows
    nll_mean = jax.lax.stop_gradient(mean) if config.loss == "multistep" else mean
    per_row = jnp.mean(gaussian_nll(nll_mean, logvar, y), axis=-1)  # [E, B]
    nll = jnp.sum(jnp.where(mask, per_row, 0.0), axis=-1) / jnp.maximum(jnp.sum(mask), 1)
    ms = multistep_loss(params, normalizer, *windows, target_std, mean0=mean)
    total = jnp.sum(nll) + jnp.sum(ms) + weight_decay_loss(params, config) + logvar_bound_penalty(params, config)
    return total, (nll, ms)


# ----------------------------------------------------------------------------------------------
# Data plumbing
# ----------------------------------------------------------------------------------------------


def _field(data, name):
    return data[name] if isinstance(data, Mapping) else getattr(data, name)


def model_inputs(obs: jax.Array, act: jax.Array) -> jax.Array:
    """[..., obs_dim], [..., act_dim] -> x = [s, a]: [..., obs_dim + act_dim]."""
    return jnp.concatenate([obs, act], axis=-1)


def model_targets(obs: jax.Array, reward: jax.Array, next_obs: jax.Array) -> jax.Array:
    """Targets y = [r, s' - s]: [..., 1 + obs_dim] (reward first)."""
    return jnp.concatenate([reward[..., None], next_obs - obs], axis=-1)


def continues(data, size) -> jax.Array:
    """Which rows continue into the next one: bool [N], row i iff i + 1 < size, it did not terminate
    and the next row starts where it ended (obs[i+1] == next_obs[i] exactly, which no reset, after a
    terminal or a time-limit cut, passes). The real buffer is one env's steps in order and never
    wraps in a run (``algorithms.replay_capacity`` clips it to the run's steps); were it to wrap, its
    newest row would be ptr - 1, not size - 1, and the chaining test still refuses the seam.
    data: as ``train``'s (obs, next_obs, terminated); size: the fill level (may be traced)."""
    obs, next_obs = _field(data, "obs"), _field(data, "next_obs")
    following = jnp.roll(obs, -1, axis=0)  # obs[i+1]; row N-1 gets row 0, refused by i + 1 < size
    chained = jnp.all(following == next_obs, axis=-1)
    return (jnp.arange(obs.shape[0]) + 1 < size) & chained & (_field(data, "terminated") == 0)


def normalize(normalizer: Normalizer, x: jax.Array) -> jax.Array:
    return (x - normalizer.mean) / normalizer.std


def _member_select(mask: jax.Array, new: ModelParams, old: ModelParams) -> ModelParams:
    """Per member e: new if mask[e] else old. The shared log-variance bounds are taken from ``new``."""
    pick = lambda a, b: jnp.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
    feats = jax.tree.map(pick, new.features, old.features)
    dec = dict(new.decoder)
    for k in _MEMBER_KEYS:
        dec[k] = pick(new.decoder[k], old.decoder[k])
    return ModelParams(features=feats, decoder=dec)


def _gather_members(params: ModelParams, idx: jax.Array) -> ModelParams:
    """Sub-ensemble params[idx] (idx [K]); the shared bounds are unchanged."""
    dec = dict(params.decoder)
    for k in _MEMBER_KEYS:
        dec[k] = params.decoder[k][idx]
    return ModelParams(features=jax.tree.map(lambda a: a[idx], params.features), decoder=dec)


def elite_params(state: ModelState) -> ModelParams:
    """The elites' sub-ensemble, in the order of ``state.elites``."""
    return _gather_members(state.params, state.elites)


_HOLDOUT_BLOCK = 500  # holdout rows evaluated per block


def holdout_mse(params: ModelParams, xh: jax.Array, yh: jax.Array, n_hold) -> jax.Array:
    """Per-member MSE of the mean prediction over the first ``n_hold`` holdout rows and all target
    dims: [E]. The rows go through in blocks, looping over ceil(n_hold / block) of them (a traced
    count), so a small holdout costs little even though the holdout arrays are sized for the largest."""
    H = xh.shape[0]
    B = min(_HOLDOUT_BLOCK, H)
    pad = -H % B
    xh, yh = jnp.pad(xh, ((0, pad), (0, 0))), jnp.pad(yh, ((0, pad), (0, 0)))
    E = params.decoder["w"].shape[0]

    def block(i, total):
        xb = jax.lax.dynamic_slice_in_dim(xh, i * B, B)
        yb = jax.lax.dynamic_slice_in_dim(yh, i * B, B)
        mean, _ = apply(params, xb)
        per_row = jnp.mean(jnp.square(mean - yb), axis=-1)  # [E, B]
        valid = i * B + jnp.arange(B) < n_hold
        return total + jnp.sum(jnp.where(valid, per_row, 0.0), axis=-1)

    total = jax.lax.fori_loop(0, (n_hold + B - 1) // B, block, jnp.zeros((E,), xh.dtype))
    return total / jnp.maximum(n_hold, 1)


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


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
    params, opt_state, _, nll = nets.gradient_step(_optimizer(config), model_loss, params, opt_state, x[rows_b],
                                                   y[rows_b], valid, config)
    return params, opt_state, nll


def _windows_step(params: ModelParams, opt_state, d: "TrainingData", rows_b: jax.Array, valid: jax.Array,
                  config: DynamicsConfig):
    """``_rows_step`` with a multi-step loss (``multistep_training_loss``): the windows start at the
    minibatch's rows. Returns (params, opt_state, nll [E], multistep [E])."""
    params, opt_state, _, (nll, ms) = nets.gradient_step(
        _optimizer(config), multistep_training_loss, params, opt_state, d.x[rows_b], d.y[rows_b], valid,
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
    ``yh [H, D]`` (the first ``n_hold`` rows are used), the refit normalizer and the counts; with a
    multi-step loss also what its windows need."""

    x: jax.Array
    y: jax.Array
    train_rows: jax.Array
    xh: jax.Array
    yh: jax.Array
    normalizer: Normalizer
    n_train: jax.Array
    n_hold: jax.Array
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
    obs, act = _field(data, "obs"), _field(data, "act")
    reward, next_obs = _field(data, "reward"), _field(data, "next_obs")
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
                        normalizer=normalizer, n_train=n_train, n_hold=n_hold, **extra)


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
    train_nll [E] (mean over the last pass), holdout_mse [E], elites [K], elite_holdout_mse
    (mean over elites), multistep_loss (the last pass's mean multi-step loss, averaged over members;
    NaN when ``config.loss`` is "nll") and holdout_mse_history [history_length, E] if configured
    (NaN after the end). With a multi-step loss (``config.loss``) each minibatch step also unrolls
    H-step windows from its rows (``multistep_training_loss``); early stopping stays on the one-step
    holdout MSE.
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
            best_params=_member_select(better, params, c["best_params"]),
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
    pass's steps; multistep_loss averaged over members, NaN for loss "nll"), holdout_mse [E],
    elites [K], elite_holdout_mse: the keys of ``train``'s metrics.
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
    elites = new_state.elites
    metrics = dict(
        passes=c["passes"], grad_steps=c["done"], stopped_early=jnp.asarray(False), n_train=d.n_train,
        n_holdout=d.n_hold, train_nll=c["train_nll"], holdout_mse=mse, elites=elites,
        elite_holdout_mse=jnp.mean(mse[elites]), multistep_loss=jnp.mean(c["train_multistep"]),
    )
    return new_state, metrics


def _finish(c: dict, d: TrainingData, config: DynamicsConfig):
    """Step 5 of ``train``: each member's best weights (a member that never had a finite holdout MSE
    keeps its warm-start weights; the shared log-variance bounds in best_params are the last pass's),
    the elites, the metrics."""
    new_state, mse = trained_state(c["best_params"], c["opt_state"], d, config)
    elites = new_state.elites
    metrics = dict(
        passes=c["passes"], grad_steps=c["passes"] * num_minibatches(d, config),
        stopped_early=c["since"] > config.patience, n_train=d.n_train, n_holdout=d.n_hold,
        train_nll=c["train_nll"], holdout_mse=mse, elites=elites,
        elite_holdout_mse=jnp.mean(mse[elites]), multistep_loss=jnp.mean(c["train_multistep"]),
    )
    if config.history_length > 0:
        metrics["holdout_mse_history"] = c["history"]
    return new_state, metrics


def trained_state(params: ModelParams, opt_state, d: TrainingData, config: DynamicsConfig):
    """The model state a training ends in with these ``params``: the refit normalizer and the
    ``num_elites`` members of lowest holdout MSE as elites. Returns (state, holdout MSE [E])."""
    mse = holdout_mse(params, d.xh, d.yh, d.n_hold)
    elites = jnp.argsort(mse)[:config.num_elites].astype(jnp.int32)
    return ModelState(params=params, opt_state=opt_state, normalizer=d.normalizer, elites=elites), mse


# ----------------------------------------------------------------------------------------------
# Prediction and model rollouts
# ----------------------------------------------------------------------------------------------


def member_flops(config: DynamicsConfig, obs_dim: int, act_dim: int) -> int:
    """Matmul FLOPs of one member's forward pass on one row: [s, a] -> mean and log-variance of
    [r, s' - s] (``nets.mlp_flops``)."""
    return nets.mlp_flops((obs_dim + act_dim, *config.hidden_sizes, 2 * (1 + obs_dim)))


def predict_all(state: ModelState, obs: jax.Array, act: jax.Array) -> tuple[jax.Array, jax.Array]:
    """All members on all samples: obs [B, obs_dim], act [B, act_dim] -> mean, logvar [E, B, 1 + obs_dim]
    in target space [r, s' - s]."""
    return apply(state.params, normalize(state.normalizer, model_inputs(obs, act)))


STEP_BLOCK = 1024  # rows per elite per block in ``step`` (``nets.map_blocks``)


def _split_sample(obs, sample):
    """sample [..., 1 + obs_dim] in target space -> (next_obs = obs + ds, reward = r)."""
    return obs + sample[..., 1:], sample[..., 0]


def step(state: ModelState, obs: jax.Array, act: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One stochastic model step, each sample through one uniformly random elite, computing only it.

    obs [B, obs_dim], act [B, act_dim] -> next_obs [B, obs_dim], reward [B]; next = mean + std * noise.
    The batch is randomly permuted and cut into K = num_elites equal groups, group j runs through
    elite j in one batched matmul [K, B/K, in]. If K divides B every elite gets exactly B/K samples;
    otherwise the batch is padded to the next multiple of K (shares then differ by at most the pad).
    Each sample's elite is uniform over the elites (as with per-sample draws: ``step_all_members``).
    """
    B, K = obs.shape[0], state.elites.shape[0]
    G = -(-B // K)
    P = G * K
    k_perm, k_noise = jax.random.split(key)
    x = normalize(state.normalizer, model_inputs(obs, act))
    x = jnp.pad(x, ((0, P - B), (0, 0)))
    perm = jax.random.permutation(k_perm, P)  # slot s holds sample perm[s]; slot s is in group s // G
    elites = elite_params(state)
    D = elites.decoder["b"].shape[-1] // 2
    noise = jax.random.normal(k_noise, (K, G, D))

    def sample_rows(x, noise):  # [K, rows, in], [K, rows, D] -> next-state samples [K, rows, D]
        mean, logvar = apply(elites, x)
        return mean + jnp.exp(0.5 * logvar) * noise

    # in blocks of STEP_BLOCK rows per elite: the same numbers, activations kept in cache
    sample = nets.map_blocks(sample_rows, (x[perm].reshape(K, G, -1), noise), STEP_BLOCK, axis=1)
    sample = jnp.zeros((P, D), sample.dtype).at[perm].set(sample.reshape(P, -1))[:B]
    return _split_sample(obs, sample)


def step_all_members(state: ModelState, obs: jax.Array, act: jax.Array, key: jax.Array):
    """Reference-code step: all E members on every sample, then one elite drawn per sample (i.i.d.).

    Same signature and distribution as ``step``, about E times the FLOPs; kept for tests and timing.
    """
    B = obs.shape[0]
    k_pick, k_noise = jax.random.split(key)
    mean, logvar = predict_all(state, obs, act)  # [E, B, D]
    sample = mean + jnp.exp(0.5 * logvar) * jax.random.normal(k_noise, mean.shape)
    member = state.elites[jax.random.randint(k_pick, (B,), 0, state.elites.shape[0])]
    return _split_sample(obs, sample[member, jnp.arange(B)])


def predict_mean(state: ModelState, obs: jax.Array, act: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Deterministic prediction: the mean over elites of each elite's mean. obs [..., obs_dim] ->
    (next_obs [..., obs_dim], reward [...])."""
    lead, obs_dim = obs.shape[:-1], obs.shape[-1]
    obs = obs.reshape(-1, obs_dim)
    x = normalize(state.normalizer, model_inputs(obs, act.reshape(obs.shape[0], -1)))
    mean, _ = apply(elite_params(state), x)  # [K, B, D]
    next_obs, reward = _split_sample(obs, jnp.mean(mean, axis=0))
    return next_obs.reshape(lead + (obs_dim,)), reward.reshape(lead)


def compounding_error(state: ModelState, obs_traj: jax.Array, act_traj: jax.Array, h: int) -> jax.Array:
    """AMPO's h-step compounding error: eps_h = (1/h) sum_{i=1..h} ||s_hat_i - s_i||^2.

    obs_traj [h+1, obs_dim] (or [N, h+1, obs_dim]) real states s_0..s_h, act_traj [h, act_dim] (or
    [N, h, act_dim]) the real actions. s_hat_0 = s_0 and s_hat_i = model(s_hat_{i-1}, a_{i-1}) using
    the deterministic prediction ``predict_mean`` (mean over elites of their means; no sampling, so
    the number is not noisy). Returns [] (or [N]).
    """
    if obs_traj.shape[-2] < h + 1 or act_traj.shape[-2] < h:
        raise ValueError(f"need h + 1 = {h + 1} states and h = {h} actions")

    def body(s_hat, i):
        s_hat, _ = predict_mean(state, s_hat, act_traj[..., i, :])
        return s_hat, jnp.sum(jnp.square(s_hat - obs_traj[..., i + 1, :]), axis=-1)

    _, sq = jax.lax.scan(body, obs_traj[..., 0, :], jnp.arange(h))  # [h] or [h, N]
    return jnp.mean(sq, axis=0)
