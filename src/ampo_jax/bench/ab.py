"""``ampo bench --ab``: which of two or more configurations runs a unit faster, decided by
interleaved fresh processes.

One configuration (an *arm*) is one string of ``XLA_FLAGS`` tokens and environment variables: a
token ``NAME=VALUE`` whose name is upper case (``AMPO_JAX_STOCK_THREEFRY=1``) sets that variable,
every other token is an XLA flag (``parse_arm``); the empty string is the package's default, which
adds the safe scheduler flag (see ``ampo_jax/__init__.py``). Every measurement of an arm is a fresh
process (``python -m ampo_jax.bench`` with ``{"ab": ...}``) started with that ``XLA_FLAGS``, those
variables and no persistent compilation cache, so its compile is cold and its settings reach every
program. The arms are interleaved round by round, A B then B A (an ABBA order, so that a drift of the
machine's speed over the run falls on every arm alike), for ``rounds`` rounds.

A process compiles the unit's program (timed), calls it once to warm up, then ``calls`` times; its
value is the best call's seconds per unit. With ``calls = 0`` it only compiles, and its value is the
compile's seconds (tracing, lowering and the cold XLA compile): an A/B of compile time. Per arm
the report gives the min, median, quartiles and max of those values over the rounds and the median
compile time. Each arm is compared with the first
(``compare``): the ratio of medians, and a verdict ("faster" / "slower") only where the two arms'
interquartile ranges do not overlap and a two-sided Mann-Whitney U test gives p < 0.01, otherwise
"not separated"; and, paired by round (which cancels the machine's drift over the run, often larger
than the difference looked for), the per-round ratios with a Wilcoxon signed-rank verdict.

Units (``UNITS``): the bench's phases at ``env``'s paper preset, AMPO's sizes, one seed, as the epoch
runs them (``units``): ``model_step`` (a pass's loop of minibatch steps), ``training_pass`` (a whole
model training held at ``UNIT_COUNTS["training_pass"]`` passes, shuffles and the holdout check included),
``rollout_step`` (``ModelPhase.rollout`` at batch F), ``env_step``, ``sac_update`` (the epoch's G3
scans) and ``adapt_iteration`` (``Steps.adapt``); they all start from one saved state (the preset's
random exploration and one rollout step), made once per ``ab`` run by a process with the package's
default flags. ``epoch`` is one whole epoch program (``Trainer``) of ``algo`` at ``preset`` with
``overrides``, epoch 0 after the exploration, evaluation left out.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import re
import shutil
import subprocess
import sys
import tempfile
import time
from typing import Callable

import numpy as np

from ampo_jax.bench import BenchError

UNITS = ("model_step", "training_pass", "rollout_step", "env_step", "sac_update", "adapt_iteration", "epoch")
# Units per program call of each phase unit (the epoch unit: one epoch per call).
UNIT_COUNTS = dict(model_step=200, training_pass=3, rollout_step=5, env_step=2000, sac_update=1000,
                   adapt_iteration=20)
VERDICT_P = 0.01  # the Mann-Whitney p-value below which separated quartiles give a verdict
PAIRED_P = 0.05  # the Wilcoxon p-value below which the per-round ratios give a paired verdict
WORKER_TIMEOUT_S = 3600  # a process that takes longer counts as a failed measurement of its arm


def _smallest_mann_whitney_p(n: int) -> float:
    """The exact two-sided Mann-Whitney p of n values per arm, every one of one arm below every one of
    the other: the smallest n rounds can give (4: 0.029, 5: 0.0079)."""
    return 2 / math.comb(2 * n, n)


def _smallest_wilcoxon_p(n: int) -> float:
    """The exact two-sided Wilcoxon signed-rank p of n per-round ratios all one way (5: 0.063, 6: 0.031)."""
    return 2 / 2 ** n


def _fewest(p_of_n: Callable[[int], float], below: float) -> int:
    n = 1
    while p_of_n(n) >= below:
        n += 1
    return n


# The fewest rounds at which a verdict can come out at all, pooled and paired.
MIN_ROUNDS = _fewest(_smallest_mann_whitney_p, VERDICT_P)
MIN_PAIRED_ROUNDS = _fewest(_smallest_wilcoxon_p, PAIRED_P)


# ----------------------------------------------------------------------------------------------
# In a worker process
# ----------------------------------------------------------------------------------------------


def _phase_config(env_name: str, overrides: dict | None = None):
    from ampo_jax.bench import phases

    return phases.phase_config(env_name, overrides)


def make_state(env_name: str, path: str) -> dict:
    """The phase units' start: ``env_name``'s paper-preset exploration and one rollout step (so the
    model buffer that SAC and the adaptation sample holds rows), pickled to ``path``."""
    import jax

    from ampo_jax import envs, loop

    cfg = _phase_config(env_name)
    program = loop.make_train(cfg, envs.from_config(cfg))
    t = time.perf_counter()

    def start(key):
        ts = program.explore(program.init(key))
        buffer = program.model.rollout(ts.model, ts.agent, ts.buffer, ts.model_buffer, 1, jax.random.PRNGKey(2))[0]
        return ts.replace(model_buffer=buffer)

    ts = jax.device_get(jax.jit(start)(jax.random.PRNGKey(0)))
    with open(path, "wb") as f:
        pickle.dump(ts, f)
    return dict(seconds=time.perf_counter() - t, rows=int(ts.buffer.size))


def phase_program(name: str, cfg, env, program, ts) -> tuple[Callable, tuple, int]:
    """(fn, consts, units) of phase unit ``name``: ``fn(ts, *consts) -> ts`` runs ``units`` units as
    the epoch runs them."""
    import functools

    import jax
    import jax.numpy as jnp

    from ampo_jax import algorithms, loop, model_training
    from ampo_jax.bench import units as units_lib

    n = UNIT_COUNTS[name]
    window = algorithms.model_window(cfg, 1)
    units = units_lib.make_units(cfg, program, window)
    steps, model = program.steps, program.model
    rows = jnp.int32(int(ts.buffer.size))
    if name == "model_step":
        dc = cfg.model
        d = jax.jit(functools.partial(units_lib.training_data, config=dc))(ts.buffer.data, rows,
                                                                          jax.random.PRNGKey(5))
        per_pass = int(model_training.num_minibatches(d, dc))
        order = jax.jit(functools.partial(model_training.pass_rows, config=dc))(d, jax.random.PRNGKey(6))

        def model_phase(ts, d, order):
            def body(i, c):
                return units.model_step(c, i % per_pass, d, order)
            params, opt_state = jax.lax.fori_loop(0, n, body, (ts.model.params, ts.model.opt_state))
            return ts.replace(model=ts.model.replace(params=params, opt_state=opt_state))
        return model_phase, (d, order), n
    if name == "training_pass":
        fixed = _phase_config(cfg.env, {"model.max_passes": str(n), "model.patience": str(n)})
        train = loop.make_train(fixed, env).model.train

        def training(ts, size):
            return ts.replace(model=train(ts.model, ts.buffer, size, jax.random.PRNGKey(4))[0])
        return training, (rows,), n
    if name == "rollout_step":
        def rollout_phase(ts, k):
            buffer = model.rollout(ts.model, ts.agent, ts.buffer, ts.model_buffer, k, jax.random.PRNGKey(2))[0]
            return ts.replace(model_buffer=buffer)
        return rollout_phase, (jnp.int32(n),), n
    if name == "env_step":
        def env_phase(ts):
            return jax.lax.scan(lambda ts, i: (units.env_step(ts, i), None), ts, jnp.arange(n))[0]
        return env_phase, (), n
    if name == "sac_update":
        g3 = cfg.loop.updates_per_step
        real_steps = max(1, n // g3)

        def sac_phase(ts):
            def body(agent_state, k):
                return steps.sac_updates(ts.replace(agent=agent_state), window, k)[0], None
            return ts.replace(agent=jax.lax.scan(body, ts.agent, jax.random.split(ts.key, real_steps))[0])
        return sac_phase, (), real_steps * g3
    if name == "adapt_iteration":
        def adapt_phase(ts):
            return steps.adapt(ts, jnp.int32(n), window, jax.random.PRNGKey(6))[0]
        return adapt_phase, (), n
    raise BenchError(f"unknown unit {name!r}; valid: {', '.join(UNITS)}")


def _time_program(compiled, carry, consts: tuple, calls: int) -> list[float]:
    from ampo_jax.bench import harness

    if not calls:
        return []
    carry = harness.ready(compiled(harness.copy(carry), *consts))  # warm-up; donated: aliases nothing
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        carry = harness.ready(compiled(carry, *consts))
        times.append(time.perf_counter() - t)
    return times


def measure(spec: dict) -> dict:
    """One arm's measurement in this process (its ``XLA_FLAGS`` and variables already set): compile
    s (the whole, and the XLA compile alone), and the seconds per unit of each of ``spec['calls']``
    calls after a warm-up call (none where ``calls`` is 0)."""
    import jax

    from ampo_jax import config as config_lib, envs, loop, xla
    from ampo_jax.bench import harness
    from ampo_jax.trainer import Trainer

    name, calls = spec["unit"], spec["calls"]
    if name == "epoch":
        cfg = config_lib.resolve(spec["env"], spec["algo"], spec["preset"], spec.get("overrides") or {},
                                 seeds=spec.get("seeds", 1))
        trainer = Trainer(cfg, envs.from_config(cfg))
        ts = harness.ready(trainer.start())
        jitted, consts, units = trainer.epoch, (jax.numpy.int32(0),), 1
    else:
        cfg = _phase_config(spec["env"])
        env = envs.from_config(cfg)
        program = loop.make_train(cfg, env)
        with open(spec["state"], "rb") as f:
            ts = jax.device_put(pickle.load(f))
        fn, consts, units = phase_program(name, cfg, env, program, ts)
        jitted = jax.jit(fn, donate_argnums=0)  # as harness.compile_timed jits it
    t = time.perf_counter()
    compiled, xla_compile_s = xla.compile_and_time(jitted.trace(ts, *consts))
    compile_s = time.perf_counter() - t  # tracing, lowering and the XLA compile
    if name == "epoch":  # the epoch program's state, without its metrics
        run = lambda ts, index: compiled(ts, index)[0]  # noqa: E731
    else:
        run = compiled
    times = _time_program(run, ts, consts, calls)
    per_unit = [s / units for s in times]
    return dict(compile_s=compile_s, xla_compile_s=xla_compile_s, unit_s=min(per_unit, default=None),
                unit_s_all=per_unit, units_per_call=units, xla_flags=os.environ.get("XLA_FLAGS", ""),
                load=harness.load(), arm_env={k: os.environ.get(k) for k in spec.get("arm_env", ())})


def worker(spec: dict) -> dict:
    """A child process of ``run_ab``: the state (``spec['make_state']``) or one measurement."""
    if spec.get("make_state"):
        return make_state(spec["env"], spec["state"])
    return measure(spec)


# ----------------------------------------------------------------------------------------------
# The parent: rounds, statistics, the report
# ----------------------------------------------------------------------------------------------


def _child(spec: dict, arm: str | None) -> dict:
    """``worker(spec)`` in a fresh process with ``arm``'s ``XLA_FLAGS`` and variables (None: the
    caller's) and no persistent compilation cache; a failure is a dict with ``error``. The variables
    any arm sets (``spec['arm_env']``) are the arm's alone: the caller's values of them are dropped."""
    env = dict(os.environ, AMPO_JAX_CACHE_DIR="off")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.pop("AMPO_JAX_OWN_CACHE_DIR", None)
    if arm is not None:
        xla_flags, variables = parse_arm(arm)
        env.pop("AMPO_JAX_CONCURRENT_SCHEDULER", None)
        env.pop("AMPO_JAX_OWN_XLA_FLAG", None)  # the arm's flags are all the user's, none inherited
        if xla_flags:
            env["XLA_FLAGS"] = xla_flags
        else:
            env.pop("XLA_FLAGS", None)
        for name in spec.get("arm_env", ()):
            env.pop(name, None)
        env.update(variables)
    try:
        proc = subprocess.run([sys.executable, "-m", "ampo_jax.bench", json.dumps(dict(ab=spec))], env=env,
                              capture_output=True, text=True, timeout=WORKER_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return dict(error=f"timed out after {WORKER_TIMEOUT_S} s")
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1:] or ["(no output)"]
        return dict(error=f"exit {proc.returncode}: {tail[0][:300]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def label(arm: str) -> str:
    return arm if arm else "(package default)"


def summarize(values: list[float]) -> dict:
    v = np.asarray(values, float)
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return dict(n=len(v), min=float(v.min()), q1=float(q1), median=float(med), q3=float(q3), max=float(v.max()),
                spread=float((v.max() - v.min()) / med))


def compare(base: list, other: list) -> dict:
    """``other`` against ``base``, seconds per unit by round (lower is faster; None where a round's run
    failed). Unpaired: the ratio of medians (base over other: above 1 means ``other`` is faster), the
    Mann-Whitney p-value and the verdict. Paired by round (the two ran minutes apart, so the machine's
    drift cancels in their ratio): the per-round ratios' median and range, the Wilcoxon signed-rank
    p-value of their logs and its verdict (p < ``PAIRED_P``; from ``MIN_PAIRED_ROUNDS`` pairs on)."""
    from scipy import stats

    b_ok, o_ok = [v for v in base if v is not None], [v for v in other if v is not None]
    b, o = summarize(b_ok), summarize(o_ok)
    p = float(stats.mannwhitneyu(b_ok, o_ok, alternative="two-sided").pvalue)
    out = dict(speedup=b["median"] / o["median"], p=p, verdict=_verdict(p < VERDICT_P and o["q3"] < b["q1"],
                                                                         p < VERDICT_P and o["q1"] > b["q3"]))
    ratios = np.array([x / y for x, y in zip(base, other) if x is not None and y is not None])
    if len(ratios) >= MIN_PAIRED_ROUNDS:
        pp = float(stats.wilcoxon(np.log(ratios)).pvalue)
        med = float(np.median(ratios))
        out.update(paired_speedup=med, paired_min=float(ratios.min()), paired_max=float(ratios.max()), paired_p=pp,
                   paired_verdict=_verdict(pp < PAIRED_P and med > 1, pp < PAIRED_P and med < 1))
    return out


def _verdict(faster: bool, slower: bool) -> str:
    return "faster" if faster else "slower" if slower else "not separated"


_VARIABLE = re.compile(r"[A-Z][A-Z0-9_]*=")
# Variables the A/B sets itself (a cold compile in every process, the arm's own XLA_FLAGS).
_RESERVED = ("XLA_FLAGS", "AMPO_JAX_CACHE_DIR", "JAX_COMPILATION_CACHE_DIR", "AMPO_JAX_OWN_CACHE_DIR",
             "AMPO_JAX_OWN_XLA_FLAG")


def parse_arm(arm: str) -> tuple[str, dict]:
    """(XLA_FLAGS, variables) of an arm: its ``NAME=VALUE`` tokens with an upper-case name are
    environment variables, the others XLA flags, each given its leading ``--`` where it was left
    out (``A_B=1 a=1 --b=2`` -> ``("--a=1 --b=2", {"A_B": "1"})``)."""
    flags, variables = [], {}
    for token in arm.split():
        if _VARIABLE.match(token):
            name, value = token.split("=", 1)
            if name in _RESERVED:
                hint = " (write XLA flags as the arm's own tokens)" if name == "XLA_FLAGS" else ""
                raise BenchError(f"--ab arm {arm!r} sets {name}, which the A/B sets itself; "
                                 f"not allowed: {', '.join(_RESERVED)}{hint}")
            if name in variables:
                raise BenchError(f"--ab arm {arm!r} sets {name} twice")
            variables[name] = value
        else:
            flags.append(token if token.startswith("--") else "--" + token)
    return " ".join(flags), variables


def normalize(arm: str) -> str:
    """An arm in one spelling: its variables, sorted, then its flags with their ``--``, in the order
    given (XLA reads a repeated flag's last value) (``b=2 B=1 --a=1`` -> ``B=1 --b=2 --a=1``)."""
    flags, variables = parse_arm(arm)
    return " ".join([f"{k}={v}" for k, v in sorted(variables.items())] + ([flags] if flags else []))


def check(arms: list[str], unit: str, rounds: int, calls: int) -> None:
    if len(arms) < 2:
        raise BenchError(f"--ab needs at least two arms, got {len(arms)}")
    if len(set(arms)) != len(arms):
        raise BenchError(f"--ab arms must differ; got {arms}")
    if unit not in UNITS:
        raise BenchError(f"unknown --unit {unit!r}; valid: {', '.join(UNITS)}")
    if rounds < MIN_ROUNDS:
        why = (f": with {rounds} fresh processes per arm the smallest Mann-Whitney p is "
               f"{_smallest_mann_whitney_p(rounds):.3f}, not below {VERDICT_P}, so no verdict could come out"
               if rounds >= 1 else "")
        raise BenchError(f"--rounds must be >= {MIN_ROUNDS}, got {rounds}{why}")
    if calls < 0:
        raise BenchError(f"--calls must be >= 0 (0: time the compile alone), got {calls}")


def run_ab(out_dir: str, arms: list[str], unit: str, env_name: str = "hopper", rounds: int = 8, calls: int = 3,
           algo: str = "ampo", preset: str = "paper", overrides: dict | None = None, seeds: int = 1,
           overwrite: bool = False, log: Callable[[str], None] = print) -> dict:
    """Measure every arm ``rounds`` times, interleaved, and write ``out_dir/ab.json`` and ``ab.md``."""
    from ampo_jax import config as config_lib, envs, rundir
    from ampo_jax.bench import harness

    arms = [normalize(a) for a in arms]
    check(arms, unit, rounds, calls)
    if seeds < 1 or (seeds != 1 and unit != "epoch"):
        raise BenchError(f"--seeds must be >= 1, and above 1 only with --unit epoch; got {seeds} with --unit {unit}")
    if env_name not in envs.ENV_NAMES:
        raise BenchError(f"unknown env {env_name!r}; valid: {', '.join(envs.ENV_NAMES)}")
    if unit == "epoch":
        try:
            config_lib.resolve(env_name, algo, preset, overrides or {}, seeds=seeds)
        except config_lib.ConfigError as err:
            raise BenchError(str(err)) from None
    for name in ("ab.json", "ab.md"):
        if os.path.exists(os.path.join(out_dir, name)) and not overwrite:
            raise BenchError(f"{os.path.join(out_dir, name)} exists; pass --overwrite to replace it, or another --out")
    t0 = time.perf_counter()
    tmp = tempfile.mkdtemp(prefix="ampo_ab_")
    parsed = [parse_arm(a) for a in arms]
    spec = dict(unit=unit, env=env_name, calls=calls, algo=algo, preset=preset, overrides=overrides or {}, seeds=seeds,
                state=os.path.join(tmp, "state.pkl"), arm_env=sorted(set().union(*(v for _, v in parsed))))
    result = dict(unit=unit, env=env_name, rounds=rounds, calls=calls, load_before=harness.load(),
                  machine=harness.machine_info(),
                  arms=[dict(arm=a, flags=f, variables=v, runs=[]) for a, (f, v) in zip(arms, parsed)])
    if unit == "epoch":
        result.update(algo=algo, preset=preset, overrides=overrides or {}, seeds=seeds)
    log(f"ampo bench --ab: {unit} on {env_name}, {len(arms)} arms x {rounds} rounds, load {result['load_before']}")
    try:
        if unit != "epoch":
            made = _child(dict(spec, make_state=True), None)
            if "error" in made:
                raise BenchError(f"could not make the units' start state: {made['error']}")
            log(f"  start state: {made['rows']:,} rows in {made['seconds']:.0f} s")
        for r in range(rounds):
            order = list(range(len(arms))) if r % 2 == 0 else list(range(len(arms)))[::-1]
            for i in order:
                run = _child(spec, arms[i])
                result["arms"][i]["runs"].append(run)
                shown = (f"error: {run['error']}" if "error" in run else f"compile {run['compile_s']:.1f} s" if not calls
                         else f"{run['unit_s'] * 1e3:.3f} ms per unit, compile {run['compile_s']:.1f} s")
                log(f"  round {r + 1}/{rounds} {label(arms[i])}: {shown}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    value, stats = ("unit_s", "unit_s") if calls else ("compile_s", "compile")
    result["measured"] = "run" if calls else "compile"
    for arm in result["arms"]:
        ok = [run for run in arm["runs"] if "error" not in run]
        arm["failed"] = len(arm["runs"]) - len(ok)
        arm["unit_s"] = summarize([run["unit_s"] for run in ok]) if ok and calls else None
        arm["compile"] = summarize([run["compile_s"] for run in ok]) if ok else None
        arm["compile_s"] = arm["compile"]["median"] if ok else None
    base = result["arms"][0]
    for arm in result["arms"][1:]:
        arm["vs_first"] = (compare([r.get(value) for r in base["runs"]], [r.get(value) for r in arm["runs"]])
                           if base[stats] and arm[stats] and min(base[stats]["n"], arm[stats]["n"]) >= 2 else None)
    result["load_after"] = harness.load()
    result["wall_s"] = time.perf_counter() - t0
    os.makedirs(out_dir, exist_ok=True)
    rundir.write_json(os.path.join(out_dir, "ab.json"), result)
    rundir.write_text(os.path.join(out_dir, "ab.md"), markdown(result))
    log(markdown(result))
    return result


def markdown(result: dict) -> str:
    what = result["unit"] + (f" ({result['algo']}, {result['preset']} preset"
                             + (f", {result['seeds']} seeds vmapped" if result.get("seeds", 1) > 1 else "")
                             + "".join(f", {k}={v}" for k, v in result.get("overrides", {}).items()) + ")"
                             if result["unit"] == "epoch" else " (paper preset, AMPO's sizes)")
    compile_only = result["calls"] == 0
    per_process = ("its compile alone, in s of tracing, lowering and the cold XLA compile" if compile_only else
                   f"the best of {result['calls']} calls after a warm-up, in ms per unit; compile: median s of "
                   "tracing, lowering and the cold XLA compile")
    lines = [f"#### A/B{' of the compile' if compile_only else ''}: {what} on {result['env']}, "
             f"{result['rounds']} interleaved rounds",
             "",
             f"{result['machine'].get('cpu', '')}; load {result['load_before']} before, {result['load_after']} after; "
             f"{result['wall_s'] / 60:.1f} min. Per fresh process: {per_process}. Against "
             "the first arm: the ratio of medians with a Mann-Whitney test, and the median (range) of the "
             "per-round ratios with a Wilcoxon signed-rank test; above 1 is faster.",
             "",
             "| arm (variables, XLA_FLAGS) | min | q1 | median | q3 | max |" + ("" if compile_only else " compile s |")
             + " vs first arm | paired by round |",
             "|---|---|---|---|---|---|" + ("" if compile_only else "---|") + "---|---|"]
    scale, digits = (1, 1) if compile_only else (1e3, 3)
    first = result["arms"][0]
    first_failed = (first["compile"] if compile_only else first["unit_s"]) is None
    for arm in result["arms"]:
        s = arm["compile"] if compile_only else arm["unit_s"]
        vs = arm.get("vs_first")
        vs_text = (f"{vs['speedup']:.2f}x, p = {vs['p']:.3f}: **{vs['verdict']}**" if vs else
                   "(first)" if arm is first else "the first arm failed" if first_failed else "too few runs")
        if vs and "paired_speedup" in vs:
            vs_text += (f" | {vs['paired_speedup']:.2f}x ({vs['paired_min']:.2f}-{vs['paired_max']:.2f}), "
                        f"p = {vs['paired_p']:.3f}: **{vs['paired_verdict']}**")
        elif arm is result["arms"][0]:
            vs_text += " | (first)"
        else:
            vs_text += " | too few rounds"
        fail = f" ({arm['failed']} failed)" if arm["failed"] else ""
        if s is None:
            first_error = next(r["error"] for r in arm["runs"] if "error" in r).replace("|", "\\|")
            lines.append(f"| `{label(arm['arm'])}` | every run failed: {first_error} |" + " |" * (6 if compile_only else 7))
            continue
        cells = [f"{s[k] * scale:.{digits}f}" for k in ("min", "q1", "median", "q3", "max")]
        cells += [] if compile_only else [f"{arm['compile_s']:.1f}"]
        lines.append(f"| `{label(arm['arm'])}`{fail} | " + " | ".join(cells) + f" | {vs_text} |")
    return "\n".join(lines) + "\n"
