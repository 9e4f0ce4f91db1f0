"""``ampo bench``: what a run costs, phase by phase, and how far the compiled pipeline is from eager
code, from hand-written per-step jit code and from the hardware.

Four parts, all measured in one invocation (on a shared machine only ratios measured side by side
mean much; the load is recorded before and after):

1. **Phases** at the paper preset of ``--env`` (default hopper), one seed, AMPO's sizes (SAC 2 x 256
   at batch 256, a 7 x 4 x 200 model ensemble at batch 256, F = 100,000 rollouts, the WGAN-GP
   critic). Each phase's *unit* (a real env step, a SAC update, a model-training minibatch step, a
   rollout step of all F samples, an adaptation iteration) in three modes:

   - ``eager``: the unit under ``jax.disable_jit()``, op by op (a few units);
   - ``per_step``: the unit as one jitted function (its carry donated) called from a Python loop;
   - ``compiled``: the phase as the compiled epoch runs it (``make_train(...).parts``: a ``lax.scan``
     of real steps, ``sac_updates`` scans, ``train_model``'s while loop of passes, the rollout's and
     the adaptation's ``fori_loop``), time per unit.

   FLOPs per unit come from XLA's cost analysis of the per-step program (a loop body is counted once
   by XLA, so the compiled programs cannot say it), giving achieved GFLOP/s, shown as a share of a
   2048 x 2048 float32 matmul chain timed in the same run (the hardware limit for dense math).
2. **Epochs**: one smoke-size AMPO epoch (``--preset smoke`` of the same env, every phase present,
   model trainings fixed at their pass cap so both sides do the same work) compiled, against the same
   units driven from Python one jitted call at a time (the per-step epoch does the compiled epoch's
   work, unit for unit; its results are not used).
3. **Seeds scaling**: that epoch vmapped over 1, 2, 4, 8 seeds (1, 2 with ``--quick``), seconds per
   epoch against one seed, with the process's peak RSS and XLA's own memory figures.
4. **Compile time** of that epoch program cold (an empty persistent cache) and from the persistent
   cache, apart from throughput.

Parts 2 to 4 run in child processes (``python -m ampo_jax.bench WORKER_JSON``) so that each has its
own peak RSS and its own compilation cache. ``run_bench`` writes ``bench.json`` and ``bench.md``.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from ampo_jax import adaptation, config as config_lib, dynamics, envs, loop, sac

PYTORCH_HOPPER = dict(seconds_per_1000_steps=181.5, sac_updates_per_s=130.0, sac_s=154.0,
                      model_training_s_per_call=5.4, rollout_step_s=0.63)  # issue 8, these 2 cores
PHASES = ("env_step", "sac_update", "model_step", "rollout_step", "adapt_iteration")
PHASE_NAMES = dict(env_step="real env step", sac_update="SAC update", model_step="model-training minibatch step",
                   rollout_step="model rollout step", adapt_iteration="adaptation iteration")


class BenchError(ValueError):
    """Bad bench input (one line for the user)."""


# ----------------------------------------------------------------------------------------------
# Measuring
# ----------------------------------------------------------------------------------------------


def load() -> str:
    """The machine's load averages (1, 5, 15 min)."""
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def xla_flops(compiled) -> float:
    """FLOPs of a compiled program by XLA's cost analysis (a loop body counts once)."""
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0]
    return float(ca.get("flops", float("nan"))) if ca else float("nan")


def _ready(tree):
    return jax.block_until_ready(tree)


def _copy(tree):
    return jax.tree.map(jnp.copy, tree)


def matmul_gflops(n: int, chain: int, repeats: int) -> dict:
    """GFLOP/s of ``chain`` dependent [n, n] @ [n, n] float32 matmuls in one jitted program (median)."""
    x = jax.random.normal(jax.random.PRNGKey(0), (n, n)) / np.sqrt(n)
    w = jax.random.normal(jax.random.PRNGKey(1), (n, n)) / np.sqrt(n)

    def f(x, w):
        for _ in range(chain):
            x = x @ w
        return x

    c = jax.jit(f).lower(x, w).compile()
    _ready(c(x, w))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        _ready(c(x, w))
        times.append(time.perf_counter() - t)
    gflop = 2.0 * n**3 * chain / 1e9
    return dict(n=n, chain=chain, gflop=gflop, s=float(np.median(times)), gflops=gflop / float(np.median(times)))


def eager_rate(step: Callable, carry, consts: tuple, n: int) -> tuple[float | None, Any]:
    """Seconds per unit of ``step(carry, i, *consts)`` op by op (one warm-up unit first, since each
    primitive compiles on its first eager use: 40 s for a hopper env step here); None if ``n`` is 0."""
    if n == 0:
        return None, carry
    with jax.disable_jit():
        carry = _ready(step(carry, jnp.int32(0), *consts))
        t = time.perf_counter()
        for i in range(1, n + 1):
            carry = step(carry, jnp.int32(i), *consts)
        _ready(carry)
    return (time.perf_counter() - t) / n, carry


