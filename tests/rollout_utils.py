"""Helpers shared by the env tests: batched random-policy rollouts in one compiled program."""

import jax
import jax.numpy as jnp


def random_policy_rollout(env, key, bias, n_steps):
    """Roll out ``bias.shape[0]`` env slots for ``n_steps`` with actions clip(U(-1, 1) + bias).

    bias: [n_envs, act_dim]. Returns the stacked step states, leaves [n_steps, n_envs, ...].
    """
    n_envs = bias.shape[0]
    reset_key, act_key = jax.random.split(key)
    states = jax.vmap(env.reset)(jax.random.split(reset_key, n_envs))

    def body(states, k):
        action = jnp.clip(jax.random.uniform(k, bias.shape, minval=-1.0, maxval=1.0) + bias, -1, 1)
        states = jax.vmap(env.step)(states, action)
        return states, states

    _, traj = jax.lax.scan(body, states, jax.random.split(act_key, n_steps))
    return traj


def mixed_biases(n_envs, act_dim, magnitude=0.6):
    """Half the slots unbiased random, a quarter biased +magnitude, a quarter -magnitude."""
    sign = jnp.concatenate([
        jnp.zeros(n_envs // 2), jnp.ones(n_envs // 4), -jnp.ones(n_envs - n_envs // 2 - n_envs // 4)
    ])
    return magnitude * sign[:, None] * jnp.ones((n_envs, act_dim))
