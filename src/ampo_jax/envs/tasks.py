"""The paper's environments: observations, rewards, termination and start states.

Observations, rewards and termination follow the Gym MuJoCo (v2) tasks that MBPO and AMPO use, with
MBPO's truncated observations for ant (27-d) and humanoid (45-d). Each task can be built from two
model files (``model=``):

- ``"gym"`` (the default): Gym's own model file (``assets/gym/``, vendored from Gymnasium 1.2.2, the
  files Gym's v2 tasks ship), with its timestep, integrator, contacts and tendons, MuJoCo C's
  plane-capsule contact frames (``envs.contacts``) and a Newton solver with the file's iteration
  count. Humanoid's file asks for PGS, which MJX lacks: it gets Newton with the same 50 iterations.
- ``"fast"``: Brax's MJX-ready, collision-trimmed model file with a speed-tuned solver
  (``envs.default_solver(name, "fast")``): Euler instead of RK4, feet-only floor contacts, no humanoid tendons.

The fixed swimmer is ours (``assets/fixed_swimmer.xml``) under both names. Every env computes
``terminated`` from its physics state in ``_terminated`` and, separately, from observations in
``_terminated_obs``; the tests check that the two agree on real transitions.

Deviations from Gym, all deliberate:
- ant's contact cost and humanoid's impact cost read ``cfrc_ext`` from MJX's ``rne_postconstraint``
  on the step's final physics state, as MuJoCo 1.50 (mujoco-py 1.50, which MBPO and AMPO pin)
  computed it in every forward pass;
- humanoid's forward reward uses the centre of mass after the step (Gym reads it one physics
  sub-step stale);
- every env terminates on a non-finite state (Gym v2's hopper, ant and inverted_pendulum
  already did).
"""

from __future__ import annotations

import importlib.resources
import os
import re

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from ampo_jax.envs.base import MjxEnv, SolverOptions


MODELS = ("gym", "fast")


def _brax_asset(filename: str) -> str:
    import brax.envs

    return os.path.join(os.path.dirname(brax.envs.__file__), "assets", filename)


def _cfrc_ext(sys, data) -> jax.Array:
    """The external (contact) force on every body, [nbody, 6], of the forward pass behind ``data``
    (``mjx.step`` leaves its kinematics and constraint forces in the data it returns), as MuJoCo's
    ``mj_rnePostConstraint`` computes it."""
    return mjx.rne_postconstraint(sys, data).cfrc_ext


def _our_asset(*parts: str) -> str:
    return str(importlib.resources.files("ampo_jax.envs").joinpath("assets", *parts))


def _load(path: str) -> mujoco.MjModel:
    """Compile a model file. ``<compiler settotalmass>`` is deprecated in MuJoCo 3.17 and makes the
    compiler drop a MUJOCO_LOG.TXT in the working directory, so it is applied after compiling
    instead, with ``mj_setTotalmass`` (the same scaling of masses and inertias)."""
    with open(path) as f:
        xml = f.read()
    match = re.search(r'\s+settotalmass="([^"]+)"', xml)
    if match is None:
        return mujoco.MjModel.from_xml_path(path)
    model = mujoco.MjModel.from_xml_string(xml.replace(match.group(0), ""))
    mujoco.mj_setTotalmass(model, float(match.group(1)))
    mujoco.mj_setConst(model, mujoco.MjData(model))
    return model


def model_file(cls: type["_Task"], model: str) -> str:
    """The path of the model file that ``cls`` is built from under ``model`` ("gym" or "fast")."""
    if model not in MODELS:
        raise ValueError(f"unknown env model {model!r}; valid: {', '.join(MODELS)}")
    if cls.our_asset:
        return _our_asset(cls.xml)
    return _our_asset("gym", cls.xml) if model == "gym" else _brax_asset(cls.xml)