def per_step_rate(step: Callable, carry, consts: tuple, n: int) -> tuple[float, float, float, Any]:
    """(compile s, seconds per unit, FLOPs per unit, carry) of ``step`` jitted, its carry donated (a
    copy of it: the caller's arrays stay valid), called ``n`` times from Python after one warm-up call."""
    t = time.perf_counter()
    compiled = jax.jit(step, donate_argnums=0).lower(carry, jnp.int32(0), *consts).compile()
    compile_s = time.perf_counter() - t
    carry = _ready(compiled(_copy(carry), jnp.int32(0), *consts))  # donated: must alias nothing
    t = time.perf_counter()
    for i in range(1, n + 1):
        carry = compiled(carry, jnp.int32(i), *consts)
    _ready(carry)
    return compile_s, (time.perf_counter() - t) / n, xla_flops(compiled), carry


def compiled_rate(fn: Callable, carry, consts: tuple, units: int, repeats: int) -> tuple[float, float, Any]:
    """(compile s, seconds per unit, carry) of ``fn(carry, *consts) -> carry`` doing ``units`` units in
    one program, its carry donated: the best of ``repeats`` calls after one warm-up call."""
    t = time.perf_counter()
    compiled = jax.jit(fn, donate_argnums=0).lower(carry, *consts).compile()
    compile_s = time.perf_counter() - t
    carry = _ready(compiled(_copy(carry), *consts))  # donated: must alias nothing
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        carry = _ready(compiled(carry, *consts))
        best = min(best, time.perf_counter() - t)
    return compile_s, best / units, carry


# ----------------------------------------------------------------------------------------------
# Part 1: phases
# ----------------------------------------------------------------------------------------------

# Units per mode (eager, per-step, compiled) and passes of the timed whole model training. --quick
# leaves eager out: its op-by-op warm-up alone (every primitive compiles on first use) takes minutes.
QUICK_COUNTS = dict(
    env_step=(0, 100, 500), sac_update=(0, 40, 100), model_step=(0, 20, 32), rollout_step=(0, 2, 2),
    adapt_iteration=(0, 3, 4), model_passes=1)
FULL_COUNTS = dict(
    env_step=(3, 1000, 5000), sac_update=(3, 500, 2000), model_step=(3, 200, 320), rollout_step=(2, 10, 10),
    adapt_iteration=(2, 20, 40), model_passes=5)


def make_units(cfg: config_lib.Config, parts: dict, window) -> dict:
    """The bench's units, each ``unit(carry, i, *consts) -> carry`` (``i``: the unit's index, which
    the unit folds into its key where it draws), shared by the phase timings and the per-step epoch.
    They call the epoch's own functions (``make_train(...).parts``, ``dynamics.minibatch_step``,
    ``adaptation.make_iteration``)."""
    sc, dc, ac = cfg.sac, cfg.model, cfg.adapt
    variant = adaptation.VARIANTS[cfg.algo] if cfg.adaptation_phase else None

    def env_step(ts, i):
        key, k_act = jax.random.split(ts.key)
        action = sac.act(ts.agent, ts.env_state.obs, k_act, config=sc)
        return parts["env_step"](ts.replace(key=key), action)[0]

    def sac_update(ts, i):
        k_sample, k_update = jax.random.split(jax.random.fold_in(ts.key, i))
        agent, _ = sac.update(ts.agent, parts["sac_batch"](ts, window, k_sample), k_update, sc)
        return ts.replace(agent=agent)

    def model_step(c, b, x, y, rows, n_train):  # c = (params, opt_state); b: the minibatch of the pass
        return dynamics.minibatch_step(*c, x, y, rows, b, n_train, dc)[:2]

    def rollout_step(c, i, ts):  # c: the rollout carry (parts["rollout_start"]), model buffer included
        return parts["rollout_step"](ts, c)

    def adapt_iteration(c, i, ts, key):  # c: make_iteration's carry
        it = adaptation.make_iteration(ts.model.params, *parts["adapt_samplers"](ts, window), key, ac, variant)
        return it(i, c)

    return dict(env_step=env_step, sac_update=sac_update, model_step=model_step, rollout_step=rollout_step,
                adapt_iteration=adapt_iteration)


def phase_config(env_name: str) -> config_lib.Config:
    """The paper preset of ``env_name`` for AMPO (every phase present), one seed."""
    return config_lib.resolve(env_name, "ampo", "paper", {}, seeds=1)


