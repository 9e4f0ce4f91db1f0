"""The one timing harness of ``ampo bench`` and the speed scripts in experiments/.

- blocking and copying: ``ready`` (``jax.block_until_ready``), ``copy`` (a fresh copy of a pytree,
  so that a donated copy leaves the caller's arrays valid);
- compiling and timing calls: ``compile_timed`` (jit, lower and compile, timed), ``call_timed`` (one
  call, its result blocked on), ``time_calls`` (each of ``repeats`` calls), ``median``;
- per-unit rates in the three modes ``ampo bench`` compares: ``eager_rate`` (op by op),
  ``per_step_rate`` (one jitted call per unit, carry donated) and ``compiled_rate`` (many units in
  one program);
- the hardware reference: ``matmul_gflops`` (a chain of dependent float32 matmuls);
- what XLA says about a program: ``xla_flops``, ``xla_memory``;
- the process and the machine: ``peak_rss``, ``reset_peak_rss``, ``load``, ``machine_info``.
"""

from __future__ import annotations

import contextlib
import datetime
import os
import platform
import resource
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ampo_jax import dynamics, sac, xla

# ----------------------------------------------------------------------------------------------
# Blocking, compiling, timing
# ----------------------------------------------------------------------------------------------


def ready(tree):
    """``tree`` once every array in it is computed."""
    return jax.block_until_ready(tree)


def copy(tree):
    """A fresh copy of every array of ``tree`` (donate the copy, keep the original valid)."""
    return jax.tree.map(jnp.copy, tree)


def compile_timed(fn: Callable, *args, donate_argnums=()) -> tuple[Any, float]:
    """(compiled program, seconds) of ``jax.jit(fn)`` traced, lowered and compiled with the
    package's per-program options (``xla.compile``; a persistent-cache hit makes the XLA compile short)."""
    t = time.perf_counter()
    compiled = xla.compile(jax.jit(fn, donate_argnums=donate_argnums).trace(*args))
    return compiled, time.perf_counter() - t


def call_timed(call: Callable[[], Any]) -> tuple[Any, float]:
    """(result, wall seconds) of ``call()``, its result blocked on."""
    t = time.perf_counter()
    out = ready(call())
    return out, time.perf_counter() - t


def time_calls(call: Callable[[], Any], repeats: int) -> list[float]:
    """Wall seconds of each of ``repeats`` calls of ``call()``, its result blocked on."""
    return [call_timed(call)[1] for _ in range(repeats)]


def median(times: Sequence[float]) -> float:
    return float(np.median(times))


# ----------------------------------------------------------------------------------------------
# Per-unit rates: eager, per-step jit, compiled
# ----------------------------------------------------------------------------------------------


def eager_rate(step: Callable, carry, consts: tuple, n: int) -> tuple[float | None, Any]:
    """Seconds per unit of ``step(carry, i, *consts)`` op by op (one warm-up unit first, since each
    primitive compiles on its first eager use: 40 s for a hopper env step on 2 CPU cores); None if
    ``n`` is 0."""
    if n == 0:
        return None, carry
    with jax.disable_jit():
        carry = ready(step(carry, jnp.int32(0), *consts))
        t = time.perf_counter()
        for i in range(1, n + 1):
            carry = step(carry, jnp.int32(i), *consts)
        ready(carry)
    return (time.perf_counter() - t) / n, carry


def per_step_rate(step: Callable, carry, consts: tuple, n: int) -> tuple[float, float, float, Any]:
    """(compile s, seconds per unit, FLOPs per unit, carry) of ``step`` jitted, its carry donated (a
    copy of it: the caller's arrays stay valid), called ``n`` times from Python after one warm-up call."""
    compiled, compile_s = compile_timed(step, carry, jnp.int32(0), *consts, donate_argnums=0)
    carry = ready(compiled(copy(carry), jnp.int32(0), *consts))  # donated: must alias nothing
    t = time.perf_counter()
    for i in range(1, n + 1):
        carry = compiled(carry, jnp.int32(i), *consts)
    ready(carry)
    return compile_s, (time.perf_counter() - t) / n, xla_flops(compiled), carry


