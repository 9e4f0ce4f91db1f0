"""How far a run's critic is from the returns it predicts, and how much of the gap the model makes.

Reads a run folder's newest checkpoint (``ampo train`` writes one after every epoch), takes one seed's
training state, and measures on that seed's real data:

- critic vs returns: the twin-critic minimum Q(s, a) on the last ``--span`` real transitions, beside
  the discounted return (gamma from the config, no entropy terms) of the same transitions, counted
  to the end of their episode. Only transitions whose episode terminates inside the span are used,
  so no return is cut short. The soft Q of SAC adds ``-alpha log pi`` terms, which are negative
  while ``log pi > 0``, so a Q above the discounted return is overestimation either way.
- model-induced value gap (model-based runs): for the same transitions and their stored actions,
  the target critic at the model's mean next state minus the target critic at the true next state
  (next actions from the current policy, one key for both). A positive gap is the value the
  model's errors add to each Bellman target: it compounds through ``1 / (1 - gamma)`` bootstraps.
- model bias by age (model-based runs): the mean error of the model's mean next state per
  observation dimension, over the buffer in ``--age-bins`` consecutive row ranges (oldest first),
  with the dimensions the value gap is most sensitive to (mean |dQ/ds|).
- what the policy does (``--episodes``, walkers): deterministic episodes in the real env, their
  length and how far the body's root moved forward (``qpos[0]``) per episode. A hopper that stands
  still for 1,000 steps collects the alive bonus, a return near 1,000, without moving forward.

Usage: python experiments/critic_bias.py RUN [RUN ...] [--seed 0] [--span 1000] [--episodes 5] [--out FILE]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from ampo_jax import checkpoint, dynamics, envs, rundir, sac
from ampo_jax import config as config_lib
from ampo_jax.trainer import Trainer


def episode_returns(reward, terminated, chained, gamma):
    """Discounted return to the episode's end for each transition of a contiguous span, and whether
    that episode terminates inside the span. ``chained[i]``: transition i + 1 continues i's episode."""
    n = len(reward)
    ret, ends = np.zeros(n), np.zeros(n, bool)
    acc, end = 0.0, False
    for i in range(n - 1, -1, -1):
        if terminated[i]:
            acc, end = 0.0, True
        elif i == n - 1 or not chained[i]:
            acc, end = 0.0, False  # cut by the span's end or a time limit: its tail is unknown
        acc = reward[i] + gamma * acc
        ret[i], ends[i] = acc, end
    return ret, ends


def policy_episodes(env, agent, config, key, episodes: int):
    """Deterministic episodes of ``agent`` in ``env`` (vmapped), each until it ends or reaches the
    eval time limit: (return [N], length [N], forward displacement of qpos[0] [N]). The step that ends
    an episode adds its reward but no displacement (the env has auto-reset its physics by then)."""
    max_steps = config.loop.eval_max_steps

    def body(carry, _):
        states, alive, ret, length, dx = carry
        x0 = states.data.qpos[:, 0]
        states = jax.vmap(env.step)(states, sac.act(agent, states.obs, deterministic=True, config=config.sac))
        done = states.terminated | states.truncated
        ret = ret + jnp.where(alive, states.reward, 0.0)
        dx = dx + jnp.where(alive & ~done, states.data.qpos[:, 0] - x0, 0.0)
        length = length + alive
        return (states, alive & ~done, ret, length, dx), None

    states = jax.vmap(env.reset)(jax.random.split(key, episodes))
    zero = jnp.zeros((episodes,))
    carry = (states, jnp.ones((episodes,), bool), zero, zero, zero)
    _, _, ret, length, dx = jax.jit(lambda c: jax.lax.scan(body, c, None, max_steps)[0])(carry)
    return np.asarray(ret), np.asarray(length), np.asarray(dx)


def min_q(critic_params, obs, act):
    """The twin-critic minimum, as SAC's targets and actor use it."""
    return jnp.min(sac.critic_apply(critic_params, obs, act), axis=0)


def load_seed(run_dir: str, seed: int):
    cfg = config_lib.from_dict(rundir.read_config(run_dir)["config"])
    if not 0 <= seed < cfg.seeds:
        raise SystemExit(f"critic_bias: --seed {seed} is not in this run's seeds 0..{cfg.seeds - 1}")
    env = envs.from_config(cfg)
    trainer = Trainer(cfg, env)
    ckpt = checkpoint.Checkpointer(run_dir)
    epochs = ckpt.latest()
    if epochs is None:
        raise SystemExit(f"critic_bias: {run_dir} has no checkpoint")
    ts = ckpt.restore(epochs, trainer.state_shapes())
    ckpt.close()
    return cfg, env, epochs, jax.tree.map(lambda x: x[seed], ts)


