"""AMPO's unsupervised model adaptation (Shen et al. 2020, section 4 and appendix; docs/design.md).

After each model training and rollout, the dynamics model's feature extractor (its hidden layers,
``dynamics.ModelParams.features``) is adapted so that the features of real inputs (s, a) from the
env buffer and of simulated inputs from the model buffer become indistinguishable:

- two copies of the extractor start from the model's: ``real`` maps real inputs, ``sim`` maps
  simulated ones (``algorithms.Variant.extractors``: ``"two"``; ``"shared"``: one copy maps both, AMPO-SW;
  ``"frozen_real"``: the real copy never moves, ADDA);
- ``loss="wgan"``: a per-member WGAN-GP critic ``200 -> 100 ReLU -> 1`` estimates the Wasserstein-1
  distance ``L_WD = mean C(h_real) - mean C(h_sim)`` (``wasserstein_loss``); it maximizes
  ``L_WD - gp_weight * GP`` (``gradient_penalty``) for ``critic_steps`` steps, then the extractors
  take one step minimizing ``L_WD``; G2 such iterations per adaptation;
- ``loss="mmd"``: the extractors minimize ``sqrt(max(sum_members MMD^2, 1e-6))`` with the unbiased
  MMD^2 of a mixture of RBF kernels (``mmd2_unbiased``), G2 steps; with ``adapt.mmd_decay`` (the
  reference code's objective, the default) plus the model's weight decay over the simulated copy's
  layers, the decoder's included (``copy_decay``), and the copy's decoder is written back;
- ``loss="monitor"`` (MBPO): the critic trains the same way on the model's own features, but nothing
  is adapted; it exists to log the W1 estimate for algorithms that do not adapt (the paper's Fig. 4a).

Afterwards the ``sim`` extractor's weights become the model's features, so the next model training
starts from them. The decoder moves only under ``ampo-mmd``'s weight decay; the log-variance bounds
never move.

Every ensemble member has its own critic, its own minibatches and its own objective (the critic's
and the extractors' losses are the mean over members, as in the reference code; each member's
parameters get only its own loss's gradient). The extractor step reuses the last critic step's
minibatches, as the reference code does, and their forward pass (the pullback of ``jax.vjp``; the
extractors do not move between the two). Everything is a pure function of pytrees;
``adapt`` takes the input samplers as functions ``key -> x [E, B, in]`` so that the caller decides
where the data comes from. ``make_adaptation(config, variant)`` binds both once and returns the
phase's functions (``Adaptation``).
"""

from __future__ import annotations

import dataclasses
import functools
import operator
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from ampo_jax import dynamics, nets
from ampo_jax.algorithms import Variant

# ----------------------------------------------------------------------------------------------
# Config, variants, state
# ----------------------------------------------------------------------------------------------

MMD_SIGMAS = (0.001, 0.005, 0.01, 0.05, 0.1, 1.0, 5.0, 10.0)  # the appendix's RBF bandwidths
GP_NORMS = ("sample", "batch")  # adapt.gp_norm: the paper's formula, the reference code's
CRITIC_INITS = ("glorot", "truncated_normal")  # adapt.critic_init: ours, the reference code's