def bench_phases(env_name: str, quick: bool, repeats: int, log: Callable[[str], None]) -> dict:
    counts = QUICK_COUNTS if quick else FULL_COUNTS
    cfg = phase_config(env_name)
    env = envs.make(env_name)
    sc, dc, ac = cfg.sac, cfg.model, cfg.adapt
    prog = loop.make_train(cfg, env)
    parts = prog.parts
    t = time.perf_counter()
    ts = _ready(jax.jit(lambda k: prog.explore(prog.init(k)))(jax.random.PRNGKey(0)))
    log(f"phases: {env_name} paper preset, {cfg.loop.init_steps} exploration steps in {time.perf_counter() - t:.1f} s "
        "(incl. compile)")
    window = loop.model_window(cfg, 1)
    units = make_units(cfg, parts, window)
    out = {}
    clock = [time.perf_counter()]

    def record(name, eager_s, ps_compile, ps_s, flops, c_compile, c_s, note):
        eager = eager_s is not None
        row = dict(eager_s=eager_s, per_step_s=ps_s, compiled_s=c_s, per_step_compile_s=ps_compile,
                   compiled_compile_s=c_compile, flops=flops, note=note,
                   eager_units_per_s=1 / eager_s if eager else None, per_step_units_per_s=1 / ps_s,
                   compiled_units_per_s=1 / c_s, compiled_over_per_step=ps_s / c_s,
                   compiled_over_eager=eager_s / c_s if eager else None,
                   compiled_gflops=flops / c_s / 1e9, per_step_gflops=flops / ps_s / 1e9,
                   wall_s=time.perf_counter() - clock[0])
        clock[0] = time.perf_counter()
        out[name] = row
        vs_eager = f", {row['compiled_over_eager']:.0f}x eager" if eager else ""
        log(f"  {PHASE_NAMES[name]}: eager {_fmt_s(eager_s)}, per-step jit {_fmt_s(ps_s)}, compiled "
            f"{_fmt_s(c_s)} per unit ({row['compiled_over_per_step']:.2f}x per-step{vs_eager}); {flops / 1e6:.1f} MFLOP, {row['compiled_gflops']:.1f} GFLOP/s; "
            f"{row['wall_s']:.0f} s")

    # -- model-training minibatch step (first: it trains on the exploration data, as a run's first
    # training does) --------------------------------------------------------------------------------
    n_e, n_p, n_c = counts["model_step"]
    passes = counts["model_passes"]
    rows = int(ts.buffer.size)
    n_hold = min(int(rows * dc.holdout_ratio), dc.max_holdout)
    n_train = rows - n_hold
    per_pass = -(-n_train // dc.batch_size)
    d = ts.buffer.data
    x = dynamics.normalize(ts.model.normalizer, dynamics.model_inputs(d.obs, d.act))
    y = dynamics.model_targets(d.obs, d.reward, d.next_obs)
    order = dynamics.bootstrap_indices(jax.random.PRNGKey(5), dc.ensemble_size, x.shape[0], jnp.int32(n_train))

    def model_unit(c, i, x, y, order):
        return units["model_step"](c, i % per_pass, x, y, order, jnp.int32(n_train))

    def model_phase(c, x, y, order):  # the loop train runs inside each pass
        return jax.lax.fori_loop(0, n_c, lambda i, c: model_unit(c, i, x, y, order), c)

    carry = (ts.model.params, ts.model.opt_state)
    c_compile, c_s, carry = compiled_rate(model_phase, carry, (x, y, order), n_c, repeats)
    ps_compile, ps_s, flops, carry = per_step_rate(model_unit, carry, (x, y, order), n_p)
    eager_s, carry = eager_rate(model_unit, carry, (x, y, order), n_e)
    ts = ts.replace(model=ts.model.replace(params=carry[0], opt_state=carry[1]))
    # a whole training as the epoch runs it, at exactly ``passes`` passes: shuffles and holdout checks too
    fixed = config_lib.resolve(env_name, "ampo", "paper",
                               {"model.max_passes": str(passes), "model.patience": str(passes)}, seeds=1)
    train_model = loop.make_train(fixed, env).parts["train_model"]
    t_compile, t_pass, ts = compiled_rate(lambda ts: train_model(ts, jax.random.PRNGKey(4))[0], ts, (), passes,
                                          repeats)
    record("model_step", eager_s, ps_compile, ps_s, flops, c_compile, c_s,
           f"{dc.ensemble_size} members x batch {dc.batch_size}, 4 x {dc.hidden_sizes[0]} swish + Gaussian NLL, Adam; "
           f"a whole training pass on {rows:,} rows ({per_pass} steps, the shuffle and the holdout check) takes "
           f"{t_pass:.3f} s, {t_pass / (per_pass * c_s):.2f}x its steps")
    out["model_step"].update(steps_per_pass=per_pass, training_pass_s=t_pass, training_compile_s=t_compile,
                             rows=rows)

    # -- rollout step at batch F (first: it fills the model pool that SAC and adaptation sample) -----
    n_e, n_p, n_c = counts["rollout_step"]

    rollout_unit = units["rollout_step"]

    def rollout_phase(ts, k):
        return parts["rollout"](ts, k, jax.random.PRNGKey(2))[0]

    c_compile, c_s, ts = compiled_rate(rollout_phase, ts, (jnp.int32(n_c),), n_c, repeats)
    carry = parts["rollout_start"](ts, jax.random.PRNGKey(3))  # holds the model buffer, donated
    static = ts.replace(model_buffer=None)  # what a rollout step reads
    ps_compile, ps_s, flops, carry = per_step_rate(rollout_unit, carry, (static,), n_p)
    eager_s, carry = eager_rate(rollout_unit, carry, (static,), n_e)
    ts = static.replace(model_buffer=carry[2])
    F = cfg.mbpo.rollout_batch_size
    members = _rollout_members_per_sample(ts, env, cfg)
    record("rollout_step", eager_s, ps_compile, ps_s, flops, c_compile, c_s,
           f"F = {F:,} samples: policy, one elite per sample ({members['step_member_passes']:.2f} "
           f"member-forwards per sample by XLA's count; {members['all_members_passes']:.2f} when every member "
           f"runs), termination, masked store")
    out["rollout_step"]["members"] = members

    # -- real env step: policy action, MJX step, store --------------------------------------------
    n_e, n_p, n_c = counts["env_step"]

    env_unit = units["env_step"]

    def env_phase(ts):
        return jax.lax.scan(lambda ts, i: (env_unit(ts, i), None), ts, jnp.arange(n_c))[0]

    c_compile, c_s, ts = compiled_rate(env_phase, ts, (), n_c, repeats)
    ps_compile, ps_s, flops, ts = per_step_rate(env_unit, ts, (), n_p)
    eager_s, ts = eager_rate(env_unit, ts, (), n_e)
    record("env_step", eager_s, ps_compile, ps_s, flops, c_compile, c_s,
           "policy action, MJX step (tuned solver), buffer insert; one env, as in a seed's epoch")

    # -- SAC update on a mixed real/model batch ----------------------------------------------------
    n_e, n_p, n_c = counts["sac_update"]
    g3 = cfg.loop.updates_per_step
    real_steps = max(1, n_c // g3)

    sac_unit = units["sac_update"]

    def sac_phase(ts):
        def body(agent, k):
            return parts["sac_updates"](ts.replace(agent=agent), window, k)[0], None
        return ts.replace(agent=jax.lax.scan(body, ts.agent, jax.random.split(ts.key, real_steps))[0])

    c_compile, c_s, ts = compiled_rate(sac_phase, ts, (), real_steps * g3, repeats)
    ps_compile, ps_s, flops, ts = per_step_rate(sac_unit, ts, (), n_p)
    eager_s, ts = eager_rate(sac_unit, ts, (), n_e)
    record("sac_update", eager_s, ps_compile, ps_s, flops, c_compile, c_s,
           f"batch {sc.batch_size} ({loop.real_batch_size(cfg)} real + model), 2 x {sc.hidden_sizes[0]} MLPs, twin "
           f"critics; compiled = the epoch's G3 = {g3} scans")
    out["sac_update"]["analytic_matmul_flops"] = sac.flops_per_update(env.spec.obs_dim, env.spec.act_dim, sc)

    # -- adaptation iteration (5 critic steps + 1 extractor step) ---------------------------------
    n_e, n_p, n_c = counts["adapt_iteration"]
    key = jax.random.PRNGKey(6)

    adapt_unit = units["adapt_iteration"]

    def adapt_phase(ts):
        return parts["adapt"](ts, jnp.int32(n_c), window, key)[0]

    c_compile, c_s, ts = compiled_rate(adapt_phase, ts, (), n_c, repeats)
    nan = jnp.full((), jnp.nan)
    feats = ts.model.params.features
    carry = (ts.adapt, feats, feats, nan, nan, nan)
    ps_compile, ps_s, flops, carry = per_step_rate(adapt_unit, carry, (ts, key), n_p)
    eager_s, carry = eager_rate(adapt_unit, carry, (ts, key), n_e)
    record("adapt_iteration", eager_s, ps_compile, ps_s, flops, c_compile, c_s,
           f"{ac.critic_steps} WGAN-GP critic steps + 1 extractor step, {dc.ensemble_size} members x batch "
           f"{ac.batch_size}; compiled = adapt's loop of {n_c} (its closing MMD check included)")

    return dict(env=env_name, config=f"{env_name} ampo paper preset, 1 seed", rows_for_model=rows,
                phases=out, paper_epoch=paper_epoch(cfg, out))


def _rollout_members_per_sample(ts, env, cfg) -> dict:
    """How many member forward passes one rollout sample costs, by XLA's FLOP count of the model step
    (``dynamics.step``, one elite per sample) and of the reference code's all-members step, over an
    analytic one-member forward (2 x in x out per layer, mean and log-variance heads)."""
    F, dc = cfg.mbpo.rollout_batch_size, cfg.model
    obs = jnp.zeros((F, env.spec.obs_dim))
    act = jnp.zeros((F, env.spec.act_dim))
    key = jax.random.PRNGKey(0)
    sizes = [env.spec.obs_dim + env.spec.act_dim, *dc.hidden_sizes, 2 * (1 + env.spec.obs_dim)]
    one = sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:]))
    step = xla_flops(jax.jit(dynamics.step).lower(ts.model, obs, act, key).compile())
    every = xla_flops(jax.jit(dynamics.step_all_members).lower(ts.model, obs, act, key).compile())
    return dict(analytic_member_flops=one, step_flops_per_sample=step / F, all_members_flops_per_sample=every / F,
                step_member_passes=step / F / one, all_members_passes=every / F / one,
                ensemble_size=dc.ensemble_size)


