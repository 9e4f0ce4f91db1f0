"""Part 1 of ``ampo bench``: each phase's unit in three modes at the paper preset of an env.

AMPO (every phase present), one seed, on the state after the preset's random exploration. The phases
are timed in this order: model training on the exploration data (a run's first training), a rollout
(it fills the model pool that SAC and adaptation sample), env steps, SAC updates, adaptation. Each
unit (``units``) runs eager, per-step jit and compiled, where compiled is the phase as the epoch
runs it through the components' public functions:

- model training: a ``fori_loop`` of ``model_training.minibatch_step`` (the loop inside each pass), and a
  whole ``ModelPhase.train`` at a fixed number of passes (shuffles and holdout checks included);
- rollout: ``ModelPhase.rollout`` (its ``fori_loop`` of rollout steps);
- env steps: a ``lax.scan`` of real steps;
- SAC: ``Steps.sac_updates`` scans (G3 updates each);
- adaptation: ``Steps.adapt`` (its loop of iterations and the closing MMD check).

Right after each JAX unit but the env step, its PyTorch reference (``peer``) runs in a child process at
the same sizes (``peer_sizes``: from the same config), and the row gets ``pytorch`` (that process's
result, or null values and a reason) and ``compiled_over_pytorch`` (units per second, JAX compiled over
PyTorch). ``paper_epoch`` composes a paper-preset epoch from the JAX compiled unit times and the same
epoch from the PyTorch ones.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import subprocess
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp

from ampo_jax import adaptation, algorithms, buffers, config as config_lib, dynamics, envs, loop, sac
from ampo_jax.bench import harness, units as units_lib
from ampo_jax.bench.report import PHASE_NAMES, fmt_s
from ampo_jax import model_training

# Units per mode (eager, per-step, compiled) and passes of the timed whole model training. --quick
# leaves eager out: its op-by-op warm-up alone (every primitive compiles on first use) takes minutes.
QUICK_COUNTS = dict(
    env_step=(0, 100, 500), sac_update=(0, 40, 100), model_step=(0, 20, 32), rollout_step=(0, 2, 2),
    adapt_iteration=(0, 3, 4), model_passes=1)
FULL_COUNTS = dict(
    env_step=(3, 1000, 5000), sac_update=(3, 500, 2000), model_step=(3, 200, 320), rollout_step=(2, 10, 10),
    adapt_iteration=(2, 20, 40), model_passes=5)
# The PyTorch references: per unit (units per timed call, timed calls after one warm-up call), and the
# passes of their timed training. --quick keeps them short: each starts a process and imports torch.
PEER_QUICK = dict(sac_update=(40, 2), model_step=(16, 2), rollout_step=(2, 1), adapt_iteration=(3, 2),
                  model_passes=1)
PEER_FULL = dict(sac_update=(500, 3), model_step=(64, 3), rollout_step=(5, 3), adapt_iteration=(10, 3),
                 model_passes=5)
PEER_UNITS = ("sac_update", "model_step", "rollout_step", "adapt_iteration")  # the env step has none
PEER_SAC_BUFFER_ROWS = 100_000  # the PyTorch SAC draws its batches from a buffer of this many rows
PEER_TIMEOUT_S = 1800  # a reference that takes longer reads "failed"; the bench goes on
# A PyTorch row without a measurement: torch not installed, or its process failed (``reason``).
PYTORCH_NULL = dict(s=None, units_per_s=None, threads=None, torch=None, reason=None)
# Passes per model training in the composed paper-preset epoch: a warm-started hopper training's
# typical count (the metrics.csv column ``model_passes``: MBPO's hopper trainings took 16-56 passes
# in docs/results.md). The bench times a pass; how many a training takes is data-dependent.
EPOCH_MODEL_PASSES = 20


def phase_config(env_name: str, overrides: dict | None = None) -> config_lib.Config:
    """The paper preset of ``env_name`` for AMPO (every phase present), one seed."""
    return config_lib.resolve(env_name, "ampo", "paper", overrides or {}, seeds=1)


def phase_row(eager_s, per_step: tuple, compiled: tuple, note: str, wall_s: float) -> dict:
    """One phase's row of bench.json from (eager s per unit or None), (per-step compile s, s per unit,
    FLOPs per unit) and (compiled compile s, s per unit)."""
    ps_compile, ps_s, flops = per_step
    c_compile, c_s = compiled
    eager = eager_s is not None
    return dict(eager_s=eager_s, per_step_s=ps_s, compiled_s=c_s, per_step_compile_s=ps_compile,
                compiled_compile_s=c_compile, flops=flops, note=note,
                eager_units_per_s=1 / eager_s if eager else None, per_step_units_per_s=1 / ps_s,
                compiled_units_per_s=1 / c_s, compiled_over_per_step=ps_s / c_s,
                compiled_over_eager=eager_s / c_s if eager else None,
                compiled_gflops=flops / c_s / 1e9, per_step_gflops=flops / ps_s / 1e9, wall_s=wall_s)


def peer_sizes(cfg: config_lib.Config, env, real_rows: int, pool_rows: int) -> dict:
    """What the PyTorch references need, all from ``cfg`` and ``env`` (JSON-ready): the ``sac``,
    ``model`` and ``adapt`` tables, the env's name and dimensions, F, the model buffer's capacity, the
    real buffer's filled rows and the model pool's rows that adaptation samples."""
    return dict(env=cfg.env, obs_dim=env.spec.obs_dim, act_dim=env.spec.act_dim, sac=dataclasses.asdict(cfg.sac),
                model=dataclasses.asdict(cfg.model), adapt=dataclasses.asdict(cfg.adapt),
                rollout_batch_size=cfg.mbpo.rollout_batch_size,
                model_buffer_capacity=algorithms.model_buffer_capacity(cfg), real_rows=real_rows,
                pool_rows=max(pool_rows, 1), sac_buffer_rows=PEER_SAC_BUFFER_ROWS)


def peer_counts(counts: dict, unit: str) -> dict:
    """A reference's counts from ``PEER_QUICK`` or ``PEER_FULL``."""
    units, repeats = counts[unit]
    return dict(units=units, repeats=repeats, passes=counts["model_passes"])