@dataclasses.dataclass(frozen=True)
class AdaptConfig:
    """Every number of the adaptation (docs/design.md). Frozen and hashable: a static arg."""

    # G2, extractor steps per adaptation: one value, or a schedule a,b,x,y (x up to epoch a, linear
    # to y at epoch b, y after; HalfCheetah's 0,30,100,1000).
    steps: tuple[int, ...] = (400,)
    stop_epoch: int = 40  # adaptation runs while epoch <= stop_epoch (never stops for ampo-nostop)
    batch_size: int = 256  # per member, real and simulated each
    critic_steps: int = 5  # WGAN-GP critic steps per extractor step
    gp_weight: float = 10.0
    # the gradient penalty's norm: "batch", the reference code's (over the minibatch axis, per
    # feature and member), or "sample", the paper's formula (over the features, per interpolate); and
    # the critic's initial weights: "truncated_normal", the reference code's, or "glorot" (uniform).
    # The defaults are the reference code's, whose runs gave the paper's numbers (docs/design.md,
    # "The gradient penalty's norm", has the hopper comparison of both).
    gp_norm: str = "batch"
    critic_init: str = "truncated_normal"
    critic_hidden: int = 100
    critic_weight_decay: float = 1e-5  # L2 c * sum(W^2) / 2 on the critic's weights
    learning_rate: float = 1e-4  # Adam, critic and extractors (WGAN-GP)
    mmd_learning_rate: float = 1e-4  # Adam with beta1 = mmd_beta1 (MMD)
    mmd_beta1: float = 0.5
    mmd_sigmas: tuple[float, ...] = MMD_SIGMAS
    mmd_sigma_scale: float = 1.0  # every bandwidth is multiplied by it (a vmappable scalar)
    mmd_floor: float = 1e-6  # the MMD objective is sqrt(max(sum MMD^2, floor))
    # ampo-mmd: add the model's weight decay over the simulated copy's layers, decoder included, and
    # write the copy's decoder back (the reference code's objective; docs/design.md, "The MMD
    # variant's weight decay"). false: the MMD term alone, the decoder untouched (the paper's formula).
    mmd_decay: bool = True
    # mbpo: train a critic alongside (never adapting) to log the W1 estimate. A diagnostic that doubles
    # an MBPO epoch while it runs, so off unless a sweep needs MBPO's W1 (experiments/main.toml).
    monitor: bool = False

    def __post_init__(self):
        s = self.steps
        if len(s) not in (1, 4) or min(s) < 0 or (len(s) == 4 and s[1] <= s[0]):
            raise ValueError(f"adapt.steps must be one count >= 0 or a schedule a,b,x,y with a < b and "
                             f"counts x, y >= 0, got {','.join(map(str, s))}")
        if self.batch_size < 2:
            raise ValueError(f"adapt.batch_size must be >= 2 (the unbiased MMD needs 2 samples), got {self.batch_size}")
        if self.critic_steps < 1 or self.critic_hidden < 1:
            raise ValueError("adapt.critic_steps and adapt.critic_hidden must be positive integers")
        if not (self.learning_rate > 0 and self.mmd_learning_rate > 0):
            raise ValueError("adapt.learning_rate and adapt.mmd_learning_rate must be > 0")
        if self.gp_norm not in GP_NORMS:
            raise ValueError(f"adapt.gp_norm must be one of {', '.join(GP_NORMS)}, got {self.gp_norm!r}")
        if self.critic_init not in CRITIC_INITS:
            raise ValueError(f"adapt.critic_init must be one of {', '.join(CRITIC_INITS)}, got {self.critic_init!r}")
        if self.gp_weight < 0 or self.critic_weight_decay < 0:
            raise ValueError("adapt.gp_weight and adapt.critic_weight_decay must be >= 0")
        if not self.mmd_sigmas or min(self.mmd_sigmas) <= 0:
            raise ValueError(f"adapt.mmd_sigmas must be positive bandwidths, got {self.mmd_sigmas}")
        if not self.mmd_sigma_scale > 0:
            raise ValueError(f"adapt.mmd_sigma_scale must be > 0, got {self.mmd_sigma_scale}")

    @property
    def bandwidths(self) -> tuple:
        """The MMD's RBF bandwidths: ``mmd_sigmas`` times ``mmd_sigma_scale``."""
        return tuple(s * self.mmd_sigma_scale for s in self.mmd_sigmas)

    @property
    def schedule(self) -> tuple[int, int, int, int]:
        """G2 as a schedule a,b,x,y (a constant count c is 0,1,c,c)."""
        return (0, 1, self.steps[0], self.steps[0]) if len(self.steps) == 1 else tuple(self.steps)