class _Task(MjxEnv):
    """An env built from one model file, ``xml``: Gym's (``assets/gym/``) or Brax's of that name, or
    ours for both with ``our_asset``; stepped ``frames`` physics steps per env step (Gym's frame
    skip). ``_setup(model)`` reads model constants before compiling."""

    xml = ""
    our_asset = False
    frames = 1

    def __init__(self, model="gym", solver=None, episode_length=1000):
        mj_model = _load(model_file(type(self), model))
        self._setup(mj_model)
        super().__init__(mj_model, n_frames=self.frames, episode_length=episode_length, solver=solver,
                         model=model, c_contact_frames=model == "gym")

    def _setup(self, model: mujoco.MjModel) -> None:
        pass


class _PlanarWalker(_Task):
    """Shared by hopper and walker2d: root joints (x slide, z slide, y hinge) then limb hinges.

    obs = [torso height, qpos[2:], clip(qvel, -10, 10)].
    reward = forward velocity + healthy bonus - ctrl_cost_weight * |ctrl|^2.
    """

    frames = 4
    healthy_reward = 1.0
    ctrl_cost_weight = 1e-3
    reset_noise_scale = 5e-3
    velocity_clip = 10.0

    def _setup(self, model):
        # world z of the torso = qpos[1] + this: 0 in Gym's files (the rootz joint's ref is the rest
        # height), the rest height in Brax's (which drop the ref)
        self._torso_rest_z = float(model.body("torso").pos[2] - model.qpos0[1])

    def _start_qpos_qvel(self, key):
        return self._noisy_start(key, self.reset_noise_scale, self.reset_noise_scale)

    def _height(self, data):
        return data.qpos[1] + self._torso_rest_z

    def _observed_qvel(self, data):
        return jnp.clip(data.qvel, -self.velocity_clip, self.velocity_clip)

    def _obs(self, data):
        return jnp.concatenate([self._height(data)[None], data.qpos[2:], self._observed_qvel(data)])

    def _reward(self, data0, data1, ctrl):
        forward = (data1.qpos[0] - data0.qpos[0]) / self.dt
        return forward + self.healthy_reward - self.ctrl_cost_weight * jnp.sum(jnp.square(ctrl))


class Hopper(_PlanarWalker):
    """Hopper (11-d obs, 3-d action). Gym's rule: healthy iff the state is finite, all of
    ``[qpos[2:], qvel]`` are inside (-100, 100), height > 0.7 and |pitch| < 0.2. Velocities enter as
    observed (clipped to +-10), so that the rule is a function of the observation."""

    name = "hopper"
    xml = "hopper.xml"

    def _terminated(self, data):
        state = jnp.concatenate([data.qpos[2:], self._observed_qvel(data)])
        healthy = jnp.all(jnp.abs(state) < 100.0) & (self._height(data) > 0.7) & (jnp.abs(data.qpos[2]) < 0.2)
        return jnp.logical_not(healthy)

    def _terminated_obs(self, next_obs):
        height, angle = next_obs[..., 0], next_obs[..., 1]
        healthy = jnp.all(jnp.abs(next_obs[..., 1:]) < 100.0, axis=-1) & (height > 0.7) & (jnp.abs(angle) < 0.2)
        return jnp.logical_not(healthy)


class Walker2d(_PlanarWalker):
    """Walker2d (17-d obs, 6-d action). Gym's rule: healthy iff 0.8 < height < 2 and -1 < pitch < 1."""

    name = "walker2d"
    xml = "walker2d.xml"

    def _terminated(self, data):
        height, angle = self._height(data), data.qpos[2]
        healthy = (height > 0.8) & (height < 2.0) & (angle > -1.0) & (angle < 1.0)
        return jnp.logical_not(healthy)

    def _terminated_obs(self, next_obs):
        height, angle = next_obs[..., 0], next_obs[..., 1]
        healthy = (height > 0.8) & (height < 2.0) & (angle > -1.0) & (angle < 1.0)
        return jnp.logical_not(healthy)


