"""Evaluation: deterministic (mean-action) episodes of the current policy in the real env."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from ampo_jax.envs import MjxEnv


def make_evaluate(env: MjxEnv, act_deterministic: Callable, episodes: int, max_steps: int) -> Callable:
    """``evaluate(agent_state, key) -> returns [episodes]``: ``episodes`` deterministic episodes in
    parallel (vmapped envs, each reset from its own key), each summing rewards until it terminates, is
    truncated or reaches ``max_steps``; the loop ends when every episode has ended.
    ``act_deterministic(agent_state, obs [N, obs_dim]) -> actions [N, act_dim]``."""

    def evaluate(agent_state, key):
        states = jax.vmap(env.reset)(jax.random.split(key, episodes))
        alive = jnp.ones((episodes,), bool)
        returns = jnp.zeros((episodes,))

        def cond(carry):
            t, _, _, alive = carry
            return jnp.logical_and(t < max_steps, jnp.any(alive))

        def body(carry):
            t, states, returns, alive = carry
            states = jax.vmap(env.step)(states, act_deterministic(agent_state, states.obs))
            returns = returns + jnp.where(alive, states.reward, 0.0)
            alive = alive & ~(states.terminated | states.truncated)
            return t + 1, states, returns, alive

        _, _, returns, _ = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), states, returns, alive))
        return returns

    return evaluate