def paper_epoch(cfg: config_lib.Config, phases: dict) -> dict:
    """A paper-preset epoch at k = 1 from the compiled per-unit times: G3 x epoch_length SAC updates,
    epoch_length env steps, one rollout step per chunk, and AMPO's G2 adaptation iterations per chunk
    while it adapts. Model training is given per pass only: how many passes a training takes is
    data-dependent."""
    lc = cfg.loop
    chunks = loop.chunks_per_epoch(cfg)
    sac_s = lc.epoch_length * lc.updates_per_step * phases["sac_update"]["compiled_s"]
    env_s = lc.epoch_length * phases["env_step"]["compiled_s"]
    roll_s = chunks * phases["rollout_step"]["compiled_s"]
    g2 = int(loop.schedule_value(cfg.adapt.schedule, 0))
    adapt_s = chunks * g2 * phases["adapt_iteration"]["compiled_s"]
    model_pass_s = phases["model_step"]["training_pass_s"]
    return dict(epoch_length=lc.epoch_length, updates_per_step=lc.updates_per_step, chunks=chunks, sac_s=sac_s,
                env_s=env_s, rollout_s=roll_s, adapt_s_epoch0=adapt_s, g2=g2,
                mbpo_without_model_training_s=sac_s + env_s + roll_s, model_pass_s=model_pass_s)


