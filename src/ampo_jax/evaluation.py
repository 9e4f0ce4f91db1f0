"""Evaluation: deterministic (mean-action) episodes of the current policy in the real env."""

from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp

from ampo_jax.envs import MjxEnv


def make_evaluate(env: MjxEnv, act_deterministic: Callable, episodes: int, max_steps: int,
                  memory: Optional[Callable] = None) -> Callable:
    """``evaluate(agent_state, key) -> returns [episodes]``: ``episodes`` deterministic episodes in
    parallel (vmapped envs, each reset from its own key), each summing rewards until it terminates, is
    truncated or reaches ``max_steps``; the loop ends when every episode has ended.
    ``act_deterministic(agent_state, obs [N, obs_dim]) -> actions [N, act_dim]``; with ``memory``
    (``N -> the episodes' initial policy memory``, e.g. a planner's warm starts) it is
    ``(state, obs, memory, key) -> (actions, memory)``, with a fresh key every step (a planner's
    sampling: not exploration noise, the action it executes is its deterministic choice). The resets
    use the same keys either way."""
    if memory is None:
        act = lambda state, obs, mem, key: (act_deterministic(state, obs), mem)  # noqa: E731
        memory = lambda n: None  # noqa: E731
    else:
        act = act_deterministic

    def evaluate(state, key):
        states = jax.vmap(env.reset)(jax.random.split(key, episodes))
        alive = jnp.ones((episodes,), bool)
        returns = jnp.zeros((episodes,))

        def cond(carry):
            t, _, _, alive, _, _ = carry
            return jnp.logical_and(t < max_steps, jnp.any(alive))

        def body(carry):
            t, states, returns, alive, mem, key = carry
            key, k_act = jax.random.split(key)
            actions, mem = act(state, states.obs, mem, k_act)
            states = jax.vmap(env.step)(states, actions)
            returns = returns + jnp.where(alive, states.reward, 0.0)
            alive = alive & ~(states.terminated | states.truncated)
            return t + 1, states, returns, alive, mem, key

        carry = (jnp.zeros((), jnp.int32), states, returns, alive, memory(episodes), jax.random.fold_in(key, 1))
        return jax.lax.while_loop(cond, body, carry)[2]

    return evaluate
