"""TRPO with SLBO's Gaussian policy and value function (Schulman et al. 2015, "Trust Region Policy
Optimization"; GAE: Schulman et al. 2016; as SLBO, Luo et al. ICLR 2019, uses it on model rollouts:
facebookresearch/slbo, slbo/algos/TRPO.py).

One ``update`` on a batch of B parallel rollouts of T steps:
  1. GAE(gamma, lambda) advantages A from the current value function; returns R = A + V(s);
  2. the policy's surrogate  L(theta) = mean(ratio * A_std) + c * H_lim(pi_theta),  A_std = A
     standardized over the batch, ratio = pi_theta(a|s) / pi_old(a|s), H_lim SLBO's "limited entropy";
  3. natural gradient x ~ (F + damping I)^{-1} g by conjugate gradient, g = grad L, F v the Hessian-vector
     product of the mean KL(old || new) at the current parameters;
  4. full step sqrt(2 max_kl / x^T (F + damping I) x) x, then a backtracking line search: halve up to
     ``line_search_steps`` times, accept the first step with a finite L, mean KL <= kl_accept * max_kl
     and L(new) >= L(old); if none passes, the old parameters stay;
  5. the value function: ``value_epochs`` epochs of shuffled minibatches of ``value_batch`` rows (the
     remainder of each epoch's shuffle is dropped, as SLBO's Dataset.iterator), Adam, MSE to R.

Choices taken (where SLBO's code is quirky or silent):
  - at a timeout (the episode was cut, or the batch ends) GAE bootstraps with V(s'), the value of the
    true next state ``next_obs``; SLBO's Runner.compute_advantage uses the next row's V(s), which after
    a cut is the reset state. After either flag the GAE recursion restarts;
  - the entropy term is SLBO's LimitedEntNormal formula exactly (see ``limited_entropy``): it is not
    -int_{-2}^{2} p log p, but it is what SLBO optimized;
  - conjugate gradient checks the tolerance before the first iteration too, so a zero gradient takes
    zero iterations and gives x = 0; the update then keeps the old parameters (accepted = 0), as
    SLBO's "Zero gradient, not updating" (SLBO also skips the value fit then; we always fit it);
  - observations arrive normalized (SLBO normalizes inside the policy and the value function).

Everything is pure and jittable with the config static (``jax.jit(update, static_argnames="cfg")``)
and vmappable over seeds; ``entropy_coef`` is a traced argument so a schedule does not recompile.
Parameters are plain pytrees as in ``ampo_jax.nets``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from ampo_jax import nets

# ----------------------------------------------------------------------------------------------
# Config, data, state
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TRPOConfig:
    """Every number of SLBO's TRPO (slbo/utils/flags.py, configs/algos/slbo.yml). Frozen, hashable:
    a static jit argument."""

    policy_hidden: tuple[int, ...] = (32, 32)  # tanh after each
    value_hidden: tuple[int, ...] = (64, 64)  # tanh after each
    policy_init_std: float = 1.0  # log_std starts at log(policy_init_std) = 0
    policy_out_scale: float = 0.01  # normc scale of the mean's output layer (hidden layers: 1)
    max_kl: float = 0.01  # delta: mean over states of KL(old || new)
    cg_iters: int = 10
    cg_damping: float = 0.1  # F + cg_damping * I
    cg_tol: float = 1e-10  # stop once r^T r < cg_tol
    line_search_steps: int = 10
    line_search_shrink: float = 0.5  # step <- step * shrink after a rejection
    kl_accept: float = 1.5  # accept a step only if its mean KL <= kl_accept * max_kl
    entropy_coef: float = 0.005  # the caller's default; ``update`` takes the coefficient as an argument
    entropy_limit: float = 2.0  # H_lim integrates the Gaussian over [-limit, limit]
    adv_std_min: float = 1e-8  # advantages / max(std, adv_std_min)
    value_lr: float = 1e-3  # Adam
    value_epochs: int = 5
    value_batch: int = 64
    gamma: float = 0.99
    lam: float = 0.95

    def __post_init__(self):
        for name in ("policy_hidden", "value_hidden"):
            sizes = getattr(self, name)
            if not (isinstance(sizes, tuple) and sizes and all(isinstance(n, int) and n > 0 for n in sizes)):
                raise ValueError(f"{name} must be a non-empty tuple of positive ints, got {sizes!r}")
        for name in ("policy_init_std", "policy_out_scale", "max_kl", "entropy_limit", "adv_std_min", "value_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("cg_iters", "line_search_steps", "value_epochs", "value_batch"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"{name} must be an int >= 1, got {getattr(self, name)!r}")
        for name in ("cg_damping", "cg_tol", "entropy_coef"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 < self.line_search_shrink < 1:
            raise ValueError(f"line_search_shrink must be in (0, 1), got {self.line_search_shrink!r}")
        if not self.kl_accept >= 1:
            raise ValueError(f"kl_accept must be >= 1, got {self.kl_accept!r}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma!r}")
        if not 0 <= self.lam <= 1:
            raise ValueError(f"lam must be in [0, 1], got {self.lam!r}")


class Rollout(NamedTuple):
    """B parallel (virtual) envs, T steps each, time-major. ``terminated``: the MDP ended at s'
    (no bootstrap); ``timeout``: the episode was cut after this step or the batch ends (bootstrap
    with V(next_obs)). Both float32 in {0, 1} (or bool)."""

    obs: jax.Array  # [T, B, obs_dim], normalized
    act: jax.Array  # [T, B, act_dim], the policy's unclipped sample
    reward: jax.Array  # [T, B]
    next_obs: jax.Array  # [T, B, obs_dim], the true s' (before any reset)
    terminated: jax.Array  # [T, B]
    timeout: jax.Array  # [T, B]


class TRPOState(struct.PyTreeNode):
    """policy: {"mean": tuple of {"w": [in, out], "b": [out]} per layer, "log_std": [act_dim]};
    value: tuple of layers (the last outputs 1); value_opt_state: Adam's; step: int32 [] updates done."""

    policy: Any
    value: Any
    value_opt_state: Any
    step: jax.Array


