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

Components follow the optax style: pure functions of pytrees (``init``, ``step``; the training is
``model_training``), with the numbers of docs/design.md ("Dynamics model") in ``DynamicsConfig``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, Optional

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


def optimizer(config: DynamicsConfig) -> optax.GradientTransformation:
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
        opt_state=optimizer(config).init(params),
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


def data_field(data, name):
    return data[name] if isinstance(data, Mapping) else getattr(data, name)


def model_inputs(obs: jax.Array, act: jax.Array) -> jax.Array:
    """[..., obs_dim], [..., act_dim] -> x = [s, a]: [..., obs_dim + act_dim]."""
    return jnp.concatenate([obs, act], axis=-1)


def model_targets(obs: jax.Array, reward: jax.Array, next_obs: jax.Array) -> jax.Array:
    """Targets y = [r, s' - s]: [..., 1 + obs_dim] (reward first)."""
    return jnp.concatenate([reward[..., None], next_obs - obs], axis=-1)


def continues(data, size, rows=None) -> jax.Array:
    """Which rows continue into the next one: bool [N] (or shaped like ``rows``, the rows asked
    about), row i iff i + 1 < size, it did not terminate and the next row starts where it ended
    (obs[i+1] == next_obs[i] exactly, which no reset, after a terminal or a time-limit cut, passes).
    The real buffer is one env's steps in order and never wraps in a run
    (``algorithms.replay_capacity`` clips it to the run's steps); were it to wrap, its newest row
    would be ptr - 1, not size - 1, and the chaining test still refuses the seam.
    data: as ``train``'s (obs, next_obs, terminated); size: the fill level (may be traced); rows: int
    indices in [0, N) (default: every row)."""
    obs, next_obs = data_field(data, "obs"), data_field(data, "next_obs")
    N = obs.shape[0]
    rows = jnp.arange(N) if rows is None else rows
    chained = jnp.all(obs[jnp.minimum(rows + 1, N - 1)] == next_obs[rows], axis=-1)  # row N-1: refused below
    return (rows + 1 < size) & chained & (data_field(data, "terminated")[rows] == 0)


def normalize(normalizer: Normalizer, x: jax.Array) -> jax.Array:
    return (x - normalizer.mean) / normalizer.std


def member_select(mask: jax.Array, new: ModelParams, old: ModelParams) -> ModelParams:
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


def _blocked_mse(params: ModelParams, n, B: int, rows_of: Callable) -> jax.Array:
    """Per-member MSE of the mean prediction over n rows and all target dims, [E]: the rows go
    through in blocks of B (``rows_of(i)`` -> (x [B, in], y [B, D]) of block i), looping over
    ceil(n / B) of them (a traced count), so few rows cost little whatever the arrays' size."""
    E = params.decoder["w"].shape[0]

    def block(i, total):
        xb, yb = rows_of(i)
        mean, _ = apply(params, xb)
        per_row = jnp.mean(jnp.square(mean - yb), axis=-1)  # [E, B]
        valid = i * B + jnp.arange(B) < n
        return total + jnp.sum(jnp.where(valid, per_row, 0.0), axis=-1)

    total = jax.lax.fori_loop(0, (n + B - 1) // B, block, jnp.zeros((E,), params.decoder["w"].dtype))
    return total / jnp.maximum(n, 1)


def holdout_mse(params: ModelParams, xh: jax.Array, yh: jax.Array, n_hold) -> jax.Array:
    """Per-member MSE of the mean prediction over the first ``n_hold`` holdout rows and all target
    dims: [E]. The rows go through in blocks, looping over ceil(n_hold / block) of them (a traced
    count), so a small holdout costs little even though the holdout arrays are sized for the largest."""
    H = xh.shape[0]
    B = min(_HOLDOUT_BLOCK, H)
    pad = -H % B
    xh, yh = jnp.pad(xh, ((0, pad), (0, 0))), jnp.pad(yh, ((0, pad), (0, 0)))
    return _blocked_mse(params, n_hold, B, lambda i: (jax.lax.dynamic_slice_in_dim(xh, i * B, B),
                                                      jax.lax.dynamic_slice_in_dim(yh, i * B, B)))


def rows_mse(params: ModelParams, fetch: Callable, rows: jax.Array, start, n) -> jax.Array:
    """``holdout_mse`` over the rows ``rows[start:start + n]`` (``rows`` an index array, ``start`` and
    ``n`` traced or not; ``fetch(idx)`` -> (x [B, in], y [B, D]) of rows idx [B]): [E], in blocks,
    at a cost that follows n."""
    B = min(_HOLDOUT_BLOCK, rows.shape[0])
    rows = jnp.pad(rows, (0, B))  # a last block that starts near the end stays inside the array

    def rows_of(i):
        return fetch(jax.lax.dynamic_slice_in_dim(rows, start + i * B, B))

    return _blocked_mse(params, n, B, rows_of)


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
