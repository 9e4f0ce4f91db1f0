"""Part 5 of ``ampo bench``: one real step's PETS plan (``planner.plan``) at the pets presets.

For each preset of ``PRESETS`` (paper: the PETS code's planner; cpu: the one 2 CPU cores can carry)
one plan from one state of ``--env``: an ``env.reset`` observation, a fresh ``dynamics.init``
ensemble at the preset's model sizes with its initial elites, and an episode's first warm start
(``planner.initial_plan``); seed ``SEED`` for all three and for the plan's key. Two modes:

- **compiled**: ``planner.make_plan``'s function jitted as one program (CEM's ``while_loop`` over its
  iterations, each a ``scan`` over the horizon through the model);
- **per-step jit**: the same plan from the planner's own pieces as a hand-written jitted loop runs it:
  one jitted ``planner.cem_iteration`` per call (sampling, scoring population x particles x horizon
  through the model, the elite update), driven from Python while the host reads CEM's stopping test
  (``planner.cem_continues``, as the PETS code's loop does: at most ``iterations`` calls), then the
  final scoring of the mean (``planner.plan_outputs``) as one more call.

No eager mode: the per-step loop is the hand-written baseline here. Both modes get the same inputs
and key, so they compute the same plan; the row records how far their actions are apart. Each mode
is compiled (timed by ``harness.compile_timed``: short where the persistent cache holds the
program), called once to warm up, then ``repeats`` times, the modes alternating so that both see
the same load; the best call counts. FLOPs are ``planner.flops_per_step``'s (the member forward
passes' matmuls) at the iterations the plan ran, against both matmul chains of the run: the
planner's matmuls are 200 wide, nearer the 256-wide chain.
"""

from __future__ import annotations

import time
from typing import Callable

import jax
import numpy as np

from ampo_jax import config as config_lib, dynamics, envs, planner
from ampo_jax.bench import harness
from ampo_jax.bench.report import fmt_s

PRESETS = ("paper", "cpu")  # the pets presets timed, in bench.md's order
SEED = 1  # the ensemble's, the reset's and the plan's key


def per_step_programs(pc: planner.PlannerConfig, env, members: int) -> tuple:
    """The per-step mode's functions (to jit): ``start(warm, key) -> (carry, k_return, go)`` (``plan``'s
    key split, ``cem_start``), ``iterate(model, obs, carry) -> (carry, go)`` (one ``cem_iteration``),
    ``finish(model, obs, carry, k_return) -> plan's (action, warm, metrics)``; ``go`` is
    ``cem_continues`` of the new carry."""

    def score(model, obs):
        return planner.plan_score(*planner.objective(pc, env, planner.ensemble_step(model)), obs, pc, members)

    def start(warm, key):
        k_cem, k_return = jax.random.split(key)
        carry = planner.cem_start(warm, k_cem)
        return carry, k_return, planner.cem_continues(carry, pc)

    def iterate(model, obs, carry):
        carry = planner.cem_iteration(score(model, obs), carry, pc)
        return carry, planner.cem_continues(carry, pc)

    def finish(model, obs, carry, k_return):
        stats = dict(iterations=carry.iteration, elite_spread=carry.elite_spread)
        return planner.plan_outputs(score(model, obs), carry.mean, stats, k_return)

    return start, iterate, finish


def per_step_plan(start, iterate, finish, model, obs, warm, key) -> tuple:
    """One plan from the compiled per-step programs: (plan's outputs, CEM iteration calls)."""
    carry, k_return, go = start(warm, key)
    calls = 0
    while bool(go):  # the host waits for each iteration's stopping test
        carry, go = iterate(model, obs, carry)
        calls += 1
    return finish(model, obs, carry, k_return), calls


def plan_flops(pc: planner.PlannerConfig, dc: dynamics.DynamicsConfig, obs_dim: int, act_dim: int,
               iterations: int) -> tuple[int, int]:
    """(member forward passes, FLOPs) of a plan that ran ``iterations`` CEM iterations (CEM can stop
    before ``pc.iterations``): ``planner.forward_passes`` and ``flops_per_step`` at that count."""
    return planner.forward_passes(pc, iterations), planner.flops_per_step(pc, dc, obs_dim, act_dim, iterations)