def normc(scale: float) -> nets.Initializer:
    """baselines' normc_initializer: standard normal weights, each output column [in] rescaled to
    L2 norm ``scale``."""

    def init(key: jax.Array, shape: tuple) -> jax.Array:
        w = jax.random.normal(key, shape, jnp.float32)
        return w * (scale / jnp.sqrt(jnp.sum(jnp.square(w), axis=-2, keepdims=True)))

    return init


def init(key: jax.Array, obs_dim: int, act_dim: int, cfg: TRPOConfig) -> TRPOState:
    """Fresh state, as SLBO's GaussianMLPPolicy and MLPVFunction: weights normc(1) but the policy's
    output layer normc(policy_out_scale), biases 0, log_std = log(policy_init_std)."""
    k_hidden, k_out, k_value = jax.random.split(key, 3)
    hidden = nets.mlp_init(k_hidden, (obs_dim,) + cfg.policy_hidden, normc(1.0))
    out = nets.mlp_init(k_out, (cfg.policy_hidden[-1], act_dim), normc(cfg.policy_out_scale))
    policy = {"mean": hidden + out,
              "log_std": jnp.full((act_dim,), math.log(cfg.policy_init_std), jnp.float32)}
    value = nets.mlp_init(k_value, (obs_dim,) + cfg.value_hidden + (1,), normc(1.0))
    return TRPOState(policy=policy, value=value, value_opt_state=optax.adam(cfg.value_lr).init(value),
                     step=jnp.zeros((), jnp.int32))


# ----------------------------------------------------------------------------------------------
# Policy and value function
# ----------------------------------------------------------------------------------------------


def mean_action(policy_params, obs: jax.Array) -> jax.Array:
    """The Gaussian's mean (the deterministic action, for evaluation): obs [..., obs_dim] ->
    [..., act_dim], unbounded (the caller clips for the env)."""
    return nets.mlp_apply(policy_params["mean"], obs, jnp.tanh)


