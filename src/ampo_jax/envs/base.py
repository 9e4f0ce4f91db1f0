"""The environment interface every ampo_jax env implements, stepped in MuJoCo MJX.

An env is a plain Python object holding a compiled-in MJX model; its ``reset`` and ``step`` are pure
functions of pytrees, so they can be jitted, vmapped over env slots and seeds, and scanned.

Conventions (the same for every env):
- actions live in [-1, 1]^act_dim and are mapped affinely onto each actuator's ``ctrlrange``;
- ``step`` returns the state the agent acts on next. When the step ends an episode (terminated or
  truncated) the env auto-resets to a *freshly drawn* random start state, so ``state.obs`` is the new
  episode's first observation, while ``state.next_obs`` keeps the true observation the step reached
  (what a dynamics model must learn from);
- ``terminated`` (the MDP ended: the robot fell) and ``truncated`` (the time limit, ``episode_length``
  steps) are separate flags and never both true;
- ``termination_fn(next_obs)`` decides termination from observations alone, for model rollouts; it
  agrees exactly with the env's own ``terminated``, which each env computes from its physics state;
- a non-finite state terminates on every env (a non-finite observation in ``termination_fn``), so a
  slot whose simulation blew up restarts instead of stepping NaNs for the rest of its episode (the
  terminal transition itself is non-finite: a training loop that stores it is stopped by its NaN
  guard). A state can be non-finite where its observation is not (an infinite velocity that the
  observation clips, or the unobserved x position): the env terminates there, ``termination_fn``
  on that observation does not.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
from typing import Optional

import jax
import jax.numpy as jnp
import mujoco
from flax import struct

from ampo_jax.envs import contacts, integrators

with contextlib.redirect_stdout(io.StringIO()):  # mjx prints "Failed to import warp" without a GPU
    from mujoco import mjx


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """Static facts about an env that the rest of the library sizes itself from."""

    name: str
    obs_dim: int
    act_dim: int
    episode_length: int
    dt: float  # seconds of simulated time per env step (timestep * n_frames)
    model: str = "gym"  # which model files and solver: "gym" (Gym's own) or "fast" (Brax's, tuned)
    action_low: float = -1.0
    action_high: float = 1.0


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """MuJoCo solver settings applied to the model before it is put on device (``None`` keeps the XML's)."""

    solver: Optional[str] = None  # "newton" | "cg"
    iterations: Optional[int] = None
    ls_iterations: Optional[int] = None
    eulerdamp: Optional[bool] = None  # False disables implicit damping in the Euler integrator

    def apply(self, model: mujoco.MjModel) -> None:
        if self.solver is not None:
            solvers = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}
            if self.solver not in solvers:
                raise ValueError(f"solver must be one of {sorted(solvers)}, got {self.solver!r}")
            model.opt.solver = solvers[self.solver]
        if self.iterations is not None:
            model.opt.iterations = self.iterations
        if self.ls_iterations is not None:
            model.opt.ls_iterations = self.ls_iterations
        if self.eulerdamp is not None:
            flag = int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
            if self.eulerdamp:
                model.opt.disableflags &= ~flag
            else:
                model.opt.disableflags |= flag


class EnvState(struct.PyTreeNode):
    """State of one env slot (add leading axes with vmap for many slots).

    obs:        [obs_dim] observation the agent acts on (after an auto-reset: the new episode's first)
    next_obs:   [obs_dim] true observation reached by the last step, before any auto-reset
    reward:     []  reward of the last step
    terminated: []  bool, the last step ended the MDP
    truncated:  []  bool, the last step hit the time limit without terminating
    t:          []  int32, steps taken in the current episode
    key:        PRNG key that draws the start states of future auto-resets
    data:       mjx.Data of the current episode's physics
    """

    data: mjx.Data
    obs: jax.Array
    next_obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    t: jax.Array
    key: jax.Array


