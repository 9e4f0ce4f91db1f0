"""Per-program XLA options (``ampo_jax.xla``): the pool-deadlock analysis on jaxprs with a known
answer, on the envs' steps, and the deadlock reproducer under the package's defaults (bounded)."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from ampo_jax import envs, xla

EYE = jnp.eye(3)


def _two(a, b):
    return jnp.linalg.cholesky(a), jnp.linalg.cholesky(b)


def _chain(a, b):
    c = jnp.linalg.cholesky(a)
    return jnp.linalg.cholesky(c @ c.T + b)


def _loop(a):
    return jax.lax.fori_loop(0, 3, lambda i, x: jnp.linalg.cholesky(x @ x.T + EYE), a)


def _two_loops(a, b):
    return _loop(a), _loop(b)


def _branches(p, a, b):
    return jax.lax.cond(p, lambda: jnp.linalg.cholesky(a), lambda: jnp.linalg.cholesky(b))


def _pair_in_a_body(a, b):
    return jax.lax.fori_loop(0, 3, lambda i, c: _two(c[0] @ c[0].T + EYE, c[1] @ c[1].T + EYE), (a, b))


def _lu_and_cholesky(a, b):
    return jnp.linalg.cholesky(a), jnp.linalg.solve(b, a)


def _inner_jit_pair(a, b):  # a call XLA inlines: its factorization runs beside the outer one
    return jax.jit(jnp.linalg.cholesky)(a), jnp.linalg.cholesky(b)


@pytest.mark.parametrize("fn, args, unordered", [
    (_two, (EYE, EYE), True),
    (_chain, (EYE, EYE), False),
    (_loop, (EYE,), False),
    (_two_loops, (EYE, EYE), True),
    (_branches, (True, EYE, EYE), False),
    (_pair_in_a_body, (EYE, EYE), True),
    (_lu_and_cholesky, (EYE, EYE), True),
    (_inner_jit_pair, (EYE, EYE), True),
    (lambda a: jnp.tanh(a @ a), (EYE,), False),
])
def test_unordered_factorizations(fn, args, unordered):
    traced = jax.jit(fn).trace(*args)
    assert xla.unordered_factorizations(traced.jaxpr) is unordered
    assert xla.compiler_options(traced) == ({} if unordered else xla.XLA_DEFAULT_SCHEDULER)


def test_a_program_with_host_callbacks_keeps_the_safe_scheduler():
    def with_callback(x):
        jax.debug.callback(lambda v: None, x)
        return jnp.tanh(x)

    def in_a_loop(x):
        return jax.lax.fori_loop(0, 2, lambda i, c: with_callback(c), x)

    for fn in (with_callback, in_a_loop):
        assert xla.compiler_options(jax.jit(fn).trace(jnp.ones(3))) == {}


@pytest.mark.parametrize("name, model, unordered", [
    ("hopper", "gym", False),  # RK4 and Newton: one chain of factorizations
    pytest.param("humanoid", "gym", False, marks=pytest.mark.slow),  # 19 s to trace (env_cases.py)
    ("humanoid", "fast", True), ("hopper", "fast", True),  # Euler's implicit damping beside the solver's
])
def test_env_steps(name, model, unordered):
    env = envs.make(name, model=model)
    # shapes only: a real reset would compile and run the MJX forward first (20 s for humanoid)
    state = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), 1))
    traced = jax.jit(jax.vmap(env.step)).trace(state, jnp.zeros((1, env.spec.act_dim)))
    assert xla.unordered_factorizations(traced.jaxpr) is unordered


REPRODUCER = """
import ampo_jax, jax, jax.numpy as jnp
from ampo_jax import xla
def two(a, b):
    return jnp.linalg.cholesky(a).sum() + jnp.linalg.cholesky(b).sum()
k1, k2 = jax.random.split(jax.random.PRNGKey(0))
m = lambda k: (lambda x: x @ jnp.swapaxes(x, 1, 2) + 23 * jnp.eye(23))(jax.random.normal(k, (128, 23, 23)))
a, b = m(k1), m(k2)
traced = jax.jit(two).trace(a, b)
assert xla.compiler_options(traced) == {}, xla.compiler_options(traced)
f = xla.compile(traced)
for _ in range(3000):
    f(a, b).block_until_ready()
print("done")
"""


def test_the_deadlock_reproducer_finishes_under_the_package_defaults():
    """Two independent batched Cholesky factorizations: the program the deadlock was seen in (it hung
    within 1,500 calls under XLA's default scheduler on 2 cores). 3,000 calls, bounded by a timeout."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "AMPO_JAX_CONCURRENT_SCHEDULER")}
    p = subprocess.run([sys.executable, "-c", REPRODUCER], env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and p.stdout.strip() == "done", p.stderr[-2000:]


def test_a_users_scheduler_choice_holds_for_every_program():
    probe = ("import ampo_jax, jax, jax.numpy as jnp; from ampo_jax import xla; "
             "print(xla.compiler_options(jax.jit(jnp.tanh).trace(jnp.ones(3))))")
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "AMPO_JAX_CONCURRENT_SCHEDULER")}
    run = lambda extra: subprocess.run([sys.executable, "-c", probe], env={**env, **extra}, capture_output=True,
                                       text=True, check=True).stdout.strip()
    assert run({}) == str(xla.XLA_DEFAULT_SCHEDULER)
    assert run({"XLA_FLAGS": "--xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}) == "{}"
    assert run({"AMPO_JAX_CONCURRENT_SCHEDULER": "1"}) == "{}"