def act(policy_params, obs: jax.Array, key: jax.Array) -> jax.Array:
    """A sample mean + std * eps, eps ~ N(0, I): obs [..., obs_dim] -> [..., act_dim], unbounded."""
    mean = mean_action(policy_params, obs)
    return mean + jnp.exp(policy_params["log_std"]) * jax.random.normal(key, mean.shape, mean.dtype)


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, act: jax.Array) -> jax.Array:
    """log N(act; mean, diag(exp(log_std)^2)), summed over the last axis: [...]."""
    z = (act - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * math.log(2.0 * math.pi), axis=-1)


def log_prob(policy_params, obs: jax.Array, act: jax.Array) -> jax.Array:
    """log pi(act | obs): obs [..., obs_dim], act [..., act_dim] -> [...]."""
    return gaussian_log_prob(mean_action(policy_params, obs), policy_params["log_std"], act)


def gaussian_kl(mean_p, log_std_p, mean_q, log_std_q) -> jax.Array:
    """KL(p || q) of diagonal Gaussians, summed over the last axis: [...]."""
    # KL = log(s_q / s_p) + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2, per dimension
    return jnp.sum(log_std_q - log_std_p
                   + (jnp.exp(2.0 * log_std_p) + jnp.square(mean_p - mean_q)) * (0.5 * jnp.exp(-2.0 * log_std_q))
                   - 0.5, axis=-1)


def kl(old_params, new_params, obs: jax.Array) -> jax.Array:
    """KL(pi_old(.|s) || pi_new(.|s)) per state: obs [..., obs_dim] -> [...]."""
    return gaussian_kl(mean_action(old_params, obs), old_params["log_std"],
                       mean_action(new_params, obs), new_params["log_std"])


def mean_kl(old_params, new_params, obs: jax.Array) -> jax.Array:
    """The trust region's measure: mean over states of ``kl``: []."""
    return jnp.mean(kl(old_params, new_params, obs))


def limited_entropy(mean: jax.Array, log_std: jax.Array, limit: float) -> jax.Array:
    """SLBO's "limited entropy" (slbo/utils/truncated_normal.py, LimitedEntNormal._entropy), per
    dimension, broadcasting mean and log_std: [...].

    It equals int_{-limit}^{limit} p(x) [log s + log(2 pi)/2 + (sqrt(pi)/2)(1 - z^2)] dx (z = (x - m)/s),
    not -int p log p: for s << limit it is the Gaussian entropy minus 1/2, and it goes to 0 as s grows
    (largest, about 1.53, near s = 1.9 for m = 0 and limit = 2), so a huge std earns nothing.
    """
    std = jnp.exp(log_std)
    lo = (-limit - mean) / (std * math.sqrt(2.0))
    hi = (limit - mean) / (std * math.sqrt(2.0))
    # H = (log s + log(2pi)/2)(erf(hi) - erf(lo))/2 + (hi e^(-hi^2) - lo e^(-lo^2))/2, lo/hi = (-/+limit - m)/(s sqrt2)
    return (0.5 * (log_std + 0.5 * math.log(2.0 * math.pi)) * (jax.scipy.special.erf(hi) - jax.scipy.special.erf(lo))
            + 0.5 * (hi * jnp.exp(-hi * hi) - lo * jnp.exp(-lo * lo)))


def policy_entropy(policy_params, obs: jax.Array, limit: float) -> jax.Array:
    """The entropy term: limited entropy summed over action dims, mean over states: []."""
    return jnp.mean(jnp.sum(limited_entropy(mean_action(policy_params, obs), policy_params["log_std"], limit),
                            axis=-1))


def value_apply(value_params, obs: jax.Array) -> jax.Array:
    """V(s): obs [..., obs_dim] -> [...]."""
    return nets.mlp_apply(value_params, obs, jnp.tanh)[..., 0]


def value_loss(value_params, obs: jax.Array, target: jax.Array) -> jax.Array:
    """mean (V(s) - target)^2 (lunzi's MSELoss, no 1/2): obs [N, obs_dim], target [N] -> []."""
    return jnp.mean(jnp.square(value_apply(value_params, obs) - target))


# ----------------------------------------------------------------------------------------------
# GAE
# ----------------------------------------------------------------------------------------------