def plan_row(cfg: config_lib.Config, env, repeats: int, matmul: dict) -> dict:
    """One preset's row: both modes' compile s and best s per plan, FLOPs and GFLOP/s, the compiled
    GFLOP/s over each matmul chain of ``matmul`` (``run_bench``'s ``result["matmul"]``), and the two
    modes' plans (iterations, predicted return, how far apart their actions are)."""
    t0 = time.perf_counter()
    pc, dc = cfg.planner, cfg.model
    obs_dim, act_dim = env.spec.obs_dim, env.spec.act_dim
    key = jax.random.PRNGKey(SEED)
    model = dynamics.init(key, obs_dim, act_dim, dc)
    obs = harness.ready(jax.jit(env.reset)(key).obs)
    warm = planner.initial_plan(pc, act_dim)
    compiled, compile_s = harness.compile_timed(planner.make_plan(pc, env, dc.num_elites),
                                                model, obs, warm, key)
    start, iterate, finish = per_step_programs(pc, env, dc.num_elites)
    start, start_s = harness.compile_timed(start, warm, key)
    carry, k_return, _ = start(warm, key)
    iterate, iterate_s = harness.compile_timed(iterate, model, obs, carry)
    finish, finish_s = harness.compile_timed(finish, model, obs, carry, k_return)

    def call_compiled():
        return compiled(model, obs, warm, key)

    def call_per_step():
        return per_step_plan(start, iterate, finish, model, obs, warm, key)

    ours, (theirs, calls) = harness.ready(call_compiled()), harness.ready(call_per_step())  # warm-up calls
    c_times, ps_times = [], []
    for _ in range(repeats):
        c_times.append(harness.call_timed(call_compiled)[1])
        ps_times.append(harness.call_timed(call_per_step)[1])
    c_s, ps_s = min(c_times), min(ps_times)
    iterations = int(ours[2]["plan_iterations"])
    passes, flops = plan_flops(pc, dc, obs_dim, act_dim, iterations)
    gflops = flops / c_s / 1e9
    members = f"{dc.num_elites} of {dc.ensemble_size} members"
    note = (f"population {pc.population}, {pc.num_elites} elites, {iterations} of {pc.iterations} iterations, "
            f"horizon {pc.horizon}, {pc.particles} particles ({pc.propagation}) through {members}, "
            f"{len(dc.hidden_sizes)} x {dc.hidden_sizes[0]} swish; per-step jit: {calls} jitted CEM iterations "
            "from Python, then the final scoring; no eager mode")
    return dict(preset=cfg.preset, population=pc.population, num_elites=pc.num_elites, max_iterations=pc.iterations,
                horizon=pc.horizon, particles=pc.particles, propagation=pc.propagation,
                ensemble_size=dc.ensemble_size, model_elites=dc.num_elites, hidden_sizes=list(dc.hidden_sizes),
                iterations=iterations, per_step_iterations=calls, forward_passes=passes, flops=flops,
                compiled_compile_s=compile_s, per_step_compile_s=start_s + iterate_s + finish_s,
                compiled_s=c_s, per_step_s=ps_s, compiled_times_s=c_times, per_step_times_s=ps_times,
                compiled_over_per_step=ps_s / c_s, compiled_gflops=gflops, per_step_gflops=flops / ps_s / 1e9,
                matmul_share={size: gflops / matmul[size]["gflops"] for size in ("small", "large")},
                plan_return=float(ours[2]["plan_return"]), per_step_plan_return=float(theirs[2]["plan_return"]),
                action_max_diff=float(np.max(np.abs(np.asarray(ours[0]) - np.asarray(theirs[0])))),
                note=note, wall_s=time.perf_counter() - t0)


def bench_planner(env_name: str, repeats: int, matmul: dict, log: Callable[[str], None]) -> dict:
    """Every preset's ``plan_row`` on ``env_name``."""
    env = envs.make(env_name)
    log(f"planner: {env_name}, one real step's PETS plan per preset, compiled and per-step jit")
    rows = {}
    for preset in PRESETS:
        r = rows[preset] = plan_row(config_lib.resolve(env_name, "pets", preset), env, repeats, matmul)
        log(f"  pets {preset} preset: {r['forward_passes']:,} member forward passes per plan "
            f"({r['flops'] / 1e9:.2f} GFLOP); per-step jit {fmt_s(r['per_step_s'])}, compiled "
            f"{fmt_s(r['compiled_s'])} ({r['compiled_over_per_step']:.2f}x per-step), {r['compiled_gflops']:.1f} "
            f"GFLOP/s ({r['matmul_share']['small']:.0%} of the {matmul['small']['n']}-wide matmul); compile "
            f"{r['compiled_compile_s']:.1f} s; {r['wall_s']:.0f} s")
    return dict(env=env_name, obs_dim=env.spec.obs_dim, act_dim=env.spec.act_dim, seed=SEED, repeats=repeats,
                presets=rows)