def analyse(run_dir: str, seed: int, span: int, age_bins: int, episodes: int) -> dict:
    cfg, env, epochs, ts = load_seed(run_dir, seed)
    agent, buf = ts.agent, ts.buffer
    n = int(buf.size)
    if int(ts.env_steps) > buf.capacity:  # a full, never-wrapped buffer has ptr 0: count steps instead
        raise SystemExit(f"critic_bias: {run_dir}: the real buffer has wrapped; rows are not in time order")
    d = jax.tree.map(np.asarray, buf.data)
    rows = np.arange(max(n - span, 0), n)
    obs, act, nobs = d.obs[rows], d.act[rows], d.next_obs[rows]
    chained = np.all(d.obs[rows[1:]] == nobs[:-1], axis=1)
    ret, ends = episode_returns(d.reward[rows], d.terminated[rows] > 0, chained, cfg.sac.gamma)
    q = np.asarray(min_q(agent.critic, jnp.asarray(obs), jnp.asarray(act)))
    k_act = jax.random.PRNGKey(seed)
    _, log_pi = sac.sample_action(agent.actor, jnp.asarray(obs), k_act, cfg.sac)
    out = dict(run=run_dir, algo=cfg.algo, env=cfg.env, seed=seed, epochs_done=epochs, real_rows=n,
               span=len(rows), transitions_with_full_return=int(ends.sum()),
               alpha=float(jnp.exp(agent.log_alpha)), mean_log_pi=float(jnp.mean(log_pi)),
               q_mean=float(q[ends].mean()) if ends.any() else float("nan"),
               return_mean=float(ret[ends].mean()) if ends.any() else float("nan"),
               return_max=float(ret[ends].max()) if ends.any() else float("nan"))
    out["q_over_return"] = out["q_mean"] / out["return_mean"]
    if episodes:
        ret, length, dx = policy_episodes(env, agent, cfg, jax.random.PRNGKey(1000 + seed), episodes)
        out.update(policy_return=float(ret.mean()), policy_length=float(length.mean()),
                   policy_forward_m=float(dx.mean()))
    if ts.model is None:
        return out

    model_next, _ = dynamics.predict_mean(ts.model, jnp.asarray(obs), jnp.asarray(act))
    next_act = sac.act(agent, jnp.asarray(nobs), jax.random.fold_in(k_act, 1), config=cfg.sac)
    target_q = lambda s: min_q(agent.target_critic, s, next_act)  # noqa: E731
    gap = np.asarray(target_q(model_next) - target_q(jnp.asarray(nobs)))
    grad = jax.grad(lambda s: jnp.sum(target_q(s)))(jnp.asarray(nobs))
    sensitivity = np.abs(np.asarray(grad)).mean(axis=0)
    out.update(value_gap_mean=float(gap.mean()), value_gap_p10_p50_p90=np.percentile(gap, [10, 50, 90]).tolist(),
               q_sensitivity_per_dim=sensitivity.tolist())
    bias = []
    for part in np.array_split(np.arange(n), age_bins):
        pred, _ = dynamics.predict_mean(ts.model, jnp.asarray(d.obs[part]), jnp.asarray(d.act[part]))
        err = np.asarray(pred) - d.next_obs[part]
        bias.append(dict(rows=[int(part[0]), int(part[-1]) + 1], bias_per_dim=err.mean(axis=0).tolist(),
                         mse=float(np.mean(np.square(err)))))
    out["model_bias_by_age"] = bias
    return out


def report(r: dict) -> str:
    lines = [f"{r['run']} ({r['algo']} on {r['env']}, seed {r['seed']}, after epoch {r['epochs_done']}, "
             f"{r['real_rows']} real rows)",
             f"  critic Q on the last {r['span']} real transitions ({r['transitions_with_full_return']} with a "
             f"complete episode): {r['q_mean']:.1f}; their discounted return: {r['return_mean']:.1f} "
             f"(max {r['return_max']:.1f}); Q / return {r['q_over_return']:.2f}; alpha {r['alpha']:.3f}, "
             f"mean log pi {r['mean_log_pi']:.2f}"]
    if "policy_return" in r:
        lines.append(f"  deterministic policy: return {r['policy_return']:.1f}, {r['policy_length']:.0f} steps, "
                     f"root moved {r['policy_forward_m']:+.2f} m forward per episode")
    if "value_gap_mean" in r:
        top = np.argsort(r["q_sensitivity_per_dim"])[::-1][:3]
        p10, p50, p90 = r["value_gap_p10_p50_p90"]
        lines.append(f"  value gap, target Q at model next state minus at true next state: mean "
                     f"{r['value_gap_mean']:.2f} (p10 {p10:.2f}, median {p50:.2f}, p90 {p90:.2f})")
        for b in r["model_bias_by_age"]:
            worst = int(np.argmax(np.abs(b["bias_per_dim"])))
            lines.append(f"  model on rows {b['rows'][0]}-{b['rows'][1]}: mse {b['mse']:.4f}, largest mean "
                         f"error obs[{worst}] {b['bias_per_dim'][worst]:+.3f}")
        lines.append("  Q most sensitive to obs " + ", ".join(
            f"[{i}] ({r['q_sensitivity_per_dim'][i]:.1f} per unit)" for i in top))
    return "\n".join(lines)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="RUN")
    p.add_argument("--seed", type=int, default=0, help="which of the run's seeds (default: 0)")
    p.add_argument("--span", type=int, default=1000, help="newest real transitions compared (default: 1000)")
    p.add_argument("--age-bins", type=int, default=4, help="row ranges for the model's bias (default: 4)")
    p.add_argument("--episodes", type=int, default=5,
                   help="deterministic episodes in the real env, 0 for none (default: 5)")
    p.add_argument("--out", help="also write the results as JSON")
    args = p.parse_args()
    results = [analyse(r, args.seed, args.span, args.age_bins, args.episodes) for r in args.runs]
    print("\n".join(report(r) for r in results))
    if args.out:
        rundir.write_json(args.out, results)


if __name__ == "__main__":
    main()