def compiled_rate(fn: Callable, carry, consts: tuple, units: int, repeats: int) -> tuple[float, float, Any]:
    """(compile s, seconds per unit, carry) of ``fn(carry, *consts) -> carry`` doing ``units`` units in
    one program, its carry donated: the best of ``repeats`` calls after one warm-up call."""
    compiled, compile_s = compile_timed(fn, carry, *consts, donate_argnums=0)
    carry = ready(compiled(copy(carry), *consts))  # donated: must alias nothing
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        carry = ready(compiled(carry, *consts))
        best = min(best, time.perf_counter() - t)
    return compile_s, best / units, carry


# ----------------------------------------------------------------------------------------------
# The hardware reference and XLA's figures
# ----------------------------------------------------------------------------------------------


def matmul_gflops(n: int, chain: int, repeats: int) -> dict:
    """GFLOP/s of ``chain`` dependent [n, n] @ [n, n] float32 matmuls in one jitted program (median of
    ``repeats`` calls after a warm-up)."""
    x = jax.random.normal(jax.random.PRNGKey(0), (n, n)) / np.sqrt(n)
    w = jax.random.normal(jax.random.PRNGKey(1), (n, n)) / np.sqrt(n)

    def f(x, w):
        for _ in range(chain):
            x = x @ w
        return x

    compiled, _ = compile_timed(f, x, w)
    ready(compiled(x, w))
    s = median(time_calls(lambda: compiled(x, w), repeats))
    gflop = 2.0 * n**3 * chain / 1e9
    return dict(n=n, chain=chain, gflop=gflop, s=s, gflops=gflop / s)


@contextlib.contextmanager
def unblocked():
    """Programs traced inside run big batches in one piece, not in ``nets.map_blocks`` blocks (the
    policy's ``sac.ACT_BLOCK``, the model step's ``dynamics.STEP_BLOCK``): XLA's cost analysis counts
    a loop body once, so the FLOPs of a blocked program would come out per block."""
    saved = sac.ACT_BLOCK, dynamics.STEP_BLOCK
    sac.ACT_BLOCK = dynamics.STEP_BLOCK = 1 << 62
    try:
        yield
    finally:
        sac.ACT_BLOCK, dynamics.STEP_BLOCK = saved


def unit_flops(step: Callable, carry, consts: tuple) -> float:
    """XLA's FLOP count of one ``step(carry, i, *consts)`` traced ``unblocked`` (through a new
    function: jit's trace cache would otherwise hand back the blocked trace of ``step``)."""
    with unblocked():
        return xla_flops(compile_timed(lambda *args: step(*args), carry, jnp.int32(0), *consts)[0])


def xla_flops(compiled) -> float:
    """FLOPs of a compiled program by XLA's cost analysis (a loop body counts once); NaN if XLA
    gives none."""
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0]
    return float(ca.get("flops", float("nan"))) if ca else float("nan")


def xla_memory(compiled) -> dict:
    """XLA's memory analysis of a compiled program in bytes (argument, output, temp, alias, code)."""
    mem = compiled.memory_analysis()
    if mem is None:
        return {}
    names = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes", "alias_size_in_bytes",
             "generated_code_size_in_bytes")
    return {name: int(getattr(mem, name, 0)) for name in names}


# ----------------------------------------------------------------------------------------------
# The process and the machine
# ----------------------------------------------------------------------------------------------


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


def device_peak_bytes() -> int | None:
    """The accelerator's peak bytes in use so far; None on the CPU."""
    device = jax.devices()[0]
    if device.platform == "cpu":
        return None
    return int((device.memory_stats() or {}).get("peak_bytes_in_use", 0))


def load() -> str:
    """The machine's load averages (1, 5, 15 min), or "n/a"."""
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def cpu_name() -> str:
    """The CPU's model name (/proc/cpuinfo), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """When and where a measurement ran: UTC date, CPU, cores, platform, the JAX device, the package
    versions (``run.device_info``, ``run.versions``: what a run directory records) and XLA_FLAGS."""
    from ampo_jax import run

    return dict(date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                cpu=cpu_name(), cpu_count=os.cpu_count(), platform=platform.platform(), device=run.device_info(),
                versions=run.versions(), xla_flags=os.environ.get("XLA_FLAGS", ""))