class AdaptState(struct.PyTreeNode):
    """Persists across adaptations: the per-member critic and the Adam states of the critic and of
    the two extractor copies (the copies are re-taken from the model each time; their optimizer
    state carries on, like the reference code's optimizer variables)."""

    critic: tuple  # two layers: {"w": [E, F, H], "b": [E, H]}, {"w": [E, H, 1], "b": [E, 1]}
    critic_opt: Any
    real_opt: Any
    sim_opt: Any
    decoder_opt: Any = None  # Adam state of the decoder's weights (ampo-mmd with adapt.mmd_decay only)


def _critic_optimizer(config: AdaptConfig):
    return optax.adam(config.learning_rate)


def _extractor_optimizer(config: AdaptConfig, variant: Variant):
    if variant.loss == "mmd":
        return optax.adam(config.mmd_learning_rate, b1=config.mmd_beta1)
    return optax.adam(config.learning_rate)


def critic_init(key: jax.Array, num_members: int, feature_dim: int, hidden: int, init: str = "glorot") -> tuple:
    """Per-member critics ``feature_dim -> hidden ReLU -> 1``, biases 0, weights Glorot-uniform
    (``init="glorot"``) or from the reference code's truncated normal (``"truncated_normal"``: std
    ``1 / (2 sqrt(fan_in))`` before truncation at two std)."""
    draw = nets.glorot_uniform if init == "glorot" else nets.truncated_normal
    return nets.mlp_init(key, (feature_dim, hidden, 1), draw, lead=(num_members,))


def decays_decoder(config: AdaptConfig, variant: Variant) -> bool:
    """The extractor objective carries the reference code's weight decay, which moves the decoder."""
    return variant.loss == "mmd" and config.mmd_decay


def init(key: jax.Array, model_params: dynamics.ModelParams, config: AdaptConfig, variant: Variant) -> AdaptState:
    num_members, feature_dim = model_params.features[-1]["w"].shape[0], model_params.features[-1]["w"].shape[-1]
    critic = critic_init(key, num_members, feature_dim, config.critic_hidden, config.critic_init)
    ext = _extractor_optimizer(config, variant)
    decoder_opt = ext.init(model_params.decoder["w"]) if decays_decoder(config, variant) else None
    return AdaptState(critic=critic, critic_opt=_critic_optimizer(config).init(critic),
                      real_opt=ext.init(model_params.features), sim_opt=ext.init(model_params.features),
                      decoder_opt=decoder_opt)


# ----------------------------------------------------------------------------------------------
# The paper's equations
# ----------------------------------------------------------------------------------------------


def critic_apply(critic: tuple, h: jax.Array) -> jax.Array:
    """C_e(h): h [E, B, F] -> [E, B]."""
    return nets.mlp_apply(critic, h, jax.nn.relu)[..., 0]


def wasserstein_loss(c_real: jax.Array, c_sim: jax.Array) -> jax.Array:
    """L_WD per member: c_real [E, B], c_sim [E, B'] -> [E]."""
    # L_WD = mean_i C(h_real_i) - mean_j C(h_sim_j)
    return jnp.mean(c_real, axis=-1) - jnp.mean(c_sim, axis=-1)


def gradient_penalty(critic_fn: Callable[[jax.Array], jax.Array], h_real: jax.Array, h_sim: jax.Array,
                     key: jax.Array, norm: str = "sample") -> jax.Array:
    """WGAN-GP's penalty per member (Gulrajani et al. 2017): h_real, h_sim [E, B, F] -> [E].

    ``critic_fn`` maps [E, B, F] -> [E, B], each output depending only on its own row, so the
    gradient of the sum is every interpolate's own gradient g_i = grad_h C(h_hat_i) [F].
    ``norm="sample"`` (the paper): GP = mean_i (||g_i||_2 - 1)^2, the norm of each interpolate's
    gradient over its F features. ``norm="batch"`` (the reference code, whose norm runs over axis 1 of
    the [E, B, F] gradient): GP = mean_f (sqrt(sum_i g_if^2) - 1)^2, for each feature f the norm over
    the B interpolates.
    """
    u = jax.random.uniform(key, h_real.shape[:-1] + (1,))
    h_hat = h_sim + u * (h_real - h_sim)  # random points on the lines between the pairs
    grads = jax.grad(lambda h: jnp.sum(critic_fn(h)))(h_hat)
    norms = jnp.sqrt(jnp.sum(jnp.square(grads), axis=-1 if norm == "sample" else -2) + 1e-12)
    return jnp.mean(jnp.square(norms - 1.0), axis=-1)