def pytorch_row(unit: str, sizes: dict, counts: dict, threads: int | None = None) -> dict:
    """The PyTorch reference of ``unit`` in its own process (``python -m ampo_jax.bench.peer``) on
    ``threads`` threads (None: every core, as the bench runs it): its result (``PYTORCH_NULL``'s keys
    and the unit's extras), or null values with a reason ("not installed", or "failed: " and the
    child's last line of stderr), and ``wall_s``, that process's wall time."""
    spec = json.dumps(dict(unit=unit, sizes=sizes, counts=counts, threads=threads))
    t = time.perf_counter()
    try:
        p = subprocess.run([sys.executable, "-m", "ampo_jax.bench.peer"], input=spec, capture_output=True,
                           text=True, timeout=PEER_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return dict(PYTORCH_NULL, reason=f"failed: no result in {PEER_TIMEOUT_S} s", wall_s=PEER_TIMEOUT_S)
    wall_s = time.perf_counter() - t
    lines = p.stdout.strip().splitlines()
    if p.returncode != 0 or not lines:
        last = (p.stderr.strip().splitlines() or [f"exit status {p.returncode}, no output"])[-1]
        return dict(PYTORCH_NULL, reason=f"failed: {last}", wall_s=wall_s)
    return dict(PYTORCH_NULL, **json.loads(lines[-1]), wall_s=wall_s)


def over_pytorch(ours_s: float, pytorch_s: float | None) -> float | None:
    """JAX over PyTorch in units per second (> 1: JAX faster); None without a PyTorch time."""
    return None if pytorch_s is None else pytorch_s / ours_s


class PhaseBench:
    """The phase timings on one training state (``ts``, advanced by every phase in turn)."""

    def __init__(self, env_name: str, quick: bool, repeats: int, log: Callable[[str], None]):
        self.env_name, self.repeats, self.log = env_name, repeats, log
        self.counts = QUICK_COUNTS if quick else FULL_COUNTS
        self.peer_counts = PEER_QUICK if quick else PEER_FULL
        self.cfg = phase_config(env_name)
        self.env = envs.from_config(self.cfg)
        self.program = loop.make_train(self.cfg, self.env)
        self.window = algorithms.model_window(self.cfg, 1)
        self.units = units_lib.make_units(self.cfg, self.program, self.window)
        t = time.perf_counter()
        program = self.program
        self.ts = harness.ready(jax.jit(lambda k: program.explore(program.init(k)))(jax.random.PRNGKey(0)))
        log(f"phases: {env_name} paper preset, {self.cfg.loop.init_steps} exploration steps in "
            f"{time.perf_counter() - t:.1f} s (incl. compile)")
        self.out: dict = {}
        self.clock = time.perf_counter()

    def three_modes(self, name: str, phase: Callable, phase_units: int, start, consts: tuple, unit: Callable,
                    unit_start: Callable | None = None):
        """Time ``name`` compiled (``phase(start, *consts)`` doing ``phase_units`` units), then its
        unit per-step and eager from what the compiled phase left: ``unit(carry, i, *consts)`` on it,
        or on ``unit_start(left) -> (carry, unit consts)``. Returns (what the compiled phase left, the
        unit's carry, eager s, (per-step compile s, s, FLOPs), (compiled compile s, s))."""
        n_e, n_p, _ = self.counts[name]
        c_compile, c_s, done = harness.compiled_rate(phase, start, consts, phase_units, self.repeats)
        carry, consts = unit_start(done) if unit_start is not None else (done, consts)
        ps_compile, ps_s, flops, carry = harness.per_step_rate(unit, carry, consts, n_p)
        eager_s, carry = harness.eager_rate(unit, carry, consts, n_e)
        return done, carry, eager_s, (ps_compile, ps_s, flops), (c_compile, c_s)

    def record(self, name: str, eager_s, per_step: tuple, compiled: tuple, note: str) -> dict:
        row = phase_row(eager_s, per_step, compiled, note, time.perf_counter() - self.clock)
        self.clock = time.perf_counter()
        self.out[name] = row
        vs_eager = f", {row['compiled_over_eager']:.0f}x eager" if eager_s is not None else ""
        self.log(f"  {PHASE_NAMES[name]}: eager {fmt_s(eager_s)}, per-step jit {fmt_s(row['per_step_s'])}, "
                 f"compiled {fmt_s(row['compiled_s'])} per unit ({row['compiled_over_per_step']:.2f}x per-step"
                 f"{vs_eager}); {row['flops'] / 1e6:.1f} MFLOP, {row['compiled_gflops']:.1f} GFLOP/s; "
                 f"{row['wall_s']:.0f} s")
        return row

    def pytorch(self, name: str, pool_rows: int = 0) -> None:
        """``name``'s PyTorch reference at this config's sizes, into its row (after ``record``)."""
        row = self.out[name]
        sizes = peer_sizes(self.cfg, self.env, int(self.ts.buffer.size), pool_rows)
        pt = pytorch_row(name, sizes, peer_counts(self.peer_counts, name))
        row.update(pytorch=pt, compiled_over_pytorch=over_pytorch(row["compiled_s"], pt["s"]))
        if name == "model_step":
            row["training_pass_over_pytorch"] = over_pytorch(row["training_pass_s"], pt.get("training_pass_s"))
        if pt["s"] is None:
            self.log(f"  PyTorch: {pt['reason']}")
        else:
            self.log(f"  PyTorch ({pt['threads']} threads): {fmt_s(pt['s'])} per unit; JAX compiled "
                     f"{row['compiled_over_pytorch']:.2f}x PyTorch; {pt['wall_s']:.0f} s")
        self.clock = time.perf_counter()  # the next phase's wall time leaves this process out

    def model_step(self) -> None:
        """Minibatch steps on the exploration data, then a whole training at a fixed pass count."""
        dc, ts, n_c = self.cfg.model, self.ts, self.counts["model_step"][2]
        rows = int(ts.buffer.size)
        d = jax.jit(functools.partial(units_lib.training_data, config=dc))(
            ts.buffer.data, jnp.int32(rows), jax.random.PRNGKey(5))
        per_pass = int(model_training.num_minibatches(d, dc))
        order = jax.jit(functools.partial(model_training.pass_rows, config=dc))(d, jax.random.PRNGKey(6))
        unit = self.units.model_step

        def model_unit(c, i, d, order):
            return unit(c, i % per_pass, d, order)

        def model_phase(c, d, order):  # the loop train runs inside each pass
            return jax.lax.fori_loop(0, n_c, lambda i, c: model_unit(c, i, d, order), c)

        consts = (d, order)
        _, carry, eager_s, ps, comp = self.three_modes("model_step", model_phase, n_c,
                                                       (ts.model.params, ts.model.opt_state), consts, model_unit)
        self.ts = ts.replace(model=ts.model.replace(params=carry[0], opt_state=carry[1]))
        t_compile, t_pass = self.whole_training(rows)
        row = self.record("model_step", eager_s, ps, comp,
                          f"{dc.ensemble_size} members x batch {dc.batch_size}, 4 x {dc.hidden_sizes[0]} swish + "
                          f"Gaussian NLL, Adam; a whole training pass on {rows:,} rows ({per_pass} steps, the "
                          f"shuffle and the holdout check) takes {t_pass:.3f} s, "
                          f"{t_pass / (per_pass * comp[1]):.2f}x its steps")
        row.update(steps_per_pass=per_pass, training_pass_s=t_pass, training_compile_s=t_compile, rows=rows)
        self.pytorch("model_step")

    def whole_training(self, rows: int) -> tuple[float, float]:
        """(compile s, s per pass) of ``ModelPhase.train`` held at exactly ``model_passes`` passes."""
        passes = self.counts["model_passes"]
        fixed = phase_config(self.env_name, {"model.max_passes": str(passes), "model.patience": str(passes)})
        train = loop.make_train(fixed, self.env).model.train

        def training(ts, size):
            return ts.replace(model=train(ts.model, ts.buffer, size, jax.random.PRNGKey(4))[0])

        t_compile, t_pass, self.ts = harness.compiled_rate(training, self.ts, (jnp.int32(rows),), passes,
                                                           self.repeats)
        return t_compile, t_pass

    def rollout_step(self) -> None:
        """A rollout at batch F (``ModelPhase.rollout``), then its steps one by one."""
        model, n_c = self.program.model, self.counts["rollout_step"][2]

        def rollout_phase(ts, k):
            buffer = model.rollout(ts.model, ts.agent, ts.buffer, ts.model_buffer, k, jax.random.PRNGKey(2))[0]
            return ts.replace(model_buffer=buffer)

        def unit_start(ts):  # the carry holds the model buffer
            return model.rollout_start(ts.buffer, ts.model_buffer, jax.random.PRNGKey(3)), (ts.model, ts.agent)

        ts, carry, eager_s, ps, comp = self.three_modes("rollout_step", rollout_phase, n_c, self.ts,
                                                        (jnp.int32(n_c),), self.units.rollout_step, unit_start)
        self.ts = ts.replace(model_buffer=carry.buffer)
        # the per-step program runs the rollout in blocks: count its FLOPs with the blocks off
        ps = ps[:2] + (harness.unit_flops(self.units.rollout_step, carry, (self.ts.model, self.ts.agent)),)
        members = rollout_members(self.ts.model, self.env, self.cfg)
        row = self.record("rollout_step", eager_s, ps, comp,
                          f"F = {self.cfg.mbpo.rollout_batch_size:,} samples: policy, one elite per sample "
                          f"({members['step_member_passes']:.2f} member-forwards per sample by XLA's count; "
                          f"{members['all_members_passes']:.2f} when every member runs), termination, masked store")
        row["members"] = members
        self.pytorch("rollout_step")

    def env_step(self) -> None:
        n_c, unit = self.counts["env_step"][2], self.units.env_step

        def env_phase(ts):
            return jax.lax.scan(lambda ts, i: (unit(ts, i), None), ts, jnp.arange(n_c))[0]

        _, self.ts, eager_s, ps, comp = self.three_modes("env_step", env_phase, n_c, self.ts, (), unit)
        self.record("env_step", eager_s, ps, comp,
                    "policy action, MJX step (tuned solver), buffer insert; one env, as in a seed's epoch")

    def sac_update(self) -> None:
        """SAC updates on mixed real/model batches; compiled = the epoch's ``sac_updates`` scans."""
        cfg, steps, window = self.cfg, self.program.steps, self.window
        g3 = cfg.loop.updates_per_step
        real_steps = max(1, self.counts["sac_update"][2] // g3)

        def sac_phase(ts):
            def body(agent_state, k):
                return steps.sac_updates(ts.replace(agent=agent_state), window, k)[0], None
            return ts.replace(agent=jax.lax.scan(body, ts.agent, jax.random.split(ts.key, real_steps))[0])

        _, self.ts, eager_s, ps, comp = self.three_modes("sac_update", sac_phase, real_steps * g3, self.ts, (),
                                                         self.units.sac_update)
        row = self.record("sac_update", eager_s, ps, comp,
                          f"batch {cfg.sac.batch_size} ({algorithms.real_batch_size(cfg)} real + model), 2 x "
                          f"{cfg.sac.hidden_sizes[0]} MLPs, twin critics; compiled = the epoch's G3 = {g3} scans")
        row["analytic_matmul_flops"] = sac.flops_per_update(self.env.spec.obs_dim, self.env.spec.act_dim, cfg.sac)
        self.pytorch("sac_update")

    def adapt_iteration(self) -> None:
        """Adaptation iterations (critic steps + 1 extractor step); compiled = ``Steps.adapt``."""
        cfg, steps, window = self.cfg, self.program.steps, self.window
        n_c, key = self.counts["adapt_iteration"][2], jax.random.PRNGKey(6)

        def adapt_phase(ts):
            return steps.adapt(ts, jnp.int32(n_c), window, key)[0]

        def unit_start(ts):
            return adaptation.iteration_start(ts.adapt, ts.model.params), (ts, key)

        self.ts, _, eager_s, ps, comp = self.three_modes("adapt_iteration", adapt_phase, n_c, self.ts, (),
                                                         self.units.adapt_iteration, unit_start)
        self.record("adapt_iteration", eager_s, ps, comp,
                    f"{cfg.adapt.critic_steps} WGAN-GP critic steps + 1 extractor step, {cfg.model.ensemble_size} "
                    f"members x batch {cfg.adapt.batch_size}; compiled = adapt's loop of {n_c} (its closing MMD "
                    "check included)")
        self.pytorch("adapt_iteration", int(buffers.recent_size(self.ts.model_buffer, window)))


def bench_phases(env_name: str, quick: bool, repeats: int, log: Callable[[str], None]) -> dict:
    """Every phase's row (``phase_row``) and the paper-preset epoch composed from them."""
    b = PhaseBench(env_name, quick, repeats, log)
    rows = int(b.ts.buffer.size)
    for name in ("model_step", "rollout_step", "env_step", "sac_update", "adapt_iteration"):
        getattr(b, name)()
    return dict(env=env_name, config=f"{env_name} ampo paper preset, 1 seed", rows_for_model=rows,
                phases=b.out, paper_epoch=paper_epoch(b.cfg, b.out))


def rollout_members(model: dynamics.ModelState, env, cfg: config_lib.Config) -> dict:
    """How many member forward passes one rollout sample costs, by XLA's FLOP count of the model step
    (``dynamics.step``, one elite per sample) and of the reference code's all-members step, over an
    analytic one-member forward (2 x in x out per layer, mean and log-variance heads)."""
    F, dc = cfg.mbpo.rollout_batch_size, cfg.model
    obs = jnp.zeros((F, env.spec.obs_dim))
    act = jnp.zeros((F, env.spec.act_dim))
    key = jax.random.PRNGKey(0)
    one = dynamics.member_flops(dc, env.spec.obs_dim, env.spec.act_dim)
    with harness.unblocked():  # XLA counts a loop body once: count the step unblocked
        step = harness.xla_flops(harness.compile_timed(dynamics.step, model, obs, act, key)[0])
        every = harness.xla_flops(harness.compile_timed(dynamics.step_all_members, model, obs, act, key)[0])
    return dict(analytic_member_flops=one, step_flops_per_sample=step / F, all_members_flops_per_sample=every / F,
                step_member_passes=step / F / one, all_members_passes=every / F / one,
                ensemble_size=dc.ensemble_size)


def epoch_parts(cfg: config_lib.Config, unit_s: dict) -> dict:
    """Seconds of each part of a paper-preset epoch 0 at k = 1 from seconds per unit (``unit_s``: the
    phases' names and ``training_pass``): G3 x epoch_length SAC updates, epoch_length env steps, one
    rollout step and one training of ``EPOCH_MODEL_PASSES`` passes per chunk, and G2 adaptation
    iterations per chunk (``algorithms.adapt_steps``, if ``algorithms.adapting``). ``mbpo_s``: the
    epoch without adaptation; ``ampo_s``: with it."""
    lc, chunks = cfg.loop, algorithms.chunks_per_epoch(cfg)
    g2 = algorithms.adapt_steps(cfg, 0) if algorithms.adapting(cfg, 0) else 0
    parts = dict(sac_s=lc.epoch_length * lc.updates_per_step * unit_s["sac_update"],
                 env_s=lc.epoch_length * unit_s["env_step"], rollout_s=chunks * unit_s["rollout_step"],
                 model_training_s=chunks * EPOCH_MODEL_PASSES * unit_s["training_pass"],
                 adapt_s_epoch0=chunks * g2 * unit_s["adapt_iteration"])
    parts["mbpo_s"] = parts["sac_s"] + parts["env_s"] + parts["rollout_s"] + parts["model_training_s"]
    parts["ampo_s"] = parts["mbpo_s"] + parts["adapt_s_epoch0"]
    return parts


def paper_epoch(cfg: config_lib.Config, phases: dict) -> dict:
    """The paper-preset epoch (``epoch_parts``) from the compiled per-unit times, and ``pytorch``: the
    same composition of the PyTorch references' times (the env step at the JAX time on both sides: it
    has no reference), None where a reference is missing; with their ratios (> 1: JAX faster)."""
    lc = cfg.loop
    ours = {name: phases[name]["compiled_s"] for name in phases}
    ours["training_pass"] = phases["model_step"]["training_pass_s"]
    out = dict(epoch_length=lc.epoch_length, updates_per_step=lc.updates_per_step,
               chunks=algorithms.chunks_per_epoch(cfg), model_passes=EPOCH_MODEL_PASSES,
               g2=algorithms.adapt_steps(cfg, 0) if algorithms.adapting(cfg, 0) else 0,
               model_pass_s=ours["training_pass"], **epoch_parts(cfg, ours))
    out["mbpo_without_model_training_s"] = out["mbpo_s"] - out["model_training_s"]
    out["ampo_over_mbpo"] = out["ampo_s"] / out["mbpo_s"]  # the adapting epoch over MBPO's
    pt = {name: phases[name].get("pytorch") or PYTORCH_NULL for name in PEER_UNITS}
    theirs = {name: pt[name]["s"] for name in PEER_UNITS}
    theirs.update(env_step=ours["env_step"], training_pass=pt["model_step"].get("training_pass_s"))
    pytorch = None if None in theirs.values() else epoch_parts(cfg, theirs)
    out["pytorch"] = pytorch
    out["mbpo_over_pytorch"] = None if pytorch is None else pytorch["mbpo_s"] / out["mbpo_s"]
    out["ampo_over_pytorch"] = None if pytorch is None else pytorch["ampo_s"] / out["ampo_s"]
    return out