class HalfCheetah(_Task):
    """HalfCheetah (17-d obs, 6-d action): obs = [qpos[1:], qvel]; reward = forward velocity -
    0.1 |ctrl|^2; terminates only on a non-finite state."""

    name = "halfcheetah"

    xml = "half_cheetah.xml"
    frames = 5

    def _start_qpos_qvel(self, key):
        return self._noisy_start(key, 0.1, 0.1, qvel_normal=True)

    def _obs(self, data):
        return jnp.concatenate([data.qpos[1:], data.qvel])

    def _reward(self, data0, data1, ctrl):
        forward = (data1.qpos[0] - data0.qpos[0]) / self.dt
        return forward - 0.1 * jnp.sum(jnp.square(ctrl))

    def _terminated(self, data):
        return jnp.zeros((), bool)

    def _terminated_obs(self, next_obs):
        return jnp.zeros(next_obs.shape[:-1], bool)

    known_reward_source = "the PETS code's halfcheetah cost (kchua/handful-of-trials), negated"

    def known_reward(self, obs, action, next_obs):
        """The PETS code's halfcheetah cost, negated: the forward velocity after the step (qvel[0], obs
        index 8) - 0.1 |action|^2 (the ctrl range is [-1, 1], so actions are ctrl units)."""
        return next_obs[..., 8] - 0.1 * jnp.sum(jnp.square(action), axis=-1)


class Ant(_Task):
    """Ant with MBPO's truncated 27-d obs = [qpos[2:], qvel] (no contact forces), 8-d action.
    reward = forward velocity + 1 - 0.5 |ctrl|^2 - 0.5e-3 |clip(cfrc_ext, -1, 1)|^2 (``contact_cost``).
    Gym's rule: healthy iff the state is finite and 0.2 <= torso z <= 1.0 (``qpos[2]``, also ``obs[0]``)."""

    name = "ant"

    xml = "ant.xml"
    frames = 5

    def _start_qpos_qvel(self, key):
        return self._noisy_start(key, 0.1, 0.1, qvel_normal=True)

    def _obs(self, data):
        return jnp.concatenate([data.qpos[2:], data.qvel])

    def contact_cost(self, data):
        return 0.5e-3 * jnp.sum(jnp.square(jnp.clip(_cfrc_ext(self.sys, data), -1.0, 1.0)))

    def _reward(self, data0, data1, ctrl):
        forward = (data1.qpos[0] - data0.qpos[0]) / self.dt
        return forward + 1.0 - 0.5 * jnp.sum(jnp.square(ctrl)) - self.contact_cost(data1)

    def _terminated(self, data):
        z = data.qpos[2]
        return jnp.logical_not((z >= 0.2) & (z <= 1.0))

    def _terminated_obs(self, next_obs):
        z = next_obs[..., 0]
        return jnp.logical_not((z >= 0.2) & (z <= 1.0))


class Humanoid(_Task):
    """Humanoid with MBPO's truncated 45-d obs = [qpos[2:], qvel], 17-d action.
    reward = 1.25 * centre-of-mass x velocity + 5 - 0.1 |ctrl|^2 - min(0.5e-6 |cfrc_ext|^2, 10)
    (``impact_cost``). Gym's rule: terminated iff torso z (``qpos[2]`` = ``obs[0]``) < 1 or > 2."""

    name = "humanoid"

    xml = "humanoid.xml"
    frames = 5

    def _start_qpos_qvel(self, key):
        return self._noisy_start(key, 0.01, 0.01)

    def _obs(self, data):
        return jnp.concatenate([data.qpos[2:], data.qvel])

    def _com_x(self, data):
        data = mjx.com_pos(self.sys, mjx.kinematics(self.sys, data))
        return data.subtree_com[1, 0]  # body 1 is the root: its subtree is the whole robot

    def impact_cost(self, data):
        return jnp.minimum(0.5e-6 * jnp.sum(jnp.square(_cfrc_ext(self.sys, data))), 10.0)

    def _reward(self, data0, data1, ctrl):
        forward = (self._com_x(data1) - self._com_x(data0)) / self.dt
        return 1.25 * forward + 5.0 - 0.1 * jnp.sum(jnp.square(ctrl)) - self.impact_cost(data1)

    def _terminated(self, data):
        z = data.qpos[2]
        return (z < 1.0) | (z > 2.0)

    def _terminated_obs(self, next_obs):
        z = next_obs[..., 0]
        return (z < 1.0) | (z > 2.0)