# ----------------------------------------------------------------------------------------------
# Parts 2-4: the epoch program, in child processes
# ----------------------------------------------------------------------------------------------


def epoch_config(env_name: str, seeds: int) -> config_lib.Config:
    """The smoke-size AMPO epoch; model trainings run exactly their pass cap (patience = cap), so every
    seed and both drivers do the same work."""
    cap = config_lib.SMOKE_MODEL_BASED["model"]["max_passes"]
    return config_lib.resolve(env_name, "ampo", "smoke", {"model.patience": str(cap)}, seeds=seeds)


def per_step_epoch(cfg: config_lib.Config, env, ts, epoch_index: int) -> dict:
    """The compiled epoch's work driven from Python, each unit one jitted call (carries donated):
    per chunk a model training (setup, then passes x minibatch steps and a holdout check per pass), the
    rollout steps, the adaptation iterations (while the epoch adapts), then the real steps (env step
    and G3 SAC updates each); then the evaluation episodes step by step. Same counts as the compiled
    epoch; the results are not used. Returns seconds (after a warm-up epoch that compiles every unit)."""
    prog = loop.make_train(cfg, env)
    parts = prog.parts
    sc, dc, ac, lc, mc = cfg.sac, cfg.model, cfg.adapt, cfg.loop, cfg.mbpo
    k = int(loop.schedule_value(mc.rollout_schedule, epoch_index))
    window = loop.model_window(cfg, k)
    g2 = int(loop.schedule_value(ac.schedule, epoch_index)) if epoch_index <= ac.stop_epoch else 0
    chunks = loop.chunks_per_epoch(cfg)
    chunk_len = lc.epoch_length // chunks

    @jax.jit
    def model_setup(ts, key, size):  # the compiled epoch's trainings see the same fill level (real_rows)
        d = ts.buffer.data
        n_hold = jnp.minimum((size * dc.holdout_ratio).astype(jnp.int32), dc.max_holdout)
        x = dynamics.normalize(ts.model.normalizer, dynamics.model_inputs(d.obs, d.act))
        y = dynamics.model_targets(d.obs, d.reward, d.next_obs)
        n_train = size - n_hold
        rows = dynamics.bootstrap_indices(key, dc.ensemble_size, x.shape[0], n_train)
        return x, y, rows, n_train, n_hold

    @jax.jit
    def holdout(params, x, y, n_hold):
        H = min(dc.max_holdout, x.shape[0])
        return dynamics._holdout_mse(params, x[:H], y[:H], n_hold)

    step = {name: jax.jit(unit, donate_argnums=0) for name, unit in make_units(cfg, parts, window).items()}

    @jax.jit
    def eval_start(key):
        return jax.vmap(env.reset)(jax.random.split(key, lc.eval_episodes))

    @jax.jit
    def eval_step(agent, states, alive):
        states = jax.vmap(env.step)(states, sac.act(agent, states.obs, deterministic=True, config=sc))
        return states, alive & ~(states.terminated | states.truncated)

    def run(ts):
        key = jax.random.PRNGKey(1)
        for chunk in range(chunks):
            size = loop.real_rows(cfg, epoch_index, chunk * chunk_len)
            x, y, rows, n_train, n_hold = model_setup(ts, key, size)
            num_batches = int(-(-int(n_train) // dc.batch_size))
            c = (ts.model.params, ts.model.opt_state)
            for _ in range(dc.max_passes):  # patience = max_passes: every training runs its cap
                for b in range(num_batches):
                    c = step["model_step"](c, jnp.int32(b), x, y, rows, n_train)
                holdout(c[0], x, y, n_hold).block_until_ready()  # the host decides whether to stop
            ts = ts.replace(model=ts.model.replace(params=c[0], opt_state=c[1]))
            rc = _copy(parts["rollout_start"](ts, key))  # donated: must alias nothing
            static = ts.replace(model_buffer=None)
            for i in range(k):
                rc = step["rollout_step"](rc, jnp.int32(i), static)
            ts = ts.replace(model_buffer=rc[2])
            if g2:
                nan = jnp.full((), jnp.nan)
                feats = ts.model.params.features
                c = _copy((ts.adapt, feats, feats, nan, nan, nan))  # donated: must alias nothing
                for i in range(g2):
                    c = step["adapt_iteration"](c, jnp.int32(i), ts, key)
                ts = ts.replace(adapt=c[0], model=ts.model.replace(params=ts.model.params.replace(features=c[2])))
            for t in range(chunk_len):
                ts = step["env_step"](ts, jnp.int32(t))
                for i in range(lc.updates_per_step):
                    ts = step["sac_update"](ts, jnp.int32(i))
        states, alive = eval_start(key), jnp.ones((lc.eval_episodes,), bool)
        for _ in range(lc.eval_max_steps):
            states, alive = eval_step(ts.agent, states, alive)
            if not bool(jnp.any(alive)):
                break
        return _ready(ts)

    t = time.perf_counter()
    ts = run(ts)  # compiles every unit
    first = time.perf_counter() - t
    t = time.perf_counter()
    run(ts)
    return dict(seconds=time.perf_counter() - t, first_with_compiles_s=first, k=k, g2=g2, chunks=chunks,
                model_passes=dc.max_passes)


def worker(spec: dict) -> dict:
    """One child process: compile the vmapped epoch of ``spec['seeds']`` seeds (timed), run it
    ``spec['repeats']`` times (epoch index 0: every phase, adaptation included), optionally the
    per-step epoch of the same config (one seed)."""
    cfg = epoch_config(spec["env"], spec["seeds"])
    env = envs.make(cfg.env)
    trainer = loop.Trainer(cfg, env)
    t = time.perf_counter()
    ts = _ready(trainer.start())
    start_s = time.perf_counter() - t
    index = np.int32(0)
    t = time.perf_counter()
    lowered = trainer.epoch.lower(ts, index)
    lower_s = time.perf_counter() - t
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t - lower_s
    cached = {}
    if spec.get("cached_compile"):  # the same program again: now a persistent-cache read
        t = time.perf_counter()
        lowered = trainer.epoch.lower(ts, index)
        cached["lower_s"] = time.perf_counter() - t
        lowered.compile()
        cached["compile_s"] = time.perf_counter() - t - cached["lower_s"]
    mem = compiled.memory_analysis()
    xla_mem = {}
    if mem is not None:
        for name in ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes",
                     "alias_size_in_bytes", "generated_code_size_in_bytes"):
            xla_mem[name] = int(getattr(mem, name, 0))
    compile_peak = peak_rss()
    reset = reset_peak_rss()  # from here VmHWM is the peak of running the epochs (compiling took more)
    ts, _ = _ready(compiled(ts, index))  # warm-up
    times = []
    for _ in range(spec["repeats"]):
        t = time.perf_counter()
        ts, _ = _ready(compiled(ts, index))
        times.append(time.perf_counter() - t)
    result = dict(seeds=spec["seeds"], lower_s=lower_s, compile_s=compile_s, cached=cached, start_s=start_s,
                  epoch_s=float(np.median(times)), epoch_s_all=times, xla_memory=xla_mem,
                  state_bytes=loop._nbytes(ts), peak_rss_bytes=peak_rss() if reset else None,
                  peak_rss_with_compile_bytes=max(compile_peak, peak_rss()))
    device = jax.devices()[0]
    if device.platform != "cpu":
        result["device_peak_bytes"] = int((device.memory_stats() or {}).get("peak_bytes_in_use", 0))
    if spec.get("per_step"):
        one = jax.tree.map(lambda x: x[0], ts)
        result["per_step_epoch"] = per_step_epoch(cfg, env, one, 0)
    return result


def peak_rss() -> int:
    """This process's peak resident memory in bytes (VmHWM: unlike ``ru_maxrss``, it starts afresh at
    exec, so a child does not report its parent's peak)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def reset_peak_rss() -> bool:
    """Start this process's VmHWM afresh (Linux: ``5`` into /proc/self/clear_refs); False if unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _run_worker(spec: dict, cache_dir: str, log: Callable[[str], None]) -> dict:
    env = dict(os.environ, AMPO_JAX_CACHE_DIR=cache_dir)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    proc = subprocess.run([sys.executable, "-m", "ampo_jax.bench", json.dumps(spec)], env=env,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1:] or ["(no output)"]
        raise RuntimeError(f"bench worker {spec} failed (exit {proc.returncode}): {tail[0]}")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    log(f"  {spec['seeds']} seed(s): compile {result['compile_s']:.1f} s, epoch {result['epoch_s']:.3f} s, "
        f"peak RSS {_fmt_mib(result['peak_rss_bytes'])} running, {_fmt_mib(result['peak_rss_with_compile_bytes'])} "
        "with the compile")
    return result


def bench_epochs(env_name: str, seeds_list: tuple, repeats: int, log: Callable[[str], None]) -> dict:
    cache = tempfile.mkdtemp(prefix="ampo_bench_cache_")
    try:
        log(f"epochs: {env_name} smoke-size AMPO epoch; compile from an empty cache, then from the cache")
        cold = _run_worker(dict(env=env_name, seeds=1, repeats=repeats, per_step=True), cache, log)
        warm = _run_worker(dict(env=env_name, seeds=1, repeats=repeats), cache, log)
        log("seeds scaling")
        scaling = [warm] + [_run_worker(dict(env=env_name, seeds=n, repeats=repeats), cache, log)
                            for n in seeds_list if n != 1]
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    ps = cold.pop("per_step_epoch")
    base = warm["epoch_s"]
    for r in scaling:
        r["epoch_over_one_seed"] = r["epoch_s"] / base
        r["per_seed_s"] = r["epoch_s"] / r["seeds"]
    return dict(config=f"{env_name} ampo smoke preset, model trainings at their {ps['model_passes']}-pass cap",
                lower_s=cold["lower_s"], compile_cold_s=cold["compile_s"], compile_cached_s=warm["compile_s"],
                lower_cached_run_s=warm["lower_s"],
                compiled_epoch_s=cold["epoch_s"], per_step_epoch_s=ps["seconds"],
                per_step_first_epoch_s=ps["first_with_compiles_s"],
                compiled_over_per_step=ps["seconds"] / cold["epoch_s"], per_step_detail=ps,
                seeds=scaling)


# ----------------------------------------------------------------------------------------------
# The report
# ----------------------------------------------------------------------------------------------


def machine_info() -> dict:
    from ampo_jax import run

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        if names:
            cpu = names[0]
    except OSError:
        pass
    return dict(date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                cpu=cpu, cpu_count=os.cpu_count(), platform=platform.platform(), device=run.device_info(),
                versions=run.versions(), xla_flags=os.environ.get("XLA_FLAGS", ""))


def targets(result: dict) -> list[dict]:
    """The issue's targets, each with the measured value and whether it is met."""
    ph, ep = result["phases"]["phases"], result["epochs"]
    limit = result["matmul"]["large"]["gflops"]
    four = [r for r in ep["seeds"] if r["seeds"] == 4]
    rows = [
        dict(target="SAC phase >= 60% of the large-matmul GFLOP/s",
             value=f"{ph['sac_update']['compiled_gflops'] / limit:.0%}",
             met=ph["sac_update"]["compiled_gflops"] >= 0.6 * limit),
        dict(target="rollout computes one ensemble member per sample",
             value=f"{ph['rollout_step']['members']['step_member_passes']:.2f} member-forwards per sample "
                   f"(all members: {ph['rollout_step']['members']['all_members_passes']:.2f})",
             met=ph["rollout_step"]["members"]["step_member_passes"] < 1.5),
        dict(target="compiled >= 3x per-step jit: env step", value=f"{ph['env_step']['compiled_over_per_step']:.1f}x",
             met=ph["env_step"]["compiled_over_per_step"] >= 3),
        dict(target="compiled >= 3x per-step jit: rollout step",
             value=f"{ph['rollout_step']['compiled_over_per_step']:.2f}x",
             met=ph["rollout_step"]["compiled_over_per_step"] >= 3),
        dict(target="compiled epoch faster than the per-step-jit epoch",
             value=f"{ep['compiled_over_per_step']:.1f}x", met=ep["compiled_over_per_step"] > 1),
    ]
    if four:
        rows.append(dict(target="4 vmapped seeds <= 4x one seed", value=f"{four[0]['epoch_over_one_seed']:.2f}x",
                         met=four[0]["epoch_over_one_seed"] <= 4))
    return rows


def markdown(result: dict) -> str:
    m, ph = result["machine"], result["phases"]
    limit = result["matmul"]["large"]["gflops"]
    lines = [f"# ampo bench{' --quick' if result['quick'] else ''}", "",
             f"{m['date']}; JAX device {m['device']['device_kind']} ({m['device']['platform']}); CPU {m['cpu']}, "
             f"{m['cpu_count']} cores; jax {m['versions']['jax']}, mujoco {m['versions']['mujoco']}, "
             f"python {m['versions']['python']}. Load average before: {result['load_before']}; after: "
             f"{result['load_after']}. Took {result['wall_s']:.0f} s.", "",
             f"Hardware limit: a {result['matmul']['large']['n']}-wide float32 matmul chain ran at "
             f"**{limit:.1f} GFLOP/s** ({result['matmul']['small']['n']}-wide: "
             f"{result['matmul']['small']['gflops']:.1f} GFLOP/s).", "",
             f"## Phases ({ph['config']}): time per unit", "",
             "| phase | eager | per-step jit | compiled | compiled / per-step | compiled / eager | MFLOP per unit "
             "| compiled GFLOP/s | share of matmul limit | compile s (per-step, compiled) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name in PHASES:
        r = ph["phases"][name]
        lines.append(
            f"| {PHASE_NAMES[name]} | {_fmt_s(r['eager_s'])} | {_fmt_s(r['per_step_s'])} | {_fmt_s(r['compiled_s'])} "
            f"| {r['compiled_over_per_step']:.2f}x | {_fmt_x(r['compiled_over_eager'])} | {r['flops'] / 1e6:.1f} "
            f"| {r['compiled_gflops']:.1f} | {r['compiled_gflops'] / limit:.0%} "
            f"| {r['per_step_compile_s']:.1f}, {r['compiled_compile_s']:.1f} |")
    lines += [""] + [f"- {PHASE_NAMES[n]}: {ph['phases'][n]['note']}" for n in PHASES]
    e = ph["paper_epoch"]
    pt = PYTORCH_HOPPER
    lines += ["", f"## A paper-preset {ph['env']} epoch from these numbers (k = 1)", "",
              f"- SAC: {e['epoch_length']} x G3 {e['updates_per_step']} updates = {e['sac_s']:.1f} s "
              f"({1 / ph['phases']['sac_update']['compiled_s']:.1f} updates/s)",
              f"- env steps: {e['env_s']:.2f} s; rollouts ({e['chunks']} x one step of F): {e['rollout_s']:.2f} s",
              f"- MBPO's epoch without model training: **{e['mbpo_without_model_training_s']:.1f} s**; model training "
              f"{e['model_pass_s']:.2f} s per pass on {ph['rows_for_model']:,} rows, passes per training are "
              "data-dependent",
              f"- AMPO adds {e['g2']} adaptation iterations per chunk while it adapts: {e['adapt_s_epoch0']:.1f} s",
              f"- For scale, a PyTorch MBPO on 2 CPU cores (hopper, G3 20, F 100,000, k 1): {pt['seconds_per_1000_steps']} s "
              f"per 1000 steps, of which SAC {pt['sac_s']:.0f} s ({pt['sac_updates_per_s']:.0f} updates/s), model "
              f"training {pt['model_training_s_per_call']} s per call, a rollout step {pt['rollout_step_s']} s"]
    ep = result["epochs"]
    lines += ["", f"## Epochs ({ep['config']})", "",
              f"- compiled epoch (1 seed): {ep['compiled_epoch_s']:.3f} s; the same work as per-step jitted calls: "
              f"{ep['per_step_epoch_s']:.3f} s: **compiled {ep['compiled_over_per_step']:.1f}x faster**",
              f"- epoch program: tracing and lowering {ep['lower_s']:.1f} s (done by every run: not cached), then "
              f"the XLA compile **cold {ep['compile_cold_s']:.1f} s, from the persistent cache "
              f"{ep['compile_cached_s']:.2f} s**; the per-step epoch's first call, its units compiling: "
              f"{ep['per_step_first_epoch_s']:.1f} s", "",
              "| seeds | s per epoch | vs 1 seed | s per seed | compile s | peak RSS running | peak RSS with the compile "
              "| XLA temp MiB | state MiB |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in ep["seeds"]:
        lines.append(f"| {r['seeds']} | {r['epoch_s']:.3f} | {r['epoch_over_one_seed']:.2f}x | {r['per_seed_s']:.3f} "
                     f"| {r['compile_s']:.1f} | {_fmt_mib(r['peak_rss_bytes'])} "
                     f"| {_fmt_mib(r['peak_rss_with_compile_bytes'])} "
                     f"| {r['xla_memory'].get('temp_size_in_bytes', 0) / 2**20:.1f} | {r['state_bytes'] / 2**20:.1f} |")
    lines.append("")
    lines.append("Each row is its own process. Compile: the 1-seed row reads the persistent cache the cold run "
                 "wrote; the others compile cold (each seed count is its own program). Peak RSS running: the "
                 "process's peak while it runs the epochs (reset after the compile, so it still holds what the "
                 "compile left allocated); with the compile: over the whole process. XLA temp: the epoch "
                 "program's scratch memory by XLA's memory analysis; state: the training state of all seeds.")
    lines += ["", "## Targets", "", "| target | measured | met |", "|---|---|---|"]
    lines += [f"| {t['target']} | {t['value']} | {'yes' if t['met'] else 'no'} |" for t in result["targets"]]
    return "\n".join(lines) + "\n"


def _fmt_mib(n: int | None) -> str:
    return "n/a" if n is None else f"{n / 2**20:.0f} MiB"


def _fmt_x(ratio: float | None) -> str:
    return "not run" if ratio is None else f"{ratio:.0f}x"


def _fmt_s(s: float | None) -> str:
    if s is None:
        return "not run"
    return f"{s:.2f} s" if s >= 1 else f"{s * 1e3:.2f} ms" if s >= 1e-3 else f"{s * 1e6:.0f} us"


def check_out_dir(out_dir: str, overwrite: bool) -> None:
    for name in ("bench.json", "bench.md"):
        path = os.path.join(out_dir, name)
        if os.path.exists(path) and not overwrite:
            raise BenchError(f"{path} exists; pass --overwrite to replace it, or another --out")
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise BenchError(f"--out {out_dir} is a file, not a folder")


def run_bench(out_dir: str, quick: bool = False, env_name: str = "hopper", epoch_env: str | None = None,
              overwrite: bool = False, log: Callable[[str], None] = print) -> dict:
    """Measure everything and write ``out_dir/bench.json`` and ``bench.md`` (each written to a temporary
    file and renamed, so an interrupted bench leaves no half-written file)."""
    if env_name not in envs.ENV_NAMES:
        raise BenchError(f"unknown env {env_name!r}; valid: {', '.join(envs.ENV_NAMES)}")
    epoch_env = epoch_env or ("inverted_pendulum" if quick else env_name)
    if epoch_env not in envs.ENV_NAMES:
        raise BenchError(f"unknown env {epoch_env!r}; valid: {', '.join(envs.ENV_NAMES)}")
    check_out_dir(out_dir, overwrite)
    t0 = time.perf_counter()
    repeats = 1 if quick else 3
    result = dict(quick=quick, load_before=load(), machine=machine_info())
    log(f"ampo bench{' --quick' if quick else ''}: load average {result['load_before']}")
    result["matmul"] = dict(large=matmul_gflops(2048, 4 if quick else 8, repeats + 1),
                            small=matmul_gflops(256, 64, 5 * repeats))
    log(f"matmul limit: {result['matmul']['large']['gflops']:.1f} GFLOP/s (2048 wide), "
        f"{result['matmul']['small']['gflops']:.1f} GFLOP/s (256 wide)")
    result["phases"] = bench_phases(env_name, quick, repeats, log)
    result["epochs"] = bench_epochs(epoch_env, (1, 2) if quick else (1, 2, 4, 8), 3 if quick else 10, log)
    result["load_after"] = load()
    result["wall_s"] = time.perf_counter() - t0
    result["targets"] = targets(result)
    os.makedirs(out_dir, exist_ok=True)
    for name, text in (("bench.json", json.dumps(result, indent=1, default=float) + "\n"),
                       ("bench.md", markdown(result))):
        tmp = os.path.join(out_dir, f".{name}.tmp")
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, os.path.join(out_dir, name))
    log(f"wrote {os.path.join(out_dir, 'bench.json')} and bench.md in {result['wall_s']:.0f} s")
    return result


if __name__ == "__main__":  # a child process of bench_epochs
    print(json.dumps(worker(json.loads(sys.argv[1]))))