def gae(rewards, values, next_values, terminated, timeout, gamma: float, lam: float):
    """Generalized advantage estimation on a [T, B] batch: (advantages [T, B], returns [T, B]).

    rewards, values = V(s_t), next_values = V(s'_t) (s'_t the true next state), terminated, timeout:
    all [T, B]. returns = advantages + values (the value function's target). The recursion starts
    from A_T = 0 and every non-terminal step bootstraps with next_values, so the last row gives the
    same result whether or not it is flagged as a timeout.
    """
    f = values.dtype
    term = terminated.astype(f)
    cont = 1.0 - jnp.maximum(term, timeout.astype(f))  # 0 where the recursion restarts

    def step(next_adv, x):
        r, v, nv, te, c = x
        # delta_t = r_t + gamma (1 - terminated_t) V(s'_t) - V(s_t)
        # A_t = delta_t + gamma lambda (1 - (terminated_t or timeout_t)) A_{t+1}
        adv = r + gamma * (1.0 - te) * nv - v + gamma * lam * c * next_adv
        return adv, adv

    _, adv = jax.lax.scan(step, jnp.zeros_like(values[0]), (rewards.astype(f), values, next_values, term, cont),
                          reverse=True)
    return adv, adv + values


def standardize(x: jax.Array, std_min: float) -> jax.Array:
    """(x - mean) / max(std, std_min) over all of x (SLBO's advantage standardization)."""
    return (x - jnp.mean(x)) / jnp.maximum(jnp.std(x), std_min)


# ----------------------------------------------------------------------------------------------
# TRPO's pieces
# ----------------------------------------------------------------------------------------------


class CGResult(NamedTuple):
    x: jax.Array  # [n], the approximate solution of A x = b
    iterations: jax.Array  # int32 [], iterations run
    residual: jax.Array  # [], r^T r at the end


def conjugate_gradient(matvec: Callable, b: jax.Array, iters: int, tol: float) -> CGResult:
    """Conjugate gradient for A x = b, A symmetric positive definite given as ``matvec``, from x = 0:
    at most ``iters`` iterations, stopping once r^T r < tol (checked before each iteration, so
    b = 0 gives x = 0 after none; an iteration with p^T A p <= 0, reached only at round-off, leaves x
    unchanged). A ``lax.while_loop``: jittable and vmappable."""

    def cond(c):
        i, _, _, _, rr = c
        return (i < iters) & (rr >= tol)

    def body(c):
        i, x, r, p, rr = c
        z = matvec(p)
        pz = jnp.dot(p, z)
        alpha = jnp.where(pz > 0, rr / jnp.where(pz > 0, pz, 1.0), 0.0)  # pz <= 0: converged to round-off
        x = x + alpha * p
        r = r - alpha * z
        rr_new = jnp.dot(r, r)
        p = r + (rr_new / rr) * p
        return i + 1, x, r, p, rr_new

    init_c = (jnp.zeros((), jnp.int32), jnp.zeros_like(b), b, b, jnp.dot(b, b))
    i, x, _, _, rr = jax.lax.while_loop(cond, body, init_c)
    return CGResult(x=x, iterations=i, residual=rr)


def kl_hessian_vector_product(policy_params, obs: jax.Array) -> Callable:
    """v [n] -> H v [n], H the Hessian of mean_kl(params_old, params) in the flattened params
    (``ravel_pytree`` order) at params = params_old = ``policy_params``: the Fisher matrix of the
    policy averaged over ``obs`` [N, obs_dim]. Linearized once (``jax.linearize`` of ``jax.grad``),
    so each product is one forward-mode pass."""
    old = jax.lax.stop_gradient(policy_params)
    flat, unravel = ravel_pytree(old)
    _, hvp = jax.linearize(jax.grad(lambda f: mean_kl(old, unravel(f), obs)), flat)
    return hvp


def fisher_vector_product(policy_params, obs: jax.Array, v: jax.Array, damping: float) -> jax.Array:
    """(F + damping I) v: v [n] in the flattened params' order, F as ``kl_hessian_vector_product``."""
    return kl_hessian_vector_product(policy_params, obs)(v) + damping * v


