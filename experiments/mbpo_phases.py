"""Seconds per epoch by phase for MBPO or AMPO at a paper preset (default: hopper), one seed, on this device.

A full hopper epoch (1000 real steps x G3 = 20 SAC updates, 4 model trainings, 4 rollouts of F =
100,000 samples) takes many minutes on 2 CPU cores, so each phase is timed alone on a chunk, with the
same public functions the compiled epoch runs (``loop.make_train``'s ``Program``: ``model.train``,
``model.rollout``, ``steps.adapt``, ``steps.env_step``, ``steps.sac_updates``, ``evaluate``), and
extrapolated to one epoch:

- env: ``--env-steps`` real steps (policy action + MJX step + buffer insert) in one ``lax.scan``;
- sac: ``--sac-steps`` real steps' worth of G3 updates on mixed real/model batches (one scan);
- model training: one training on the real data after the initial exploration (random-policy
  data, ``init_steps`` rows), capped at ``--model-passes`` passes: the time per pass (a pass costs
  the same whether early stopping ends the training after it or not; how many passes a training
  takes is data-dependent and is the ``model_passes`` column of a run's metrics.csv);
- rollouts: one F-sample rollout at k = 1 and at k = ``--k`` (per-step cost = their difference);
- eval: ``eval_episodes`` vmapped episodes run for the full ``eval_max_steps`` (a trained policy's
  case; the random policy falls early), the agent's deterministic action;
- adaptation (``--algo`` ampo*, or mbpo's monitoring critic): ``--adapt-steps`` iterations after the
  rollout, extrapolated to G2 iterations per model training (its epoch-0 value; 0 after the stop
  epoch). AMPO's time per epoch over MBPO's is then (MBPO's phases + adaptation) / MBPO's phases.

Each timed call is compiled first (compile time reported apart) and run ``--repeats`` times (the
best is kept). Prints a markdown table and writes JSON with ``--out``.

Usage: python experiments/mbpo_phases.py [--env hopper] [--algo mbpo] [--preset paper] [--out FILE]
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp

from ampo_jax import algorithms, envs, loop
from ampo_jax import config as C
from ampo_jax.bench.harness import call_timed, compile_timed, load

MODEL_BASED = [name for name in algorithms.NAMES if algorithms.get(name).rollouts]  # SAC on model rollouts


def timed(fn, *args, repeats):
    """(compile seconds, best run seconds, output) of jitted ``fn(*args)``."""
    compiled, compile_s = compile_timed(fn, *args)
    runs = [call_timed(lambda: compiled(*args)) for _ in range(repeats)]
    return compile_s, min(s for _, s in runs), runs[-1][0]


def model_rows(program, cfg, ts, args):
    """The model training (on the exploration data: the run's first) and the rollouts at k = 1 and
    k = ``--k``; returns (rows, per extra rollout step s, the state after both)."""
    model, chunks = program.model, algorithms.chunks_per_epoch(cfg)

    def train(ts, key):
        trained, stats, _ = model.train(ts.model, ts.buffer, ts.buffer.size, key)
        return ts.replace(model=trained), stats

    c, s, (ts_trained, stats) = timed(train, ts, jax.random.PRNGKey(1), repeats=args.repeats)
    passes = float(stats["passes"])
    rows = [(f"model training, {int(passes)} passes", c, s, chunks,
             f"{s / passes:.3f} s per pass on {int(ts.buffer.size)} real rows (buffer capacity "
             f"{ts.buffer.capacity}); a pass costs about rows / 256 minibatch steps")]
    ts = ts_trained

    def roll(ts, k, key):  # k is a traced loop count, as in the epoch
        return ts.replace(model_buffer=model.rollout(ts.model, ts.agent, ts.buffer, ts.model_buffer, k, key)[0])

    c1, s1, ts_rolled = timed(roll, ts, jnp.int32(1), jax.random.PRNGKey(2), repeats=args.repeats)
    _, sk, _ = timed(roll, ts, jnp.int32(args.k), jax.random.PRNGKey(2), repeats=args.repeats)
    per_step = max(sk - s1, 0.0) / (args.k - 1)
    k_max = algorithms.max_rollout_length(cfg)
    rows.append((f"rollout, k = 1 (F = {cfg.mbpo.rollout_batch_size})", c1, s1, chunks,
                 f"{per_step:.3f} s per extra model step; at k = {k_max}: {s1 + per_step * (k_max - 1):.2f} s"))
    return rows, per_step, ts_rolled


def adapt_row(program, cfg, ts, window, args):
    """The adaptation phase (or mbpo's monitoring critic): ``--adapt-steps`` iterations, extrapolated
    to G2 per chunk (epoch 0)."""
    g2 = algorithms.adapt_steps(cfg, 0) if algorithms.adapting(cfg, 0) else 0
    adapt = lambda ts, key: program.steps.adapt(ts, jnp.int32(args.adapt_steps), window, key)[:2]  # noqa: E731
    c, s, _ = timed(adapt, ts, jax.random.PRNGKey(5), repeats=args.repeats)
    monitor = algorithms.get(cfg.algo).monitored
    what = "monitoring critic" if monitor else f"{cfg.algo} adaptation"
    return (f"{what}, {args.adapt_steps} of G2 = {g2} iterations", c, s,
            algorithms.chunks_per_epoch(cfg) * g2 / args.adapt_steps,
            f"{s / args.adapt_steps * 1000:.1f} ms per iteration ({cfg.adapt.critic_steps} critic steps"
            f"{'' if monitor else ' + 1 extractor step'}, batch {cfg.adapt.batch_size} per "
            f"member); runs while epoch <= {cfg.adapt.stop_epoch}")


def real_rows(program, cfg, ts, window, args):
    """Env steps, SAC updates and the evaluation."""
    lc, agent, steps = cfg.loop, program.agent, program.steps

    def env_chunk(ts):
        def body(ts, _):
            key, k_act = jax.random.split(ts.key)
            return steps.env_step(ts.replace(key=key), agent.act(ts.agent, ts.env_state.obs, k_act))[0], None
        return jax.lax.scan(body, ts, None, args.env_steps)[0]

    c, s, _ = timed(env_chunk, ts, repeats=args.repeats)
    rows = [(f"env steps ({args.env_steps})", c, s, lc.epoch_length / args.env_steps, "policy act + MJX step + store")]

    def sac_chunk(ts, key):
        def body(agent_state, k):
            return steps.sac_updates(ts.replace(agent=agent_state), window, k)[0], None
        return jax.lax.scan(body, ts.agent, jax.random.split(key, args.sac_steps))[0]

    c, s, _ = timed(sac_chunk, ts, jax.random.PRNGKey(3), repeats=args.repeats)
    updates = args.sac_steps * lc.updates_per_step
    rows.append((f"SAC, {updates} updates (G3 = {lc.updates_per_step})", c, s, lc.epoch_length / args.sac_steps,
                 f"{updates / s:.1f} updates/s"))
    env = envs.from_config(cfg)

    def eval_full(agent_state, key):
        states = jax.vmap(env.reset)(jax.random.split(key, lc.eval_episodes))

        def body(states, _):
            return jax.vmap(env.step)(states, agent.act_deterministic(agent_state, states.obs)), None
        return jax.lax.scan(body, states, None, lc.eval_max_steps)[0].reward

    c, s, _ = timed(eval_full, ts.agent, jax.random.PRNGKey(4), repeats=args.repeats)
    rows.append((f"eval, {lc.eval_episodes} x {lc.eval_max_steps} steps", c, s, 1, "full-length episodes"))
    return rows


def table(cfg, rows, per_step, load_before, explore_s, adapting: bool):
    """The markdown table; (lines, epoch s at k = 1, epoch s at k_max)."""
    lc, k_max = cfg.loop, algorithms.max_rollout_length(cfg)
    total = sum(s * n for _, _, s, n, _ in rows)
    lines = [f"{cfg.algo} {cfg.env}, {cfg.preset} preset, 1 seed, {jax.devices()[0].device_kind}; load before: "
             f"{load_before}; after: {load()}", "",
             "| phase | compile s | s per call | calls per epoch | s per epoch | share | note |",
             "|---|---|---|---|---|---|---|"]
    for name, c, s, n, note in rows:
        lines.append(f"| {name} | {c:.1f} | {s:.3f} | {n:g} | {s * n:.1f} | {s * n / total:.0%} | {note} |")
    lines.append(f"| **epoch at k = 1** | | | | **{total:.1f}** | | initial exploration ({lc.init_steps} "
                 f"steps) took {explore_s:.1f} s incl. compile |")
    at_kmax = total + rows[1][3] * per_step * (k_max - 1)
    lines.append(f"| epoch at k = {k_max} | | | | {at_kmax:.1f} | | |")
    if adapting:
        extra = rows[2][2] * rows[2][3]
        lines.append(f"| epoch at k = 1 without the adaptation phase | | | | {total - extra:.1f} | | "
                     f"with it / without: {total / (total - extra):.2f}x at k = 1, "
                     f"{at_kmax / (at_kmax - extra):.2f}x at k = {k_max} |")
    return lines, total, at_kmax


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="hopper")
    p.add_argument("--algo", default="mbpo", choices=MODEL_BASED)
    p.add_argument("--preset", default="paper")
    p.add_argument("--adapt-steps", type=int, default=20, help="adaptation iterations timed (G2 is extrapolated)")
    p.add_argument("--env-steps", type=int, default=1000)
    p.add_argument("--sac-steps", type=int, default=10, help="real steps whose G3 updates are timed")
    p.add_argument("--k", type=int, default=5, help="the longer rollout timed (per-step cost)")
    p.add_argument("--model-passes", type=int, default=10, help="cap on passes of the timed model training")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--out", default=None)
    args = p.parse_args()

    cfg = C.resolve(args.env, args.algo, args.preset, {"model.max_passes": str(args.model_passes)})
    program = loop.make_train(cfg, envs.from_config(cfg))
    load_before = load()
    ts, explore_s = call_timed(lambda: jax.jit(lambda k: program.explore(program.init(k)))(jax.random.PRNGKey(0)))
    rows, per_step, ts = model_rows(program, cfg, ts, args)
    window = algorithms.model_window(cfg, 1)
    adapting = program.adaptation is not None
    if adapting:
        rows.append(adapt_row(program, cfg, ts, window, args))
    rows += real_rows(program, cfg, ts, window, args)
    lines, total, at_kmax = table(cfg, rows, per_step, load_before, explore_s, adapting)
    print("\n".join(lines))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"rows": [dict(phase=r[0], compile_s=r[1], seconds=r[2], calls_per_epoch=r[3], note=r[4])
                                for r in rows],
                       "epoch_s_k1": total, f"epoch_s_k{algorithms.max_rollout_length(cfg)}": at_kmax,
                       "table": lines}, f, indent=1)


if __name__ == "__main__":
    main()
