"""PyTorch references of ``ampo bench``'s units: what a careful user writes in eager PyTorch, timed at
the bench's sizes, so that bench.md can say how the compiled JAX pipeline compares with the usual
alternative. No jax here (a child process starts in a second or two), and no other RL library.

Run as ``python -m ampo_jax.bench.peer`` with one JSON spec on stdin (or as the first argument):
``{"unit": NAME, "sizes": {...}, "counts": {"units": n, "repeats": r, "passes": p}}``, where the sizes
are ``phases.peer_sizes`` (the config's ``sac``, ``model`` and ``adapt`` tables as dicts, the env's
dimensions, the buffers' rows). It prints one JSON line: ``s`` (seconds per unit: one warm-up call,
then the best of ``repeats`` calls of ``units`` units, as ``harness.compiled_rate``), ``units_per_s``,
``threads``, ``torch`` (its version) and ``reason`` (None), plus the unit's extras. Without torch it
prints ``{"unit": NAME, "reason": "not installed"}``.

The units (every one on random data: the values change no FLOP count), each the same math as ours:

- ``sac_update``: twin critics in stacked ``[2, in, out]`` weights (``torch.baddbmm``), target critics,
  a tanh-Gaussian actor, learned alpha, three Adams (all gradients from the pre-update parameters, as
  ``sac.update``), Polyak averaging; a batch drawn by ``torch.randint`` from a 100k-row buffer;
- ``model_step``: one Adam step of the stacked ensemble (``torch.baddbmm``, silu, Gaussian NLL with
  the soft log-variance bounds, per-layer weight decay, bound penalty), each member its own bootstrap
  minibatch; plus ``training_pass_s``: a training of ``passes`` passes (holdout split, normalizer,
  bootstrap, per pass a fresh per-member shuffle, ceil(n_train / batch) steps, the holdout MSE per
  member under ``torch.no_grad`` and the per-member best snapshot; then elites), per pass;
- ``rollout_step``: under ``torch.no_grad``, F start states drawn from a real buffer, then per step the
  policy's sample, one random elite per sample computing only that elite (the batch permuted and cut
  into K equal groups, one ``torch.baddbmm`` per layer on the K elites' weights: ours does the same,
  and it is the fastest way we know; the reference MBPO code runs all members), a Gaussian sample,
  the env's termination function, and the stores of live samples into a preallocated ring buffer;
  all F samples step every time, masked as ours (MBPO's reference code drops ended samples instead,
  which only matters for k > 1);
- ``adapt_iteration``: ``critic_steps`` WGAN-GP critic steps with the per-sample gradient penalty
  (``torch.autograd.grad(..., create_graph=True)``) on features of real and model inputs, then one step
  of both extractors, per member (stacked weights), Adam everywhere, as ``adaptation.make_iteration``
  (the critic steps' features from one no-grad pass over their stacked minibatches, as ours).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from typing import Callable

from ampo_jax.bench.report import NOT_INSTALLED

try:
    import torch
    import torch.nn.functional as F
except ImportError:  # the parent reads "not installed" rows; everything else runs normally
    torch = None

# ----------------------------------------------------------------------------------------------
# Networks: layers {"w": [*lead, in, out], "b": [*lead, out]} as in ampo_jax.nets
# ----------------------------------------------------------------------------------------------


def glorot_uniform(shape: tuple) -> "torch.Tensor":
    lim = math.sqrt(6.0 / (shape[-2] + shape[-1]))
    return torch.empty(shape).uniform_(-lim, lim)


def truncated_normal(shape: tuple) -> "torch.Tensor":
    """Std 1 / (2 sqrt(fan_in)), cut at two standard deviations (the ensemble's initializer)."""
    std = 1.0 / (2.0 * math.sqrt(shape[-2]))
    return torch.nn.init.trunc_normal_(torch.empty(shape), std=std, a=-2 * std, b=2 * std)


def mlp_init(sizes, init: Callable, lead: tuple = ()) -> list:
    """Layers ``sizes[0] -> ... -> sizes[-1]``, weights from ``init``, biases 0, leaves requiring grad."""
    return [{"w": init(lead + (n_in, n_out)).requires_grad_(), "b": torch.zeros(lead + (n_out,), requires_grad=True)}
            for n_in, n_out in zip(sizes[:-1], sizes[1:])]


def leaves(layers: list) -> list:
    return [t for layer in layers for t in layer.values()]


def dense(layer: dict, h: "torch.Tensor") -> "torch.Tensor":
    """``h @ w + b``: one net (w [in, out]), or members (w [M, in, out]) on h [M, B, in] or on the same
    h [B, in] for every member."""
    w, b = layer["w"], layer["b"]
    if w.dim() == 2:
        return torch.addmm(b, h, w)
    if h.dim() == 2:
        h = h.expand(w.shape[0], -1, -1)
    return torch.baddbmm(b.unsqueeze(1), h, w)


def mlp(layers: list, x: "torch.Tensor", act: Callable, final: Callable | None = None) -> "torch.Tensor":
    h = x
    for i, layer in enumerate(layers):
        h = dense(layer, h)
        f = act if i < len(layers) - 1 else final
        if f is not None:
            h = f(h)
    return h


def adam(params: list, lr: float) -> "torch.optim.Adam":
    return torch.optim.Adam(params, lr=lr)


def step(optimizer, params: list, grads) -> None:
    """One optimizer step with these gradients."""
    for p, g in zip(params, grads):
        p.grad = g
    optimizer.step()


# ----------------------------------------------------------------------------------------------
# SAC (sac.py)
# ----------------------------------------------------------------------------------------------


def sac_init(obs_dim: int, act_dim: int, s: dict) -> dict:
    hidden = tuple(s["hidden_sizes"])
    actor = mlp_init((obs_dim,) + hidden + (2 * act_dim,), glorot_uniform)
    critic = mlp_init((obs_dim + act_dim,) + hidden + (1,), glorot_uniform, lead=(2,))
    target = [{k: v.detach().clone() for k, v in layer.items()} for layer in critic]
    log_alpha = torch.tensor(math.log(s["init_alpha"]), requires_grad=True)
    return dict(actor=actor, critic=critic, target=target, log_alpha=log_alpha,
                actor_opt=adam(leaves(actor), s["actor_lr"]), critic_opt=adam(leaves(critic), s["critic_lr"]),
                alpha_opt=adam([log_alpha], s["alpha_lr"]))


def actor_forward(actor: list, obs, s: dict):
    """obs -> (mean, log_std), log_std clipped into [log_std_min, log_std_max]."""
    mean, log_std = mlp(actor, obs, F.relu).chunk(2, dim=-1)
    return mean, log_std.clamp(s["log_std_min"], s["log_std_max"])


def critic_apply(critic: list, obs, act):
    """Both critics: Q [2, B]."""
    return mlp(critic, torch.cat([obs, act], dim=-1), F.relu)[..., 0]


def tanh_gaussian_log_prob(u, mean, log_std):
    """log pi(tanh(u)) with u ~ N(mean, std^2), log(1 - tanh(u)^2) in its stable form."""
    gauss = -0.5 * ((u - mean) * torch.exp(-log_std)).square() - log_std - 0.5 * math.log(2.0 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return (gauss - log_det).sum(-1)


def sample_action(actor: list, obs, s: dict):
    mean, log_std = actor_forward(actor, obs, s)
    u = mean + log_std.exp() * torch.randn_like(mean)
    return torch.tanh(u), tanh_gaussian_log_prob(u, mean, log_std)


def critic_loss(critic: list, obs, act, target):
    """sum_j 0.5 mean_B (Q_j - y)^2."""
    return (0.5 * (critic_apply(critic, obs, act) - target).square().mean(-1)).sum()


def sac_update(st: dict, b: dict, s: dict) -> None:
    """One update in ``sac.update``'s order: critic, actor and alpha gradients from the pre-update
    parameters, then the three Adam steps and the Polyak step toward the new critics."""
    with torch.no_grad():
        next_act, next_log_pi = sample_action(st["actor"], b["next_obs"], s)
        next_q = critic_apply(st["target"], b["next_obs"], next_act).min(0).values
        y = b["reward"] + s["gamma"] * (1.0 - b["terminated"]) * (next_q - st["log_alpha"].exp() * next_log_pi)
    q_loss = critic_loss(st["critic"], b["obs"], b["act"], y)
    a, log_pi = sample_action(st["actor"], b["obs"], s)
    q_pi = critic_apply(st["critic"], b["obs"], a).min(0).values
    pi_loss = (st["log_alpha"].detach().exp() * log_pi - q_pi).mean()
    a_loss = -(st["log_alpha"] * (log_pi.detach() + s["target_entropy"])).mean()
    critic_params, actor_params = leaves(st["critic"]), leaves(st["actor"])
    critic_grads = torch.autograd.grad(q_loss, critic_params)
    actor_grads = torch.autograd.grad(pi_loss, actor_params)  # into the actor only
    alpha_grads = torch.autograd.grad(a_loss, [st["log_alpha"]])
    step(st["critic_opt"], critic_params, critic_grads)
    step(st["actor_opt"], actor_params, actor_grads)
    step(st["alpha_opt"], [st["log_alpha"]], alpha_grads)
    with torch.no_grad():
        for t, p in zip(leaves(st["target"]), critic_params):
            t.lerp_(p, s["tau"])


def random_transitions(rows: int, obs_dim: int, act_dim: int) -> dict:
    return dict(obs=torch.randn(rows, obs_dim), act=torch.rand(rows, act_dim) * 2 - 1, reward=torch.randn(rows),
                next_obs=torch.randn(rows, obs_dim), terminated=(torch.rand(rows) < 0.01).float())


def time_sac(sizes: dict, counts: dict) -> dict:
    """SAC updates, each on a fresh uniform batch of the buffer."""
    s, rows = sizes["sac"], sizes["sac_buffer_rows"]
    st = sac_init(sizes["obs_dim"], sizes["act_dim"], s)
    buf = random_transitions(rows, sizes["obs_dim"], sizes["act_dim"])

    def call():
        for _ in range(counts["units"]):
            idx = torch.randint(0, rows, (s["batch_size"],))
            sac_update(st, {k: v[idx] for k, v in buf.items()}, s)

    return dict(s=best_time(call, counts["units"], counts["repeats"]), buffer_rows=rows)


# ----------------------------------------------------------------------------------------------
# The ensemble (dynamics.py)
# ----------------------------------------------------------------------------------------------


def model_init(in_dim: int, out_dim: int, m: dict) -> dict:
    """features: the hidden layers [E, in, out]; decoder: w, b and the shared log-variance bounds."""
    sizes = (in_dim,) + tuple(m["hidden_sizes"]) + (2 * out_dim,)
    layers = mlp_init(sizes, truncated_normal, lead=(m["ensemble_size"],))
    decoder = dict(layers[-1], max_logvar=torch.full((out_dim,), float(m["init_max_logvar"]), requires_grad=True),
                   min_logvar=torch.full((out_dim,), float(m["init_min_logvar"]), requires_grad=True))
    return dict(features=layers[:-1], decoder=decoder)


def model_leaves(params: dict) -> list:
    return leaves(params["features"]) + list(params["decoder"].values())


def features(layers: list, x):
    """The extractor: silu after every hidden layer, the last included."""
    return mlp(layers, x, F.silu, final=F.silu)


def soft_bound_logvar(raw, min_logvar, max_logvar):
    lv = max_logvar - F.softplus(max_logvar - raw)
    return min_logvar + F.softplus(lv - min_logvar)


def model_apply(params: dict, x):
    """x [E, B, in] (or [B, in] for every member) -> mean, logvar [E, B, D]."""
    d = params["decoder"]
    mean, raw = dense(d, features(params["features"], x)).chunk(2, dim=-1)
    return mean, soft_bound_logvar(raw, d["min_logvar"], d["max_logvar"])


def model_loss(params: dict, x, y, m: dict):
    """(total, nll [E]): each member's mean Gaussian NLL over its rows and dims, summed, plus the
    per-layer weight decay and the log-variance bound penalty (``dynamics.model_loss``)."""
    mean, logvar = model_apply(params, x)
    nll = ((mean - y).square() * torch.exp(-logvar) + logvar).mean(-1).mean(-1)
    ws = [layer["w"] for layer in params["features"]] + [params["decoder"]["w"]]
    decay = sum(c * 0.5 * w.square().sum() for c, w in zip(m["weight_decays"], ws))
    d = params["decoder"]
    bound = m["logvar_bound_coef"] * (d["max_logvar"].sum() - d["min_logvar"].sum())
    return nll.sum() + decay + bound, nll


def training_data(data: dict, m: dict) -> dict:
    """A training's data: the holdout split, the normalizer of the training inputs, each member's
    bootstrap of the training rows (``model_training.prepare`` on the filled rows)."""
    n = data["obs"].shape[0]
    n_hold = min(int(n * m["holdout_ratio"]), m["max_holdout"], n - 1)
    n_train = n - n_hold
    perm = torch.randperm(n)
    x = torch.cat([data["obs"], data["act"]], dim=-1)
    y = torch.cat([data["reward"][:, None], data["next_obs"] - data["obs"]], dim=-1)
    train_rows = perm[n_hold:]
    mean, std = x[train_rows].mean(0), x[train_rows].std(0, unbiased=False)
    std = torch.where(std < m["input_std_floor"], torch.ones_like(std), std)
    x = (x - mean) / std
    boot = train_rows[torch.randint(0, n_train, (m["ensemble_size"], n_train))]
    return dict(x=x, y=y, boot=boot, xh=x[perm[:n_hold]], yh=y[perm[:n_hold]], n_train=n_train)


def pass_rows(d: dict):
    """Each member's bootstrap in a fresh order: [E, n_train]."""
    return d["boot"].gather(1, torch.argsort(torch.rand(d["boot"].shape), dim=1))


def minibatch_step(params: dict, opt, d: dict, rows, b: int, m: dict):
    """Adam step on member e's minibatch ``b`` of its ``rows[e]`` (the last one partial)."""
    idx = rows[:, b * m["batch_size"]:(b + 1) * m["batch_size"]]
    loss, nll = model_loss(params, d["x"][idx], d["y"][idx], m)
    opt.zero_grad()
    loss.backward()
    opt.step()
    return nll


def holdout_mse(params: dict, xh, yh):
    """Per-member MSE of the mean prediction on the holdout rows: [E]."""
    with torch.no_grad():
        return (model_apply(params, xh)[0] - yh).square().mean(-1).mean(-1)


def train(params: dict, opt, data: dict, passes: int, m: dict):
    """A training held at ``passes`` passes: per pass ceil(n_train / batch) steps over a fresh
    shuffle, the holdout check and each member's best weights kept; then those weights and the
    elites (the ``num_elites`` lowest holdout MSEs)."""
    d = training_data(data, m)
    steps = -(-d["n_train"] // m["batch_size"])
    member = [layer[k] for layer in params["features"] + [params["decoder"]] for k in ("w", "b")]
    best = [t.detach().clone() for t in member]
    best_mse = torch.full((m["ensemble_size"],), math.inf)
    for _ in range(passes):
        rows = pass_rows(d)
        for b in range(steps):
            minibatch_step(params, opt, d, rows, b, m)
        mse = holdout_mse(params, d["xh"], d["yh"])
        better = mse < best_mse
        best_mse = torch.where(better, mse, best_mse)
        with torch.no_grad():
            for kept, t in zip(best, member):
                kept.copy_(torch.where(better.view((-1,) + (1,) * (t.dim() - 1)), t, kept))
    with torch.no_grad():
        for kept, t in zip(best, member):
            t.copy_(kept)
    return torch.argsort(holdout_mse(params, d["xh"], d["yh"]))[:m["num_elites"]]


def time_model(sizes: dict, counts: dict) -> dict:
    """Minibatch steps (cycling over a pass's minibatches), then whole trainings per pass."""
    m, od, ad = sizes["model"], sizes["obs_dim"], sizes["act_dim"]
    params = model_init(od + ad, 1 + od, m)
    opt = adam(model_leaves(params), m["learning_rate"])
    data = random_transitions(sizes["real_rows"], od, ad)
    d = training_data(data, m)
    rows, steps = pass_rows(d), -(-d["n_train"] // m["batch_size"])

    def call():
        for i in range(counts["units"]):
            minibatch_step(params, opt, d, rows, i % steps, m)

    s = best_time(call, counts["units"], counts["repeats"])
    passes = counts["passes"]
    pass_s = best_time(lambda: train(params, opt, data, passes, m), passes, counts["repeats"])
    return dict(s=s, training_pass_s=pass_s, steps_per_pass=steps, training_passes=passes, rows=sizes["real_rows"])


# ----------------------------------------------------------------------------------------------
# Rollouts (model_phase.rollout_step)
# ----------------------------------------------------------------------------------------------


def _healthy_walker(next_obs, lo: float, hi: float, pitch: float):
    h, a = next_obs[..., 0], next_obs[..., 1]
    return (h > lo) & (h < hi) & (a > -pitch) & (a < pitch)


def _finite(x):
    return torch.isfinite(x).all(-1)


# The envs' termination functions on predicted next observations (envs/tasks.py, _terminated_obs),
# each also true for a non-finite observation (envs/base.py, termination_fn).
_TASK_TERMINATIONS = dict(
    hopper=lambda o: ~((o[..., 1:].abs() < 100.0).all(-1) & (o[..., 0] > 0.7) & (o[..., 1].abs() < 0.2)),
    walker2d=lambda o: ~_healthy_walker(o, 0.8, 2.0, 1.0),
    ant=lambda o: ~((o[..., 0] >= 0.2) & (o[..., 0] <= 1.0)),
    humanoid=lambda o: (o[..., 0] < 1.0) | (o[..., 0] > 2.0),
    inverted_pendulum=lambda o: o[..., 1].abs() > 0.2,
    halfcheetah=lambda o: torch.zeros(o.shape[:-1], dtype=torch.bool),
    swimmer=lambda o: torch.zeros(o.shape[:-1], dtype=torch.bool),
)
TERMINATIONS = {name: (lambda o, rule=rule: ~_finite(o) | rule(o)) for name, rule in _TASK_TERMINATIONS.items()}


def elite_params(params: dict, elites) -> dict:
    """The sub-ensemble of the elites (the shared bounds unchanged), taken once per rollout."""
    d = params["decoder"]
    return dict(features=[{k: v.detach()[elites] for k, v in layer.items()} for layer in params["features"]],
                decoder=dict(w=d["w"].detach()[elites], b=d["b"].detach()[elites],
                             max_logvar=d["max_logvar"].detach(), min_logvar=d["min_logvar"].detach()))


def elite_step(elite: dict, norm: tuple, obs, act):
    """Each sample through one random elite, only that one computed: the batch permuted, padded to a
    multiple of K and cut into K equal groups, group j through elite j (``dynamics.step``)."""
    x = (torch.cat([obs, act], dim=-1) - norm[0]) / norm[1]
    B, K = x.shape[0], elite["decoder"]["w"].shape[0]
    P = -(-B // K) * K
    x = F.pad(x, (0, 0, 0, P - B))
    perm = torch.randperm(P)
    mean, logvar = model_apply(elite, x[perm].view(K, P // K, -1))
    sample = mean + torch.exp(0.5 * logvar) * torch.randn_like(mean)
    out = torch.empty(P, sample.shape[-1])
    out[perm] = sample.view(P, -1)
    return obs + out[:B, 1:], out[:B, 0]


def ring_buffer(capacity: int, obs_dim: int, act_dim: int) -> dict:
    """A preallocated model buffer: zeroed tensors, a pointer and a fill level."""
    return dict(data=dict(obs=torch.zeros(capacity, obs_dim), act=torch.zeros(capacity, act_dim),
                          reward=torch.zeros(capacity), next_obs=torch.zeros(capacity, obs_dim),
                          terminated=torch.zeros(capacity)), ptr=0, size=0, capacity=capacity)


def store(buf: dict, items: dict, keep) -> None:
    """The rows where ``keep`` holds, in order, into consecutive slots (wrapping, the oldest
    overwritten): one or two slice copies per field."""
    idx = keep.nonzero().squeeze(1)
    n, cap, ptr = idx.numel(), buf["capacity"], buf["ptr"]
    first = min(n, cap - ptr)
    for name, x in items.items():
        rows = x.index_select(0, idx)
        buf["data"][name][ptr:ptr + first] = rows[:first]
        buf["data"][name][:n - first] = rows[first:]
    buf["ptr"], buf["size"] = (ptr + n) % cap, min(buf["size"] + n, cap)


def rollout(actor: list, elite: dict, norm: tuple, real_obs, buf: dict, k: int, r: dict) -> None:
    """k steps of F samples from uniform start states of the real buffer: the policy's sample, the
    model step, the termination function, the store of live samples; ended ones stop."""
    done_fn, s, n = TERMINATIONS[r["env"]], r["sac"], r["rollout_batch_size"]
    with torch.no_grad():
        obs = real_obs[torch.randint(0, real_obs.shape[0], (n,))]
        alive = torch.ones(n, dtype=torch.bool)
        for _ in range(k):
            mean, log_std = actor_forward(actor, obs, s)
            act = torch.tanh(mean + log_std.exp() * torch.randn_like(mean))
            next_obs, reward = elite_step(elite, norm, obs, act)
            keep = alive & _finite(next_obs) & torch.isfinite(reward)
            term = done_fn(next_obs)
            store(buf, dict(obs=obs, act=act, reward=reward, next_obs=next_obs, terminated=term.float()), keep)
            alive = keep & ~term
            obs = torch.where(alive[:, None], next_obs, obs)


def time_rollout(sizes: dict, counts: dict) -> dict:
    """Rollouts of ``units`` steps into a buffer of the model buffer's capacity, per step."""
    m, od, ad = sizes["model"], sizes["obs_dim"], sizes["act_dim"]
    actor = sac_init(od, ad, sizes["sac"])["actor"]
    elite = elite_params(model_init(od + ad, 1 + od, m), torch.randperm(m["ensemble_size"])[:m["num_elites"]])
    norm = (torch.randn(od + ad) * 0.1, torch.rand(od + ad) + 0.5)
    real_obs = torch.randn(sizes["real_rows"], od)
    buf = ring_buffer(sizes["model_buffer_capacity"], od, ad)
    k = counts["units"]
    s = best_time(lambda: rollout(actor, elite, norm, real_obs, buf, k, sizes), k, counts["repeats"])
    return dict(s=s, elites="one elite per sample: the batch permuted into K equal groups, one batched matmul "
                            "per layer on the K elites' weights",
                buffer_capacity=buf["capacity"])


# ----------------------------------------------------------------------------------------------
# Adaptation (adaptation.make_iteration, the "two extractors" WGAN-GP variant)
# ----------------------------------------------------------------------------------------------


def adapt_critic_apply(critic: list, h):
    """C_e(h): [E, B, F] -> [E, B]."""
    return mlp(critic, h, F.relu)[..., 0]


def adapt_critic_loss(critic: list, h_real, h_sim, u, a: dict):
    """mean_e (gp_weight GP_e - L_WD_e) + L2, with the interpolation weights ``u`` [E, B, 1]
    (``adaptation.critic_loss`` draws them from its key); the gradient's norm over the batch axis
    (``gp_norm="batch"``) or over the features (``"sample"``)."""
    l_wd = adapt_critic_apply(critic, h_real).mean(-1) - adapt_critic_apply(critic, h_sim).mean(-1)
    h_hat = (h_sim + u * (h_real - h_sim)).requires_grad_(True)
    grads, = torch.autograd.grad(adapt_critic_apply(critic, h_hat).sum(), h_hat, create_graph=True)
    norm_dim = -1 if a["gp_norm"] == "sample" else -2
    gp = ((grads.square().sum(norm_dim) + 1e-12).sqrt() - 1.0).square().mean(-1)
    decay = a["critic_weight_decay"] * 0.5 * sum(layer["w"].square().sum() for layer in critic)
    return (a["gp_weight"] * gp - l_wd).mean() + decay


def input_sampler(data: dict, norm: tuple, members: int, batch: int) -> Callable:
    """``sample(n) -> [E, n * batch, in]``: standardized model inputs of uniform rows of ``data``."""
    rows = data["obs"].shape[0]

    def sample(n: int):
        idx = torch.randint(0, rows, (members * n * batch,))
        x = (torch.cat([data["obs"][idx], data["act"][idx]], dim=-1) - norm[0]) / norm[1]
        return x.view(members, n * batch, -1)

    return sample


def adapt_iteration(st: dict, a: dict) -> None:
    """``critic_steps`` critic steps on fixed features, then one step of both extractors minimizing
    mean_e L_WD_e against the critic as it now is, on the last critic step's minibatch."""
    n, E, B = a["critic_steps"], st["members"], a["batch_size"]
    x_r, x_s = st["sample_real"](n), st["sample_sim"](n)
    with torch.no_grad():
        h_r = features(st["real"], x_r).view(E, n, B, -1)
        h_s = features(st["sim"], x_s).view(E, n, B, -1)
    for i in range(n):
        loss = adapt_critic_loss(st["critic"], h_r[:, i], h_s[:, i], torch.rand(E, B, 1), a)
        st["critic_opt"].zero_grad()
        loss.backward()
        st["critic_opt"].step()
    c = st["critic"]
    last_r, last_s = x_r.view(E, n, B, -1)[:, -1], x_s.view(E, n, B, -1)[:, -1]
    e_loss = (adapt_critic_apply(c, features(st["real"], last_r)).mean(-1)
              - adapt_critic_apply(c, features(st["sim"], last_s)).mean(-1)).mean()
    real, sim = leaves(st["real"]), leaves(st["sim"])
    grads = torch.autograd.grad(e_loss, real + sim)  # into the extractors only
    step(st["real_opt"], real, grads[:len(real)])
    step(st["sim_opt"], sim, grads[len(real):])


def time_adapt(sizes: dict, counts: dict) -> dict:
    m, a, od, ad = sizes["model"], sizes["adapt"], sizes["obs_dim"], sizes["act_dim"]
    E = m["ensemble_size"]
    feats = model_init(od + ad, 1 + od, m)["features"]
    real = [{k: v.detach().clone().requires_grad_() for k, v in layer.items()} for layer in feats]
    init = truncated_normal if a["critic_init"] == "truncated_normal" else glorot_uniform
    critic = mlp_init((m["hidden_sizes"][-1], a["critic_hidden"], 1), init, lead=(E,))
    norm = (torch.randn(od + ad) * 0.1, torch.rand(od + ad) + 0.5)
    st = dict(members=E, real=real, sim=feats, critic=critic, critic_opt=adam(leaves(critic), a["learning_rate"]),
              real_opt=adam(leaves(real), a["learning_rate"]), sim_opt=adam(leaves(feats), a["learning_rate"]),
              sample_real=input_sampler(random_transitions(sizes["real_rows"], od, ad), norm, E, a["batch_size"]),
              sample_sim=input_sampler(random_transitions(sizes["pool_rows"], od, ad), norm, E, a["batch_size"]))

    def call():
        for _ in range(counts["units"]):
            adapt_iteration(st, a)

    return dict(s=best_time(call, counts["units"], counts["repeats"]), pool_rows=sizes["pool_rows"])


# ----------------------------------------------------------------------------------------------
# Timing and the entry point
# ----------------------------------------------------------------------------------------------


def best_time(call: Callable[[], object], units: int, repeats: int) -> float:
    """Seconds per unit of ``call()`` (``units`` units): one warm-up call, then the best of
    ``repeats`` calls (eager PyTorch on the CPU returns when its work is done)."""
    call()
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        call()
        best = min(best, time.perf_counter() - t)
    return best / units


UNITS = dict(sac_update=time_sac, model_step=time_model, rollout_step=time_rollout, adapt_iteration=time_adapt)


def measure(spec: dict) -> dict:
    """One unit's result row (module docstring) for ``spec``."""
    unit, counts = spec["unit"], spec["counts"]
    if unit not in UNITS:
        raise ValueError(f"unknown unit {unit!r}; valid: {', '.join(UNITS)}")
    torch.manual_seed(spec.get("seed", 0))
    out = UNITS[unit](spec["sizes"], counts)
    return dict(unit=unit, units_per_s=1.0 / out["s"], threads=torch.get_num_threads(), torch=torch.__version__,
                reason=None, units=counts["units"], repeats=counts["repeats"], **out)


def main(argv: list[str]) -> None:
    spec = json.loads(argv[1] if len(argv) > 1 else sys.stdin.read())
    if torch is None:
        print(json.dumps(dict(unit=spec.get("unit"), reason=NOT_INSTALLED)))
        return
    torch.set_num_threads(spec.get("threads") or os.cpu_count())
    print(json.dumps(measure(spec)))


if __name__ == "__main__":
    main(sys.argv)
