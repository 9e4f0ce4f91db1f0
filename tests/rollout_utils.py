"""Helpers shared by the env tests: batched random-policy rollouts."""

import jax
import jax.numpy as jnp
import numpy as np

from ampo_jax.envs import reference


def rollout_inputs(key, bias, n_steps):
    """What ``random_policy_rollout(env, key, bias, n_steps)`` draws: the reset key of each env slot
    [n_envs] and the actions clip(U(-1, 1) + bias) of each step [n_steps, n_envs, act_dim]."""
    reset_key, act_key = jax.random.split(key)
    uniform = jax.vmap(lambda k: jax.random.uniform(k, bias.shape, minval=-1.0, maxval=1.0))
    actions = jnp.clip(uniform(jax.random.split(act_key, n_steps)) + bias, -1, 1)
    return jax.random.split(reset_key, bias.shape[0]), actions


def random_policy_rollout(env, key, bias, n_steps):
    """Roll out ``bias.shape[0]`` env slots (a multiple of ``reference.START_KEYS``) for ``n_steps``
    with actions clip(U(-1, 1) + bias), START_KEYS slots at a time through ``reference.rollout``:
    the program the MuJoCo C comparison runs, compiled once per env for both.

    bias: [n_envs, act_dim]. Returns the step states but their physics and key, host arrays with
    leaves [n_steps, n_envs, ...].
    """
    reset_keys, actions = rollout_inputs(key, bias, n_steps)
    b = reference.START_KEYS
    if bias.shape[0] % b:
        raise ValueError(f"{bias.shape[0]} env slots: need a multiple of {b}")
    parts = [reference.rollout(env)(reference.batched_reset(env)(reset_keys[i:i + b]), actions[:, i:i + b])
             for i in range(0, bias.shape[0], b)]
    return jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs], axis=1), *parts)


def mixed_biases(n_envs, act_dim, magnitude=0.6):
    """Half the slots unbiased random, a quarter biased +magnitude, a quarter -magnitude."""
    sign = jnp.concatenate([
        jnp.zeros(n_envs // 2), jnp.ones(n_envs // 4), -jnp.ones(n_envs - n_envs // 2 - n_envs // 4)
    ])
    return magnitude * sign[:, None] * jnp.ones((n_envs, act_dim))
