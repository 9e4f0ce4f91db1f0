"""One MJX physics step whose program holds MuJoCo's forward dynamics as few times as it can.

``mjx.step`` with the RK4 integrator computes the forward dynamics four times per step: once before
the integrator, then once per intermediate stage, and MJX unrolls its loop over the three stages, so a
program that steps an RK4 env holds four copies of the whole forward pass (collision, constraints,
the solver's loop) for XLA to compile. ``step`` does the same arithmetic in the same order with the
four evaluations as one rolled loop: one copy. Euler and implicit steps go to ``mjx.step`` unchanged.

It uses MJX's internal integrator helpers, so it is tied to the pinned ``mujoco-mjx`` version; the
tests compare it with ``mjx.step`` (``tests/test_integrators.py``) and with MuJoCo C
(``tests/test_gym_reference.py``).
"""

from __future__ import annotations

import contextlib
import io

import jax
import jax.numpy as jnp
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):  # mjx prints "Failed to import warp" without a GPU
    from mujoco import mjx
    from mujoco.mjx._src import forward as mjx_forward
    from mujoco.mjx._src import scan as mjx_scan
    from mujoco.mjx._src.types import IntegratorType

# The classic RK4 (MuJoCo's) as four stages, each a row: the stage's step fraction (a), its weight in
# the sum (b), its time offset (c), and whether it is the first (evaluated at the step's start state).
_RK4 = np.array([[0.0, 1.0 / 6.0, 0.0, 1.0],
                 [0.5, 1.0 / 3.0, 0.5, 0.0],
                 [0.5, 1.0 / 3.0, 0.5, 0.0],
                 [1.0, 1.0 / 6.0, 1.0, 0.0]], np.float32)


def rungekutta4(m, d):
    """One RK4 physics step from ``d`` (MJX's ``forward`` then ``rungekutta4``), its four forward
    evaluations one rolled ``lax.scan``: the first at the start state, each next one at the state the
    previous one's derivatives reach. The same sums as MJX's, in the same order."""
    d0 = d
    dt = m.opt.timestep
    integrate = lambda *args: mjx_forward._integrate_pos(*args, dt=dt)

    def stage(carry, row):
        qvel, qacc, act_dot, kqvel, d = carry
        a, b, c, first = row[0], row[1], row[2], row[3] > 0
        kqpos = mjx_scan.flat(m, integrate, "jqv", "q", m.jnt_type, d0.qpos, a * kqvel)
        kqpos = jnp.where(first, d0.qpos, kqpos)  # a quaternion integrated by 0 would be renormalized
        kact = jnp.where(first, d0.act, d0.act + a * d.act_dot * dt)
        kqvel = jnp.where(first, d0.qvel, d0.qvel + a * d.qacc * dt)
        d = mjx_forward.forward(m, d.replace(qpos=kqpos, qvel=kqvel, act=kact, time=d0.time + c * dt))
        return (qvel + b * kqvel, qacc + b * d.qacc, act_dot + b * d.act_dot, kqvel, d), None

    zeros = jax.tree.map(jnp.zeros_like, (d.qvel, d.qacc, d.act_dot))
    (qvel, qacc, act_dot, _, d1), _ = jax.lax.scan(stage, (*zeros, d.qvel, d), jnp.asarray(_RK4))
    d = d1.replace(qpos=d0.qpos, qvel=d0.qvel, act=d0.act, time=d0.time)
    return mjx_forward._advance(m, d, act_dot, qacc, qvel)


def step(m, d):
    """``mjx.step(m, d)``, with RK4's forward evaluations rolled (``rungekutta4``)."""
    if m.opt.integrator != IntegratorType.RK4:
        return mjx.step(m, d)
    return rungekutta4(m, d)