def rbf_kernel_sum(x: jax.Array, y: jax.Array, sigmas) -> jax.Array:
    """k(x_i, y_j) = sum_s exp(-|x_i - y_j|^2 / (2 s^2)): x [n, d], y [m, d] -> [n, m]."""
    sq = (jnp.sum(jnp.square(x), -1)[:, None] + jnp.sum(jnp.square(y), -1)[None, :] - 2.0 * x @ y.T)
    sq = jnp.maximum(sq, 0.0)
    return sum(jnp.exp(-sq / (2.0 * s * s)) for s in sigmas)


def mmd2_unbiased(x: jax.Array, y: jax.Array, sigmas=MMD_SIGMAS) -> jax.Array:
    """The unbiased MMD^2 estimate (Gretton et al. 2012, eq. 3): x [n, d], y [m, d] -> [].

    MMD^2_u = sum_{i != j} k(x_i, x_j) / (n (n - 1)) + sum_{i != j} k(y_i, y_j) / (m (m - 1))
              - 2 sum_{i, j} k(x_i, y_j) / (n m)
    """
    n, m = x.shape[0], y.shape[0]
    kxx, kyy, kxy = rbf_kernel_sum(x, x, sigmas), rbf_kernel_sum(y, y, sigmas), rbf_kernel_sum(x, y, sigmas)
    off = lambda k: jnp.sum(k) - jnp.sum(jnp.diagonal(k))
    return off(kxx) / (n * (n - 1)) + off(kyy) / (m * (m - 1)) - 2.0 * jnp.mean(kxy)


def critic_weight_decay(critic: tuple, config: AdaptConfig) -> jax.Array:
    """L2 on the critic's weights: c * sum_l sum(W_l^2) / 2."""
    squares = functools.reduce(operator.add, [jnp.sum(jnp.square(layer["w"])) for layer in critic])
    return config.critic_weight_decay * 0.5 * squares


def critic_loss(critic: tuple, h_real: jax.Array, h_sim: jax.Array, key: jax.Array, config: AdaptConfig):
    """What the critic minimizes: mean_e -(L_WD_e - gp_weight * GP_e) + L2 (the mean over members, as
    the reference code). Returns (total, (l_wd [E], gp [E]))."""
    l_wd = wasserstein_loss(critic_apply(critic, h_real), critic_apply(critic, h_sim))
    gp = gradient_penalty(lambda h: critic_apply(critic, h), h_real, h_sim, key, config.gp_norm)
    return jnp.mean(config.gp_weight * gp - l_wd) + critic_weight_decay(critic, config), (l_wd, gp)


def critic_step(state: AdaptState, h_real: jax.Array, h_sim: jax.Array, key: jax.Array, config: AdaptConfig):
    """One Adam step of the critic on fixed features h [E, B, F]. Returns (state, (loss [E], l_wd [E])):
    the critic's loss and its W1 estimate on this minibatch, both at the parameters before the step."""
    critic, opt_state, _, (l_wd, gp) = nets.gradient_step(_critic_optimizer(config), critic_loss, state.critic,
                                                          state.critic_opt, h_real, h_sim, key, config)
    state = state.replace(critic=critic, critic_opt=opt_state)
    return state, (config.gp_weight * gp - l_wd, l_wd)