class InvertedPendulum(_Task):
    """InvertedPendulum (4-d obs = [qpos, qvel], 1-d action scaled to the +-3 ctrlrange); reward 1
    per step. Gym's rule: healthy iff the obs is finite and |pole angle| <= 0.2."""

    name = "inverted_pendulum"

    xml = "inverted_pendulum.xml"
    frames = 2

    def _start_qpos_qvel(self, key):
        return self._noisy_start(key, 0.01, 0.01)

    def _obs(self, data):
        return jnp.concatenate([data.qpos, data.qvel])

    def _reward(self, data0, data1, ctrl):
        return jnp.ones((), jnp.float32)

    def _terminated(self, data):
        return jnp.abs(data.qpos[1]) > 0.2

    def _terminated_obs(self, next_obs):
        return jnp.abs(next_obs[..., 1]) > 0.2

    known_reward_source = "the PETS code's cartpole cost (kchua/handful-of-trials), negated, for the upright pole"
    pole_length = 0.6  # the hinge to the pole's tip (the cpole geom's fromto)

    def known_reward(self, obs, action, next_obs):
        """The PETS code's cartpole cost, negated: exp(-|tip - (0, L)|^2 / L^2) - 0.01 |ctrl|^2 after the
        step, the pole's tip at (x + L sin(angle), L cos(angle)) (angle 0 upright, positive tilting
        towards +x), L = ``pole_length``, ctrl = 3 action (the +-3 ctrlrange). It is 1 only with the
        pole upright over the rail's centre, so it prefers the cart at x = 0, which surviving alone
        does not."""
        x, angle, L = next_obs[..., 0], next_obs[..., 1], self.pole_length
        tip_x, tip_z = x + L * jnp.sin(angle), L * jnp.cos(angle)
        ctrl = self.action_to_ctrl(action)
        return jnp.exp(-(tip_x ** 2 + (tip_z - L) ** 2) / L ** 2) - 0.01 * jnp.sum(jnp.square(ctrl), axis=-1)


class FixedSwimmer(_Task):
    """The fixed swimmer of the MBBL benchmark (see ``assets/fixed_swimmer.xml``): three unit capsules
    in a viscous medium, root hinge at the middle of the chain, two actuated hinges.
    obs = [qpos[2:] (3 hinge angles), qvel (5)]; reward = x-velocity of the front tip site over the
    step - 1e-4 |ctrl|^2; terminates only on a non-finite state."""

    name = "swimmer"
    ctrl_cost_weight = 1e-4

    xml = "fixed_swimmer.xml"
    our_asset = True
    frames = 4

    def _setup(self, model):
        self._tip = int(model.site("tip").id)

    def _start_qpos_qvel(self, key):
        return self._noisy_start(key, 0.1, 0.1)

    def _obs(self, data):
        return jnp.concatenate([data.qpos[2:], data.qvel])

    def tip_x(self, data):
        return mjx.kinematics(self.sys, data).site_xpos[self._tip, 0]

    def _reward(self, data0, data1, ctrl):
        forward = (self.tip_x(data1) - self.tip_x(data0)) / self.dt
        return forward - self.ctrl_cost_weight * jnp.sum(jnp.square(ctrl))

    def _terminated(self, data):
        return jnp.zeros((), bool)

    def _terminated_obs(self, next_obs):
        return jnp.zeros(next_obs.shape[:-1], bool)


__all__ = [
    "Hopper", "Walker2d", "HalfCheetah", "Ant", "Humanoid", "InvertedPendulum", "FixedSwimmer",
    "SolverOptions", "MODELS", "model_file",
]
