"""Does an env's simulation blow up under random actions? Counts non-finite states over many slots.

    python experiments/env_nan.py --env humanoid --slots 128 --steps 1000            # the gym model
    python experiments/env_nan.py --env humanoid --model fast --slots 128 --steps 1000

Steps ``--slots`` env slots ``--steps`` times with uniform random actions (auto-reset on), in one
compiled program, and reports how many steps reached a non-finite next observation (each such step
terminates and restarts its slot), how many slots ever did, the first such step, and the terminal
and truncated step counts. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp

from ampo_jax import envs


def count_non_finite(env, slots: int, steps: int, seed: int = 0) -> dict:
    @jax.jit
    def run(key):
        reset_key, act_key = jax.random.split(key)
        states = jax.vmap(env.reset)(jax.random.split(reset_key, slots))

        def body(states, k):
            actions = jax.random.uniform(k, (slots, env.spec.act_dim), minval=-1.0, maxval=1.0)
            states = jax.vmap(env.step)(states, actions)
            bad = ~jnp.all(jnp.isfinite(states.next_obs), axis=-1)  # [slots]
            return states, (bad, states.terminated, states.truncated, jnp.all(jnp.isfinite(states.obs)))

        # per step [steps, slots]: non-finite next_obs, terminated, truncated; and whether obs was finite
        return jax.lax.scan(body, states, jax.random.split(act_key, steps))[1]

    start = time.perf_counter()
    bad, term, trunc, obs_ok = jax.device_get(run(jax.random.key(seed)))
    seconds = time.perf_counter() - start
    steps_bad = bad.any(axis=1).nonzero()[0]
    return {
        "env": env.spec.name, "model": env.spec.model, "slots": slots, "steps": steps,
        "non_finite_steps": int(bad.sum()), "slots_ever_non_finite": int(bad.any(axis=0).sum()),
        "first_non_finite_step": int(steps_bad[0]) if steps_bad.size else None,  # 0-based
        "terminal_steps": int(term.sum()), "truncated_steps": int(trunc.sum()),
        "acted_on_obs_all_finite": bool(obs_ok.all()), "seconds_with_compile": round(seconds, 1),
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="humanoid", choices=list(envs.ENV_NAMES))
    parser.add_argument("--model", default="gym", choices=list(envs.MODELS))
    parser.add_argument("--slots", type=int, default=128)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for flag in ("slots", "steps"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag} must be a positive integer, got {getattr(args, flag)}")
    print(json.dumps(count_non_finite(envs.make(args.env, model=args.model), args.slots, args.steps, args.seed)))


if __name__ == "__main__":
    main()