def mmd_members(h_real: jax.Array, h_sim: jax.Array, sigmas) -> jax.Array:
    """Per-member unbiased MMD^2: h [E, B, F] -> [E]."""
    return jax.vmap(lambda a, b: mmd2_unbiased(a, b, sigmas))(h_real, h_sim)


def mmd_objective(h_real: jax.Array, h_sim: jax.Array, config: AdaptConfig) -> jax.Array:
    """The MMD variant's distance term: sqrt(max(sum_e MMD^2_e, floor))."""
    return jnp.sqrt(jnp.maximum(jnp.sum(mmd_members(h_real, h_sim, config.bandwidths)), config.mmd_floor))


def copy_decay(features: tuple, decoder_w: jax.Array, decays: tuple[float, ...]) -> jax.Array:
    """The reference code's decay term of the MMD objective: the model's L2 weight decay
    ``sum_l c_l sum(W_l^2) / 2`` over the copied layers, decoder included, summed over members
    (``dynamics.layer_decay``, the model's ``weight_decay_loss``, on the copy)."""
    if len(decays) != len(features) + 1:
        raise ValueError(f"adapt.mmd_decay needs one decay coefficient per model layer ({len(features) + 1}), "
                         f"got {len(decays)}")
    return dynamics.layer_decay(features, decoder_w, decays)


# ----------------------------------------------------------------------------------------------
# One adaptation
# ----------------------------------------------------------------------------------------------

class IterationCarry(NamedTuple):
    """What one adaptation iteration hands the next: the critic and optimizer states, the two
    extractors (``real`` maps real inputs, ``sim`` simulated ones; feature-layer tuples), the
    simulated copy's decoder weights, and the last critic loss, extractor loss and W1 estimate (means
    over members; NaN before the first)."""

    state: AdaptState
    real: tuple
    sim: tuple
    decoder_w: jax.Array
    critic_loss: jax.Array
    extractor_loss: jax.Array
    w1: jax.Array


