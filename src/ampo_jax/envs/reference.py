"""Our MJX envs and the real thing side by side: Gymnasium's MuJoCo tasks (MuJoCo C) from the same
start states under the same random actions (needs ``gymnasium``, a test dependency:
``pip install -e '.[test]'``).

>>> traj = compare("hopper", 100)              # the default ("gym") model
>>> traj.obs_error()[9].max()                  # max |ours - MuJoCo C| over obs, 10th step
>>> compare("hopper", 100, envs.make("hopper", model="fast")).first_divergence()

Gymnasium's v4 tasks are Gym v2's on the `mujoco` bindings: the same model files, frame skips,
observations (ant: 27-d without contact forces; humanoid: its first 45 entries are MBPO's truncated
observation), rewards and termination, except where ``REFERENCE_REWARD_IS_OURS`` and
``REFERENCE_TERMINATION_IS_OURS`` say otherwise. There the reference value is our formula applied to
Gymnasium's MuJoCo C state, because Gymnasium's differs from Gym v2's:

- ant's reward: Gymnasium v4 drops the contact cost (``use_contact_forces=False``); Gym v2 on
  mujoco-py 1.50 subtracted it, as our env does;
- humanoid's reward: Gymnasium v4's has no impact cost on ``cfrc_ext`` (Gym v2's on mujoco-py 1.50
  had one, as ours does) and reads the centre of mass one physics sub-step stale;
- humanoid's termination: Gymnasium v4 is healthy for 1 < z < 2, Gym v2 terminated for z < 1 or
  z > 2 (they differ at the two boundary values only).

The fixed swimmer has no Gymnasium task (it is MBBL's): its reference is MuJoCo C on our own model
file, with our reward.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ampo_jax.envs import tasks
from ampo_jax.envs.base import MjxEnv

GYMNASIUM_IDS = {
    "inverted_pendulum": "InvertedPendulum-v4",
    "hopper": "Hopper-v4",
    "walker2d": "Walker2d-v4",
    "halfcheetah": "HalfCheetah-v4",
    "ant": "Ant-v4",
    "humanoid": "Humanoid-v4",
}
REFERENCE_REWARD_IS_OURS = ("ant", "humanoid", "swimmer")
REFERENCE_TERMINATION_IS_OURS = ("humanoid", "swimmer")
START_KEYS = 5  # start states jax.random.key(0..4) of env.reset, set in both simulators


class Reference:
    """MuJoCo C stepping one env: ``set_state(qpos, qvel)``, then ``step(ctrl) -> (obs, reward,
    terminated)``."""

    def __init__(self, name: str, env: MjxEnv):
        self.name, self.env = name, env
        if name in GYMNASIUM_IDS:
            import gymnasium

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # v4 is "out of date" (v5 changed the tasks)
                self.gym = gymnasium.make(GYMNASIUM_IDS[name]).unwrapped
            self.model, self.data, self.frame_skip = self.gym.model, self.gym.data, self.gym.frame_skip
        else:
            self.gym = None
            self.model = mujoco.MjModel.from_xml_path(tasks.model_file(type(env), "gym"))
            self.data, self.frame_skip = mujoco.MjData(self.model), env.n_frames

    def set_state(self, qpos, qvel):
        self.data.qpos[:], self.data.qvel[:] = qpos, qvel
        self.data.ctrl[:] = 0
        mujoco.mj_forward(self.model, self.data)

    def step(self, ctrl):
        before = self.data.qpos.copy(), self._com_x(), self._tip_x()
        if self.gym is not None:
            obs, reward, terminated, _, _ = self.gym.step(ctrl)
            obs = obs[: self.env.spec.obs_dim]
        else:
            self.data.ctrl[:] = ctrl
            mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)
            obs, reward, terminated = np.concatenate([self.data.qpos[2:], self.data.qvel]), None, False
        if self.name in REFERENCE_REWARD_IS_OURS:
            reward = self._our_reward(before, ctrl)
        if self.name in REFERENCE_TERMINATION_IS_OURS:
            terminated = self._our_termination()
        return np.asarray(obs, np.float64), float(reward), bool(terminated)

    # our formulas on MuJoCo C's state (tasks.py has the MJX versions)
    def _kinematics(self) -> mujoco.MjData:
        """A copy of the current positions with MuJoCo C's kinematics (and centres of mass) on them."""
        data = mujoco.MjData(self.model)
        data.qpos[:] = self.data.qpos
        mujoco.mj_kinematics(self.model, data)
        mujoco.mj_comPos(self.model, data)
        return data

    def _com_x(self):
        return self._kinematics().subtree_com[1, 0] if self.name == "humanoid" else None

    def _tip_x(self):
        return self._kinematics().site_xpos[self.model.site("tip").id, 0] if self.name == "swimmer" else None

    def _cfrc_ext(self):
        data = mujoco.MjData(self.model)
        mujoco.mj_copyData(data, self.model, self.data)
        mujoco.mj_rnePostConstraint(self.model, data)
        return data.cfrc_ext

    def _our_reward(self, before, ctrl):
        qpos0, com0, tip0 = before
        dt, ctrl_sq = self.env.dt, float(np.sum(np.square(ctrl)))
        if self.name == "ant":
            forward = (self.data.qpos[0] - qpos0[0]) / dt
            return forward + 1.0 - 0.5 * ctrl_sq - 0.5e-3 * np.sum(np.square(np.clip(self._cfrc_ext(), -1, 1)))
        if self.name == "humanoid":
            forward = (self._com_x() - com0) / dt
            return 1.25 * forward + 5.0 - 0.1 * ctrl_sq - min(0.5e-6 * np.sum(np.square(self._cfrc_ext())), 10.0)
        return (self._tip_x() - tip0) / dt - 1e-4 * ctrl_sq  # swimmer

    def _our_termination(self):
        if self.name == "humanoid":
            z = self.data.qpos[2]
            return z < 1.0 or z > 2.0
        return not (np.isfinite(self.data.qpos).all() and np.isfinite(self.data.qvel).all())  # swimmer


