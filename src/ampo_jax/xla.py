"""Per-program XLA:CPU options: XLA's own scheduler wherever the pool deadlock cannot happen.

Importing the package makes the memory-optimized scheduler every program's default, because with
XLA's default (concurrency-optimized) scheduler two LAPACK factorizations that no data path orders
can run at once, each blocking one of the intra-op pool's threads while it waits for the pool, and on
2 cores the program deadlocks (docs/troubleshooting.md). A program has such a pair only if its jaxpr
does: ``unordered_factorizations`` finds them, and ``compiler_options`` gives every other program
without host callbacks (``CALLBACKS``: their order would no longer be the program's) XLA's default
scheduler back (``jax.stages.Lowered.compile(compiler_options=...)`` sets it for that
program alone). The run's epoch and evaluation programs are compiled through ``compile``.

The analysis is on the jaxpr: calls (``jit``, custom derivatives, ``shard_map``, remat) are inlined,
since XLA inlines them too; a loop (``while``, ``scan``) or a ``cond`` is one unit in the program
around it, whose body runs by itself (a pair inside one body, or inside one branch, is checked there;
two branches never run together). Two units with a factorization are ordered when one reads, through
any chain of equations, what the other wrote.
"""

from __future__ import annotations

import os
import time
from typing import Any, Iterable

from jax.extend import core as jax_core

# LAPACK-backed primitives (custom calls into jaxlib's LAPACK kernels on CPU).
FACTORIZATIONS = frozenset({"cholesky", "lu", "qr", "geqrf", "householder_product", "eigh", "eig", "svd",
                            "schur", "hessenberg", "tridiagonal"})
LOOPS = frozenset({"while", "scan"})
# Host callbacks: under XLA's default scheduler two that no data orders fire in any order (the live
# progress lines of an epoch came out of order), so a program with callbacks keeps the safe one.
CALLBACKS = frozenset({"io_callback", "pure_callback", "debug_callback"})
XLA_DEFAULT_SCHEDULER = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_DEFAULT"}


def _sub_jaxprs(eqn) -> list:
    """The jaxprs in ``eqn``'s params (ClosedJaxpr or Jaxpr, in lists or tuples too)."""
    found = []
    for value in eqn.params.values():
        for v in value if isinstance(value, (list, tuple)) else (value,):
            if isinstance(v, jax_core.ClosedJaxpr):
                found.append(v.jaxpr)
            elif isinstance(v, jax_core.Jaxpr):
                found.append(v)
    return found


def _jaxpr(j):
    return j.jaxpr if isinstance(j, jax_core.ClosedJaxpr) else j


class _Scope:
    """One sequence of equations that XLA may run in any order their data allows."""

    def __init__(self):
        self.units: list[int] = []  # ids of this scope's units that hold a factorization
        self.unordered = False

    def add(self, unit: int, upstream: frozenset) -> None:
        if any(u not in upstream for u in self.units):
            self.unordered = True
        self.units.append(unit)


class _Analysis:
    def __init__(self):
        self.next_id = 0
        self.unordered = False

    def new_unit(self) -> int:
        self.next_id += 1
        return self.next_id

    def body(self, jaxpr) -> None:
        """``jaxpr`` as a scope of its own (a loop body, a branch, the program)."""
        jaxpr = _jaxpr(jaxpr)
        scope = _Scope()
        self.walk(jaxpr, {v: frozenset() for v in jaxpr.invars}, scope)
        self.unordered |= scope.unordered

    def walk(self, jaxpr, env: dict, scope: _Scope) -> list[frozenset]:
        """Walk ``jaxpr`` (its invars' upstream units in ``env``) in ``scope``; its outvars' upstream."""
        jaxpr = _jaxpr(jaxpr)
        for v in jaxpr.constvars:
            env.setdefault(v, frozenset())

        def upstream(vs: Iterable) -> frozenset:
            out = frozenset()
            for v in vs:
                if not isinstance(v, jax_core.Literal):
                    out |= env.get(v, frozenset())
            return out

        for eqn in jaxpr.eqns:
            up = upstream(eqn.invars)
            name, subs = eqn.primitive.name, _sub_jaxprs(eqn)
            if name in FACTORIZATIONS:
                unit = self.new_unit()
                scope.add(unit, up)
                out = up | {unit}
            elif len(subs) == 1 and name not in LOOPS and len(_jaxpr(subs[0]).invars) == len(eqn.invars) \
                    and len(_jaxpr(subs[0]).outvars) == len(eqn.outvars):
                inner = _jaxpr(subs[0])  # a call: inlined
                outs = self.walk(inner, {iv: upstream([ov]) for iv, ov in zip(inner.invars, eqn.invars)}, scope)
                for v, o in zip(eqn.outvars, outs):
                    env[v] = o
                continue
            elif subs:  # a loop or a cond: one unit here, each body a scope of its own
                for s in subs:
                    self.body(s)
                if any(has_primitive(s, FACTORIZATIONS) for s in subs):
                    unit = self.new_unit()
                    scope.add(unit, up)
                    out = up | {unit}
                else:
                    out = up
            else:
                out = up
            for v in eqn.outvars:
                env[v] = out
        return [upstream([v]) for v in jaxpr.outvars]


def has_primitive(jaxpr, names: frozenset) -> bool:
    """Whether ``jaxpr`` (or a jaxpr inside it) has an equation of one of the primitives ``names``."""
    for eqn in _jaxpr(jaxpr).eqns:
        if eqn.primitive.name in names or any(has_primitive(s, names) for s in _sub_jaxprs(eqn)):
            return True
    return False


def unordered_factorizations(jaxpr) -> bool:
    """Whether two LAPACK factorizations of ``jaxpr`` (a ClosedJaxpr or Jaxpr) could run at once."""
    analysis = _Analysis()
    analysis.body(jaxpr)
    return analysis.unordered


def user_chose_scheduler() -> bool:
    """Whether the user's environment chose the CPU scheduler (their choice then holds everywhere)."""
    from ampo_jax import _SCHEDULER_FLAGS, _USER_XLA_FLAGS

    return (any(f in _USER_XLA_FLAGS for f in _SCHEDULER_FLAGS)
            or os.environ.get("AMPO_JAX_CONCURRENT_SCHEDULER") == "1")


def compiler_options(traced) -> dict:
    """The XLA options for the program ``traced`` (``jax.jit(f).trace(...)``): XLA's default
    scheduler where no two factorizations are unordered and no host callback fires, on CPU, unless
    the user chose a scheduler; else none (the package's memory-optimized default holds)."""
    import jax

    if jax.default_backend() != "cpu" or user_chose_scheduler():
        return {}
    if has_primitive(traced.jaxpr, CALLBACKS) or unordered_factorizations(traced.jaxpr):
        return {}
    return dict(XLA_DEFAULT_SCHEDULER)


def compile_and_time(traced) -> tuple[Any, float]:
    """(``traced.lower().compile()`` with ``compiler_options(traced)``, the seconds of the XLA
    compile alone: not the lowering, nor choosing the options)."""
    lowered, options = traced.lower(), compiler_options(traced)
    t = time.perf_counter()
    compiled = lowered.compile(compiler_options=options or None)
    return compiled, time.perf_counter() - t


def compile(traced) -> Any:
    """``traced.lower().compile()`` with ``compiler_options(traced)``."""
    return compile_and_time(traced)[0]