def make_iteration(model_params: dynamics.ModelParams, sample_real: Callable, sample_sim: Callable,
                   key: jax.Array, config: AdaptConfig, variant: Variant, decays: tuple[float, ...] = ()) -> Callable:
    """One adaptation iteration as ``iteration(i, carry) -> carry`` (``adapt``'s loop body, also timed
    alone by ``ampo bench``): ``critic_steps`` critic updates (WGAN variants), then one extractor step.
    The carry is an ``IterationCarry``; iteration i draws from ``fold_in(key, i)``. ``decays``: the
    model's per-layer weight decays (``DynamicsConfig.weight_decays``), for ``copy_decay``."""
    wgan = variant.loss in ("wgan", "monitor")
    decay = decays_decoder(config, variant)
    ext_opt = _extractor_optimizer(config, variant)
    feats = dynamics.features
    sg = jax.lax.stop_gradient

    def critic_steps(state, real, sim, key):
        """``critic_steps`` critic updates, each on its own fresh minibatches. The extractors do not
        move during them, so all but the last minibatch go through one stacked pass per domain (one
        larger matmul per layer runs faster than several small ones) and the last one through
        ``jax.vjp``: the extractor step that follows on it runs only the pullback (``extractor_step``).
        Returns (state, last critic loss, last W1 estimate, (h, pullback) of each domain's last
        minibatch)."""
        n = config.critic_steps
        k_r, k_s, k_gp = jax.random.split(key, 3)

        def stacked_features(params, sampler, k):
            x = jax.vmap(sampler)(jax.random.split(k, n))  # [n, E, B, in]
            E, B = x.shape[1], x.shape[2]
            h_last, pullback = jax.vjp(lambda p: feats(p, x[-1]), params)  # [E, B, F]
            h = h_last[None]
            if n > 1:
                h_rest = feats(params, jnp.swapaxes(x[:-1], 0, 1).reshape(E, (n - 1) * B, -1))  # [E, (n-1) B, F]
                h = jnp.concatenate([jnp.swapaxes(h_rest.reshape(E, n - 1, B, -1), 0, 1), h], axis=0)
            return sg(h), (h_last, pullback)  # [n, E, B, F]

        def body(state, inputs):
            h_r, h_s, k = inputs
            state, (loss, l_wd) = critic_step(state, h_r, h_s, k, config)
            return state, (jnp.mean(loss), jnp.mean(l_wd))

        (h_r, last_r), (h_s, last_s) = stacked_features(real, sample_real, k_r), stacked_features(sim, sample_sim, k_s)
        state, (losses, w1) = jax.lax.scan(body, state, (h_r, h_s, jax.random.split(k_gp, n)))
        return state, losses[-1], w1[-1], last_r, last_s

    def extractor_step(critic, last_r, last_s):
        """The WGAN variants' extractor gradients: mean_e L_WD_e against the critic as it now is, on
        the last critic step's minibatches, from their features and pullbacks (``critic_steps``).
        ``shared``: one extractor maps both domains (``real`` equals ``sim``), so it gets both
        domains' gradients; ``frozen_real``: the real copy's gradient is not used."""
        (h_r, pull_r), (h_s, pull_s) = last_r, last_s
        loss = lambda h_r, h_s: jnp.mean(wasserstein_loss(critic_apply(critic, h_r), critic_apply(critic, h_s)))
        e_loss, (g_hr, g_hs) = jax.value_and_grad(loss, argnums=(0, 1))(h_r, h_s)
        (g_real,), (g_sim,) = pull_r(g_hr), pull_s(g_hs)
        if variant.extractors == "shared":
            g_real, g_sim = None, jax.tree.map(jnp.add, g_real, g_sim)
        return e_loss, g_real, g_sim

    def mmd_loss(params, x_r, x_s):
        real, sim, decoder_w = params
        if variant.extractors == "shared":
            real = sim
        elif variant.extractors == "frozen_real":
            real = sg(real)
        return (mmd_objective(feats(real, x_r), feats(sim, x_s), config)
                + (copy_decay(sim, decoder_w, decays) if decay else 0.0))

    def iteration(i, c: IterationCarry) -> IterationCarry:
        state, real, sim, decoder_w = c.state, c.real, c.sim, c.decoder_w
        k_critic, k_r, k_s = jax.random.split(jax.random.fold_in(key, i), 3)
        c_loss = w1 = jnp.full((), jnp.nan)
        if wgan:
            state, c_loss, w1, last_r, last_s = critic_steps(state, real, sim, k_critic)
            if variant.loss == "monitor":
                return IterationCarry(state, real, sim, decoder_w, c_loss, jnp.full((), jnp.nan), w1)
            e_loss, g_real, g_sim = extractor_step(sg(state.critic), last_r, last_s)
        else:
            e_loss, (g_real, g_sim, g_dec) = jax.value_and_grad(mmd_loss)(
                (real, sim, decoder_w), sample_real(k_r), sample_sim(k_s))
        if decay:  # one Adam over every copied layer, as the reference code's optimizer
            decoder_w, decoder_opt = nets.apply_gradients(ext_opt, g_dec, state.decoder_opt, decoder_w)
            state = state.replace(decoder_opt=decoder_opt)
        sim, sim_opt = nets.apply_gradients(ext_opt, g_sim, state.sim_opt, sim)
        if variant.extractors == "two":
            real, real_opt = nets.apply_gradients(ext_opt, g_real, state.real_opt, real)
            state = state.replace(real_opt=real_opt)
        elif variant.extractors == "shared":
            real = sim
        state = state.replace(sim_opt=sim_opt)
        return IterationCarry(state, real, sim, decoder_w, c_loss, e_loss, w1)

    return iteration