@dataclasses.dataclass
class Trajectories:
    """Both simulators' records of ``START_KEYS`` episodes, each until its first termination (in
    either) or ``n_steps``: ours [n_steps, START_KEYS, ...], theirs the same, NaN after the end."""

    obs: np.ndarray
    ref_obs: np.ndarray
    reward: np.ndarray
    ref_reward: np.ndarray
    terminated: np.ndarray  # bool
    ref_terminated: np.ndarray  # bool
    recorded: np.ndarray  # bool: the steps both simulators took in each episode

    def first_termination(self, ours: bool = True) -> list:
        flags = self.terminated if ours else self.ref_terminated
        return [int(np.argmax(flags[:, i])) if flags[:, i].any() else None for i in range(flags.shape[1])]

    def obs_error(self) -> np.ndarray:
        """max |ours - theirs| over the observation, [n_steps, START_KEYS]: NaN after the end, inf
        where a recorded step's observations are not finite in one simulator or both."""
        with np.errstate(invalid="ignore"):
            err = np.max(np.abs(self.obs - self.ref_obs), axis=-1)
        return np.where(self.recorded, np.where(np.isnan(err), np.inf, err), np.nan)

    def first_divergence(self, tol: float = 1e-2) -> list:
        """The first step (0-based) where the observations differ by more than ``tol`` (or one is not
        finite), per start; None where they never do."""
        err = np.nan_to_num(self.obs_error(), nan=-1.0)
        return [int(np.argmax(err[:, i] > tol)) if (err[:, i] > tol).any() else None for i in range(err.shape[1])]


@functools.lru_cache(maxsize=None)
def batched_reset(env: MjxEnv):
    """``env.reset`` vmapped over a batch of keys, jitted: keys [B] -> EnvState [B]."""
    return jax.jit(jax.vmap(env.reset))


@functools.lru_cache(maxsize=None)
def rollout(env: MjxEnv):
    """``env.step`` vmapped over B slots and scanned over T steps, jitted: (states [B], actions
    [T, B, act_dim]) -> every step's state but its physics and key (leaves [T, B, ...]).

    One program per env and shape: ``compare`` and the env tests' random rollouts call it with the
    same B = ``START_KEYS`` and T, so a test run compiles each env's step program once."""

    def run(states, actions):
        def body(states, action):
            states = jax.vmap(env.step)(states, action)
            return states, states.replace(data=None, key=None)

        return jax.lax.scan(body, states, actions)[1]

    return jax.jit(run)


def compare(name: str, n_steps: int, env: MjxEnv | None = None, action_seed: int = 0) -> Trajectories:
    """Step our env (``envs.make(name)`` unless given; the START_KEYS start states as one vmapped
    batch, all ``n_steps`` in one ``rollout``) and MuJoCo C (one reference per start state) with the
    same uniform random actions; each episode is followed until its first termination in either
    simulator. A start state is carried over as its offset from the model's ``qpos0``, so that the
    "fast" model's files (whose rootz joints have no ``ref``) start where Gym's do."""
    if env is None:
        from ampo_jax import envs

        env = envs.make(name, episode_length=max(n_steps, 1000))
    if n_steps > env.episode_length:
        raise ValueError(f"n_steps={n_steps} exceeds the env's episode_length={env.episode_length}: our env "
                         "would truncate and reset where MuJoCo C goes on; build it with a longer one")
    spec = env.spec
    states = batched_reset(env)(jax.random.split(jax.random.key(0), START_KEYS))
    refs = [Reference(name, env) for _ in range(START_KEYS)]
    qpos = np.asarray(states.data.qpos, np.float64) - env.mj_model.qpos0 + refs[0].model.qpos0
    qvel = np.asarray(states.data.qvel, np.float64)
    for i, ref in enumerate(refs):
        ref.set_state(qpos[i], qvel[i])
    actions = np.random.default_rng(action_seed).uniform(-1, 1, (n_steps, START_KEYS, spec.act_dim)).astype(np.float32)
    ours = jax.tree.map(np.asarray, rollout(env)(states, jnp.asarray(actions)))
    ctrl = np.asarray(env.action_to_ctrl(jnp.asarray(actions)), np.float64)
    shape = (n_steps, START_KEYS)
    out = Trajectories(np.full(shape + (spec.obs_dim,), np.nan), np.full(shape + (spec.obs_dim,), np.nan),
                       np.full(shape, np.nan), np.full(shape, np.nan), np.zeros(shape, bool), np.zeros(shape, bool),
                       np.zeros(shape, bool))
    alive = np.ones(START_KEYS, bool)
    for t in range(n_steps):
        out.recorded[t] = alive
        for i in np.nonzero(alive)[0]:
            out.obs[t, i], out.reward[t, i] = ours.next_obs[t, i], ours.reward[t, i]
            out.terminated[t, i] = ours.terminated[t, i]
            out.ref_obs[t, i], out.ref_reward[t, i], out.ref_terminated[t, i] = refs[i].step(ctrl[t, i])
        alive &= ~(out.terminated[t] | out.ref_terminated[t])
        if not alive.any():
            break
    return out
