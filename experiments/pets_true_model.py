"""PETS' planner with the true dynamics as its model: separates the planner's limits from the model's.

The env's own MJX physics stands in for the learned ensemble (every "member" is the simulator, reward
1 per step as the learned reward is on inverted_pendulum), so what fails here fails with any model.
One episode from a fixed start, the planner executed step by step; prints the state every
``--every`` steps and how many steps the pole stayed up (docs/results.md, "inverted_pendulum: PETS
at the cpu preset")::

    python experiments/pets_true_model.py --horizon 15 --steps 300
"""

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from ampo_jax import config, envs, planner


def true_step(env):
    """A ``planner.MemberStep`` that simulates each row from its observation (qpos, qvel) exactly."""
    base = mjx.make_data(env.sys)

    def one(obs, act):
        data = env._physics_step(base.replace(qpos=obs[:2], qvel=obs[2:]), env.action_to_ctrl(act))
        return jnp.concatenate([data.qpos, data.qvel]), jnp.ones((), jnp.float32)

    def step(obs, act, key):
        M, R = obs.shape[:2]
        nxt, r = jax.vmap(one)(obs.reshape(M * R, -1), act.reshape(M * R, -1))
        return nxt.reshape(M, R, -1), r.reshape(M, R)

    return step


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu", help="the pets preset whose planner is used (default cpu)")
    p.add_argument("--horizon", type=int, default=None, help="override planner.horizon")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--every", type=int, default=50)
    args = p.parse_args()
    env = envs.make("inverted_pendulum")
    cfg = config.resolve("inverted_pendulum", "pets", args.preset)
    pc = cfg.planner if args.horizon is None else dataclasses.replace(cfg.planner, horizon=args.horizon)
    plan = jax.jit(lambda o, w, k: planner.plan(true_step(env), env.termination_fn, o, w, k, pc,
                                                cfg.model.num_elites))
    step = jax.jit(env.step)
    state, warm, key = env.reset(jax.random.PRNGKey(3)), planner.initial_plan(pc, 1), jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    for t in range(args.steps):
        key, k = jax.random.split(key)
        action, warm, m = plan(state.obs, warm, k)
        obs = np.asarray(state.obs)
        state = step(state, action)
        if t % args.every == 0 or bool(state.terminated):
            print(f"step {t}: obs before [x, angle, x', angle'] {obs.round(3)}, action {float(action[0]):+.3f}, "
                  f"planned return {float(m['plan_return']):.1f} of {pc.horizon} ({time.perf_counter() - t0:.0f} s)")
        if bool(state.terminated):
            print(f"the pole fell: terminated at step {t + 1}")
            return
    print(f"the pole stayed up for all {args.steps} steps")


if __name__ == "__main__":
    main()