def adapt(state: AdaptState, model_params: dynamics.ModelParams, sample_real: Callable, sample_sim: Callable,
          steps, key: jax.Array, config: AdaptConfig, variant: Variant, decays: tuple[float, ...] = ()):
    """G2 = ``steps`` (may be traced) adaptation iterations; returns (state, (real, sim), decoder, metrics).

    sample_real / sample_sim: ``key -> x [E, B, in]``, standardized model inputs, a fresh minibatch
    per member per call. ``real`` and ``sim`` are the two extractors after adaptation (both start as
    ``model_params.features``); ``sim`` becomes the model's new features, ``decoder`` its new decoder
    (``model_params.decoder`` with the copy's weights: they move only where ``decays_decoder``, which
    needs the model's per-layer weight decays ``decays``). ``frozen_real`` leaves ``real`` as it
    started, ``shared`` returns the one extractor twice, ``monitor`` changes neither.
    metrics (``rundir.ADAPT_METRICS``), means over members, NaN where the variant has none:
    ``wasserstein``, the critic's W1 estimate L_WD at its last step (on that step's minibatch, with
    the critic just trained: WGAN-GP's usual estimate; evaluated after the extractor's last step
    instead it reads low or negative, since that step minimizes exactly this number); ``mmd``,
    MMD^2 between the real and simulated features of one fresh batch after the last iteration;
    ``adapt_steps``, the extractor steps taken; the last critic loss and extractor loss.
    """
    key, k_eval = jax.random.split(key)
    iteration = make_iteration(model_params, sample_real, sample_sim, key, config, variant, decays)
    c = jax.lax.fori_loop(0, steps, iteration, iteration_start(state, model_params))
    state, real, sim = c.state, c.real, c.sim
    decoder = dict(model_params.decoder, w=c.decoder_w)
    metrics = dict(wasserstein=c.w1, mmd=feature_mmd(real, sim, sample_real, sample_sim, k_eval, config),
                   adapt_steps=jnp.asarray(0 if variant.loss == "monitor" else steps, jnp.float32),
                   critic_loss=c.critic_loss, extractor_loss=c.extractor_loss)
    return state, (real, sim), decoder, metrics


def iteration_start(state: AdaptState, model_params: dynamics.ModelParams) -> IterationCarry:
    """The carry ``adapt``'s loop starts from: both extractors at the model's features, the copy's
    decoder at the model's, no losses yet."""
    nan = jnp.full((), jnp.nan)
    return IterationCarry(state, model_params.features, model_params.features, model_params.decoder["w"],
                          nan, nan, nan)


def feature_mmd(real: tuple, sim: tuple, sample_real: Callable, sample_sim: Callable, key: jax.Array,
                config: AdaptConfig) -> jax.Array:
    """``adapt``'s closing measure: MMD^2 between the real and simulated extractors' features of one
    fresh batch per domain, the mean over members."""
    k_r, k_s = jax.random.split(key)
    h_r, h_s = dynamics.features(real, sample_real(k_r)), dynamics.features(sim, sample_sim(k_s))
    return jnp.mean(mmd_members(h_r, h_s, config.bandwidths))


class Adaptation(NamedTuple):
    """One variant's adaptation phase with its config bound (``make_adaptation``).

    init(key, model_params) -> AdaptState;
    adapt(state, model_params, sample_real, sample_sim, steps, key) -> (state, (real, sim), decoder, metrics);
    iteration(model_params, sample_real, sample_sim, key) -> ``iteration(i, IterationCarry)``, the loop
    body (``make_iteration``)."""

    variant: Variant
    init: Callable
    adapt: Callable
    iteration: Callable


def make_adaptation(config: AdaptConfig, variant: Variant, decays: tuple[float, ...] = ()) -> Adaptation:
    """``decays``: the model's per-layer weight decays (``DynamicsConfig.weight_decays``)."""
    return Adaptation(
        variant=variant,
        init=lambda key, model_params: init(key, model_params, config, variant),
        adapt=lambda state, model_params, sample_real, sample_sim, steps, key: adapt(
            state, model_params, sample_real, sample_sim, steps, key, config, variant, decays),
        iteration=lambda model_params, sample_real, sample_sim, key: make_iteration(
            model_params, sample_real, sample_sim, key, config, variant, decays),
    )