def surrogate_loss(policy_params, old_params, obs, act, adv, entropy_coef, limit: float):
    """TRPO's surrogate objective, to MAXIMIZE (SLBO's "loss", "in fact, gain"):
    (L [], (policy_gain [], entropy [])).

    L = mean(ratio * adv) + entropy_coef * H_lim, ratio = exp(log pi(a|s) - log pi_old(a|s));
    obs [N, obs_dim], act [N, act_dim], adv [N] (standardized); old_params enter stopped."""
    old_params = jax.lax.stop_gradient(old_params)
    ratio = jnp.exp(log_prob(policy_params, obs, act) - log_prob(old_params, obs, act))
    policy_gain = jnp.mean(ratio * adv)
    entropy = policy_entropy(policy_params, obs, limit)
    return policy_gain + entropy_coef * entropy, (policy_gain, entropy)


class LineSearchResult(NamedTuple):
    params: jax.Array  # [n] accepted flat params (the old ones if none was accepted)
    accepted: jax.Array  # float32 [] 1 if a step was accepted
    step_fraction: jax.Array  # [] accepted step / full step (0 if none)
    objective: jax.Array  # [] L at the returned params
    kl: jax.Array  # [] mean KL at the returned params (0 if none)


def line_search(objective_and_kl: Callable, params_flat: jax.Array, full_step: jax.Array,
                old_objective: jax.Array, cfg: TRPOConfig) -> LineSearchResult:
    """Backtracking: try params + f * full_step for f = 1, shrink, shrink^2, ... (``line_search_steps``
    tries); accept the first whose objective and KL are finite, KL <= kl_accept * max_kl and objective
    - old_objective >= 0. ``objective_and_kl``: flat params [n] -> (L [], mean KL []).
    A ``lax.while_loop`` that stops at the first acceptance."""
    kl_max = cfg.kl_accept * cfg.max_kl

    def cond(c):
        i, ok, _, _, _ = c
        return (i < cfg.line_search_steps) & ~ok

    def body(c):
        i, _, frac, _, _ = c
        frac = jnp.where(i == 0, 1.0, frac * cfg.line_search_shrink)
        obj, d = objective_and_kl(params_flat + frac * full_step)
        ok = jnp.isfinite(obj) & jnp.isfinite(d) & (d <= kl_max) & (obj - old_objective >= 0)
        return i + 1, ok, frac, obj, d

    f = params_flat.dtype
    zero = jnp.zeros((), f)
    _, ok, frac, obj, d = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), jnp.zeros((), bool),
                                                          jnp.ones((), f), zero, zero))
    return LineSearchResult(
        params=jnp.where(ok, params_flat + frac * full_step, params_flat), accepted=ok.astype(f),
        step_fraction=jnp.where(ok, frac, zero), objective=jnp.where(ok, obj, old_objective),
        kl=jnp.where(ok, d, zero))


def trpo_step(policy_params, obs, act, adv, entropy_coef, cfg: TRPOConfig):
    """One TRPO policy update on flat data (obs [N, obs_dim], act [N, act_dim], adv [N] standardized,
    entropy_coef [] traced): (policy_params, stats) with stats kl, surrogate_gain (L(new) - L(old), 0
    when rejected), entropy (H_lim of the old policy), step_fraction, accepted, cg_iters, cg_residual."""
    old = jax.lax.stop_gradient(policy_params)
    flat0, unravel = ravel_pytree(old)

    def objective(flat):
        return surrogate_loss(unravel(flat), old, obs, act, adv, entropy_coef, cfg.entropy_limit)

    def objective_and_kl(flat):
        return objective(flat)[0], mean_kl(old, unravel(flat), obs)

    (obj0, (_, entropy0)), grad = jax.value_and_grad(objective, has_aux=True)(flat0)
    hvp = kl_hessian_vector_product(old, obs)
    fvp = lambda v: hvp(v) + cfg.cg_damping * v  # (F + damping I) v
    cg = conjugate_gradient(fvp, grad, cfg.cg_iters, cfg.cg_tol)
    xfx = jnp.dot(cg.x, fvp(cg.x))
    usable = jnp.isfinite(xfx) & (xfx > 0)  # a zero or non-finite gradient: no step
    # full step = sqrt(2 max_kl / x^T (F + damping I) x) x
    full_step = jnp.where(usable, jnp.sqrt(2.0 * cfg.max_kl / jnp.where(usable, xfx, 1.0)), 0.0) * cg.x
    ls = line_search(objective_and_kl, flat0, full_step, obj0, cfg)
    accepted = ls.accepted * usable
    new_flat = jnp.where(accepted > 0, ls.params, flat0)
    stats = dict(kl=ls.kl * accepted, surrogate_gain=(ls.objective - obj0) * accepted, entropy=entropy0,
                 step_fraction=ls.step_fraction * accepted, accepted=accepted,
                 cg_iters=cg.iterations, cg_residual=cg.residual)
    return unravel(new_flat), stats


