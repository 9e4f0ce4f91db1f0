"""PETS' planner with the true dynamics as its model: separates the planner's limits from the model's.

The env's own MJX physics stands in for the learned ensemble (every "member" is the simulator), so
what fails here fails with any model. The planner scores sequences as a run's would
(``planner.objective``): with ``--reward known`` (inverted_pendulum's default) by the task's known
reward and no termination, with ``--reward learned`` by the reward the model would learn (1 per step)
until the env's termination function ends a particle. One episode from a fixed start, the planner
executed step by step; prints the state every ``--every`` steps, how long the pole stayed up and
how far the cart went (docs/results.md, "inverted_pendulum: PETS at the cpu preset")::

    python experiments/pets_true_model.py                    # known reward, 1,000 steps
    python experiments/pets_true_model.py --reward learned --steps 300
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
    """A ``planner.MemberStep`` that simulates each row from its observation (qpos, qvel) exactly;
    its reward is 1 per step, the learned reward's target on inverted_pendulum."""
    base = mjx.make_data(env.sys)

    def one(obs, act):
        data = env._physics_step(base.replace(qpos=obs[:2], qvel=obs[2:]), env.action_to_ctrl(act))
        return jnp.concatenate([data.qpos, data.qvel]), jnp.ones((), jnp.float32)

    def step(obs, act, key):
        M, R = obs.shape[:2]
        nxt, r = jax.vmap(one)(obs.reshape(M * R, -1), act.reshape(M * R, -1))
        return nxt.reshape(M, R, -1), r.reshape(M, R)

    return step


def episode(pc: planner.PlannerConfig, members: int, steps: int, every: int = 0, log=print) -> dict:
    """Plan and execute up to ``steps`` real steps of inverted_pendulum from the start of reset key 3,
    the true physics as the model. -> {steps: how many ran, fell: whether the pole fell, max_abs_x:
    the cart's largest |x|, step_s: the mean wall time of a step after the first}."""
    env = envs.make("inverted_pendulum")
    plan = jax.jit(lambda o, w, k: planner.plan(*planner.objective(pc, env, true_step(env)), o, w, k, pc, members))
    step = jax.jit(env.step)
    state, warm, key = env.reset(jax.random.PRNGKey(3)), planner.initial_plan(pc, 1), jax.random.PRNGKey(0)
    max_abs_x, t0, t1 = 0.0, time.perf_counter(), None
    for t in range(steps):
        key, k = jax.random.split(key)
        action, warm, m = plan(state.obs, warm, k)
        obs = np.asarray(state.obs)
        state = step(state, action)
        max_abs_x = max(max_abs_x, abs(float(state.obs[0])))
        t1 = time.perf_counter() if t == 0 else t1
        if every and (t % every == 0 or bool(state.terminated)):
            log(f"step {t}: obs before [x, angle, x', angle'] {obs.round(3)}, action {float(action[0]):+.3f}, "
                f"planned return {float(m['plan_return']):.2f} over {pc.horizon} steps ({time.perf_counter() - t0:.0f} s)")
        if bool(state.terminated):
            return dict(steps=t + 1, fell=True, max_abs_x=max_abs_x, step_s=(time.perf_counter() - t1) / max(t, 1))
    return dict(steps=steps, fell=False, max_abs_x=max_abs_x, step_s=(time.perf_counter() - t1) / max(steps - 1, 1))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu", help="the pets preset whose planner is used (default cpu)")
    p.add_argument("--reward", choices=planner.REWARDS, default=None,
                   help="what the planner maximizes (default: the preset's, known on inverted_pendulum)")
    p.add_argument("--horizon", type=int, default=None, help="override planner.horizon")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--every", type=int, default=100)
    args = p.parse_args()
    cfg = config.resolve("inverted_pendulum", "pets", args.preset)
    pc = dataclasses.replace(cfg.planner, **{k: v for k, v in (("horizon", args.horizon), ("reward", args.reward))
                                             if v is not None})
    r = episode(pc, cfg.model.num_elites, args.steps, args.every)
    outcome = f"the pole fell at step {r['steps']}" if r["fell"] else f"the pole stayed up for all {r['steps']} steps"
    print(f"reward {pc.reward}: {outcome}; the cart's largest |x| {r['max_abs_x']:.3f}; "
          f"{r['step_s'] * 1e3:.0f} ms per planned step")


if __name__ == "__main__":
    main()
