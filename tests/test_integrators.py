"""``envs.integrators.step`` (RK4's four forward evaluations as one rolled loop) against ``mjx.step``:
the same physics to float32 rounding, and a program with one copy of the forward dynamics instead
of four."""

import contextlib
import io

import jax
import numpy as np
import pytest

from ampo_jax import envs
from ampo_jax.envs import integrators

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

STEPS = 25  # physics steps per comparison (hopper: 0.05 s of simulated time)


def count_equations(jaxpr) -> int:
    """Equations of ``jaxpr`` and of every jaxpr inside it (loop bodies, branches, calls), a scan's
    body counted once per iteration its lowering unrolls: the program XLA gets to compile."""
    n = 0
    for eqn in jaxpr.eqns:
        n += 1
        copies = 1
        if eqn.primitive.name == "scan":
            unroll = eqn.params["unroll"]
            copies = eqn.params["length"] if unroll is True else max(1, min(int(unroll), eqn.params["length"]))
        for value in eqn.params.values():
            for v in value if isinstance(value, (list, tuple)) else (value,):
                if isinstance(v, jax.extend.core.ClosedJaxpr):
                    n += copies * count_equations(v.jaxpr)
                elif isinstance(v, jax.extend.core.Jaxpr):
                    n += copies * count_equations(v)
    return n


def start(name, seed=0):
    env = envs.make(name)
    data = env._start(jax.random.key(seed))[0]
    ctrl = jax.random.uniform(jax.random.key(seed + 1), (STEPS, env.sys.nu), minval=-1.0, maxval=1.0)
    return env, data, ctrl


def run(step, sys, data, ctrl):
    def body(d, c):
        d = step(sys, d.replace(ctrl=c))
        return d, (d.qpos, d.qvel)
    return jax.jit(lambda d, c: jax.lax.scan(body, d, c)[1])(data, ctrl)


@pytest.mark.parametrize("name", ["inverted_pendulum", *(pytest.param(n, marks=pytest.mark.slow)
                                                          for n in ("hopper", "ant"))])
def test_rolled_rk4_is_mjx_rk4_to_float32_rounding(name):
    """Inverted pendulum (a cart's slide joint and a pole's hinge), hopper (hinges on a slide, floor
    contacts) and ant (a free joint: its quaternion's first stage must be the start's, not one
    integrated by zero and renormalized): every qpos and qvel of 25 physics steps under random
    controls within 1e-4 of ``mjx.step``'s, most of them much closer. Hopper and ant are slow tests:
    the two programs of hopper took 52 s to compile on 2 cores (inverted pendulum's 15 s)."""
    env, data, ctrl = start(name)
    assert env.sys.opt.integrator == mjx.IntegratorType.RK4
    ours = run(integrators.step, env.sys, data, ctrl)
    theirs = run(mjx.step, env.sys, data, ctrl)
    for a, b in zip(ours, theirs):
        a, b = np.asarray(a), np.asarray(b)
        assert np.isfinite(a).all()
        scale = np.maximum(1.0, np.abs(b))
        assert np.max(np.abs(a - b) / scale) < 1e-4
        assert np.median(np.abs(a - b) / scale) < 1e-6


def test_euler_envs_step_as_mjx_does():
    """HalfCheetah's file uses Euler: ``integrators.step`` is ``mjx.step`` there, to the bit."""
    env, data, ctrl = start("halfcheetah")
    assert env.sys.opt.integrator == mjx.IntegratorType.EULER
    for a, b in zip(run(integrators.step, env.sys, data, ctrl), run(mjx.step, env.sys, data, ctrl)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("name", ["hopper", "walker2d", "ant", "inverted_pendulum", "humanoid"])
def test_rolled_rk4_program_holds_one_forward_pass(name):
    """The step's program (its jaxpr with unrolled loop bodies counted per copy) is under 0.4x
    ``mjx.step``'s, which holds the forward dynamics four times (tracing only, nothing compiled)."""
    env, data, ctrl = start(name)
    size = lambda step: count_equations(jax.make_jaxpr(lambda d: step(env.sys, d))(data).jaxpr)
    ours, theirs = size(integrators.step), size(mjx.step)
    assert ours < 0.4 * theirs, (ours, theirs)