def fit_value(value_params, opt_state, obs, target, key, cfg: TRPOConfig):
    """The value regression: ``value_epochs`` epochs, each a fresh shuffle of the N rows split into
    N // value_batch minibatches (the rest dropped), one Adam step on ``value_loss`` per minibatch.
    obs [N, obs_dim], target [N]: (value_params, opt_state, loss [] on all N rows after the fit)."""
    n, bs = obs.shape[0], cfg.value_batch
    nb = n // bs
    if nb == 0:
        raise ValueError(f"need at least value_batch = {bs} rows for the value fit, got {n}")
    opt = optax.adam(cfg.value_lr)
    loss_fn = lambda p, o, t: (value_loss(p, o, t), None)

    def minibatch(carry, idx):  # idx [bs]
        params, os = carry
        params, os, loss, _ = nets.gradient_step(opt, loss_fn, params, os, obs[idx], target[idx])
        return (params, os), loss

    def epoch(carry, k):
        idx = jax.random.permutation(k, n)[: nb * bs].reshape(nb, bs)
        return jax.lax.scan(minibatch, carry, idx)[0], None

    (value_params, opt_state), _ = jax.lax.scan(epoch, (value_params, opt_state),
                                                jax.random.split(key, cfg.value_epochs))
    return value_params, opt_state, value_loss(value_params, obs, target)


# ----------------------------------------------------------------------------------------------
# One update
# ----------------------------------------------------------------------------------------------


def update(state: TRPOState, batch: Rollout, entropy_coef: jax.Array, key: jax.Array, cfg: TRPOConfig):
    """One SLBO TRPO update (module docstring): GAE from the current value function, the TRPO policy
    step on the standardized advantages, the value fit to the unstandardized returns.

    batch: a ``Rollout`` [T, B, ...]; entropy_coef: [] (traced); key: the value fit's shuffles.
    Returns (state, stats), stats scalars: kl, surrogate_gain, entropy, step_fraction, accepted,
    cg_iters, cg_residual (``trpo_step``), value_loss (after the fit), value_loss_before, policy_std
    (exp of the mean log_std after the step, SLBO's dist_std)."""
    t, b = batch.reward.shape
    values = value_apply(state.value, batch.obs)  # [T, B]
    next_values = value_apply(state.value, batch.next_obs)  # [T, B]
    adv, returns = gae(batch.reward, values, next_values, batch.terminated, batch.timeout, cfg.gamma, cfg.lam)
    flat = lambda x: x.reshape((t * b,) + x.shape[2:])
    obs, act_ = flat(batch.obs), flat(batch.act)
    entropy_coef = jnp.asarray(entropy_coef, jnp.float32)
    policy, stats = trpo_step(state.policy, obs, act_, standardize(flat(adv), cfg.adv_std_min), entropy_coef, cfg)
    value_before = value_loss(state.value, obs, flat(returns))
    value, value_opt_state, v_loss = fit_value(state.value, state.value_opt_state, obs, flat(returns), key, cfg)
    stats.update(value_loss=v_loss, value_loss_before=value_before,
                 policy_std=jnp.exp(jnp.mean(policy["log_std"])))
    return TRPOState(policy=policy, value=value, value_opt_state=value_opt_state, step=state.step + 1), stats