class MjxEnv:
    """Base class: subclasses give the observation, reward, termination and start-state distribution.

    Subclass hooks (all pure functions of ``mjx.Data``):
      ``_obs(data) -> [obs_dim]``, ``_reward(data0, data1, ctrl) -> []``,
      ``_terminated(data) -> []`` (the task's rule on a finite physics state),
      ``_terminated_obs(next_obs) -> [...]`` (the same rule on finite observations, batched over any
      leading axes) and ``_start_qpos_qvel(key)``. Non-finiteness is added here, for every env.

    ``c_contact_frames`` traces the physics with MuJoCo C's plane-capsule contact frames
    (``envs.contacts``) instead of MJX's.
    """

    name: str = ""

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        *,
        n_frames: int,
        episode_length: int = 1000,
        solver: Optional[SolverOptions] = None,
        model: str = "gym",
        c_contact_frames: bool = False,
    ):
        if solver is not None:
            solver.apply(mj_model)
        if mj_model.opt.solver == mujoco.mjtSolver.mjSOL_PGS:
            raise ValueError(f"{self.name}: MJX has no PGS solver, which this model file asks for; "
                             "give solver=SolverOptions(solver='newton') (or 'cg')")
        self.c_contact_frames = bool(c_contact_frames)
        self.mj_model = mj_model
        self.sys = mjx.put_model(mj_model)
        self.n_frames = int(n_frames)
        self.episode_length = int(episode_length)
        self.dt = float(mj_model.opt.timestep) * self.n_frames
        lo, hi = mj_model.actuator_ctrlrange[:, 0], mj_model.actuator_ctrlrange[:, 1]
        self._ctrl_center = jnp.asarray((hi + lo) / 2, jnp.float32)
        self._ctrl_half_range = jnp.asarray((hi - lo) / 2, jnp.float32)
        self._init_qpos = jnp.asarray(mj_model.qpos0, jnp.float32)
        obs_dim = int(jax.eval_shape(lambda: self._obs(mjx.make_data(self.sys))).shape[-1])
        self.spec = EnvSpec(
            name=self.name,
            obs_dim=obs_dim,
            act_dim=int(mj_model.nu),
            episode_length=self.episode_length,
            dt=self.dt,
            model=model,
        )
        # Jitted once here so that eager callers get compiled speed and the same argument types
        # (committed-ness included) as jitted callers; under an outer jit/vmap they are inlined.
        self.reset = jax.jit(self._reset)
        self.step = jax.jit(self._step)

    # ----- subclass hooks -----------------------------------------------------------------------
    def _start_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        raise NotImplementedError

    def _obs(self, data: mjx.Data) -> jax.Array:
        raise NotImplementedError

    def _reward(self, data0: mjx.Data, data1: mjx.Data, ctrl: jax.Array) -> jax.Array:
        raise NotImplementedError

    def _terminated(self, data: mjx.Data) -> jax.Array:
        raise NotImplementedError

    def _terminated_obs(self, next_obs: jax.Array) -> jax.Array:
        raise NotImplementedError

    # Where the task's known reward comes from, for a planner that scores imagined transitions
    # without a learned reward (``planner.objective``); None: the task has none.
    known_reward_source: Optional[str] = None

    def known_reward(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """[...]: the task's known reward of the transitions ``(obs, action, next_obs)`` (actions in
        [-1, 1], batched over leading axes), a pure function of them; only where
        ``known_reward_source`` is set."""
        raise NotImplementedError(f"{self.name} has no known reward")

    # ----- shared machinery ---------------------------------------------------------------------
    def termination_fn(self, next_obs: jax.Array) -> jax.Array:
        """bool[...]: whether reaching ``next_obs: [..., obs_dim]`` ends the episode: a non-finite
        entry, or the task's rule."""
        return jnp.logical_not(jnp.all(jnp.isfinite(next_obs), axis=-1)) | self._terminated_obs(next_obs)

    def terminated(self, data: mjx.Data) -> jax.Array:
        """bool[]: whether the physics state ``data`` ends the episode: a non-finite position or
        velocity, or the task's rule."""
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        return jnp.logical_not(finite) | self._terminated(data)

    def _noisy_start(self, key: jax.Array, qpos_scale: float, qvel_scale: float,
                     qvel_normal: bool = False) -> tuple[jax.Array, jax.Array]:
        """Gym's start states: qpos0 + U(-qpos_scale, qpos_scale), and qvel = U(-qvel_scale, qvel_scale)
        or, with ``qvel_normal``, qvel = qvel_scale * N(0, 1)."""
        kq, kv = jax.random.split(key)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        qpos = self._init_qpos + jax.random.uniform(kq, (nq,), minval=-qpos_scale, maxval=qpos_scale)
        if qvel_normal:
            qvel = qvel_scale * jax.random.normal(kv, (nv,))
        else:
            qvel = jax.random.uniform(kv, (nv,), minval=-qvel_scale, maxval=qvel_scale)
        return qpos, qvel

    def _start(self, key: jax.Array) -> tuple[mjx.Data, jax.Array]:
        qpos, qvel = self._start_qpos_qvel(key)
        data = mjx.make_data(self.sys).replace(qpos=qpos, qvel=qvel)
        return data, self._obs(data)

    def _physics_step(self, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        data = data.replace(ctrl=ctrl)
        with contacts.c_contact_frames() if self.c_contact_frames else contextlib.nullcontext():
            return jax.lax.scan(lambda d, _: (integrators.step(self.sys, d), None), data, None, self.n_frames)[0]

    def action_to_ctrl(self, action: jax.Array) -> jax.Array:
        """Map an action in [-1, 1]^act_dim (clipped) onto the actuators' control ranges."""
        return self._ctrl_center + self._ctrl_half_range * jnp.clip(action, -1.0, 1.0)

    def _reset(self, key: jax.Array) -> EnvState:
        """A fresh episode from a random start state; same key, same state."""
        key, start_key = jax.random.split(key)
        data, obs = self._start(start_key)
        false = jnp.zeros((), bool)
        return EnvState(
            data=data,
            obs=obs,
            next_obs=obs,
            reward=jnp.zeros((), jnp.float32),
            terminated=false,
            truncated=false,
            t=jnp.zeros((), jnp.int32),
            key=key,
        )

    def _step(self, state: EnvState, action: jax.Array) -> EnvState:
        """One env step with auto-reset. ``action: [act_dim]`` (vmap for batches)."""
        action = jnp.asarray(action)
        expected = (self.spec.act_dim,)
        if action.shape != expected:
            raise ValueError(
                f"{self.name}: action must have shape {expected} (act_dim={self.spec.act_dim}), "
                f"got {action.shape}; vmap step over batches of env states"
            )
        ctrl = self.action_to_ctrl(action.astype(jnp.float32))
        data1 = self._physics_step(state.data, ctrl)
        next_obs = self._obs(data1)
        reward = self._reward(state.data, data1, ctrl).astype(jnp.float32)
        terminated = self.terminated(data1)
        t = state.t + 1
        truncated = jnp.logical_and(t >= self.episode_length, jnp.logical_not(terminated))
        done = jnp.logical_or(terminated, truncated)
        key, start_key = jax.random.split(state.key)
        data, obs = jax.lax.cond(done, self._start, lambda _: (data1, next_obs), start_key)
        return EnvState(
            data=data,
            obs=obs,
            next_obs=next_obs,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            t=jnp.where(done, 0, t).astype(jnp.int32),
            key=key,
        )
