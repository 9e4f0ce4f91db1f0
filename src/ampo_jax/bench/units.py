"""The bench's units, each one step of the compiled epoch's work made of the components' public
functions (``loop.make_train``'s ``Program``): shared by the phase timings and the per-step epoch.

Each unit is ``unit(carry, i, *consts) -> carry`` (``i``: the unit's index, folded into its key where
it draws, or the minibatch index of a model-training step):

- ``env_step(ts, i)``: the agent's stochastic action, then ``steps.env_step`` (MJX step, store);
- ``sac_update(ts, i)``: ``steps.sac_batch`` (real and model data), then ``agent.update``;
- ``model_step((params, opt_state), b, d, rows)``: ``model_training.minibatch_step`` on prepared data ``d``;
- ``rollout_step(carry, i, model, agent_state)``: ``ModelPhase.rollout_step`` on a ``RolloutCarry``;
- ``adapt_iteration(carry, i, ts, key)``: ``Adaptation.iteration`` on an ``IterationCarry``, with the
  model phase's input samplers.

A model training is driven as ``model_training.train`` runs it: ``training_data`` (``model_training.prepare`` on
``model_training.training_keys``), per pass ``model_training.pass_rows`` (each member's fresh shuffle of its
bootstrap rows) and ``num_minibatches`` minibatch steps, then ``dynamics.holdout_mse``;
``model_training.trained_state`` makes the model state (the refit normalizer, the elites).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax

from ampo_jax import dynamics, model_training
from ampo_jax.bench.report import PHASES
from ampo_jax.config import Config

UNITS = PHASES  # the phases of bench.json, one unit each


class Units(NamedTuple):
    env_step: Callable
    sac_update: Callable
    model_step: Callable
    rollout_step: Callable
    adapt_iteration: Callable


def make_units(cfg: Config, program, window) -> Units:
    """The units of ``program`` (``loop.make_train(cfg, env)``) with the model pool's ``window``
    (``algorithms.model_window``). ``rollout_step`` and ``adapt_iteration`` need a model phase and an
    adaptation phase; they are only called where ``program`` has them."""
    steps, agent, model, adapter = program.steps, program.agent, program.model, program.adaptation

    def env_step(ts, i):
        key, k_act = jax.random.split(ts.key)
        action = agent.act(ts.agent, ts.env_state.obs, k_act)
        return steps.env_step(ts.replace(key=key), action)[0]

    def sac_update(ts, i):
        k_sample, k_update = jax.random.split(jax.random.fold_in(ts.key, i))
        agent_state, _ = agent.update(ts.agent, steps.sac_batch(ts, window, k_sample), k_update)
        return ts.replace(agent=agent_state)

    def model_step(c, b, d, rows):  # c = (params, opt_state); b: the minibatch of the pass
        return model_training.minibatch_step(*c, d, rows, b, cfg.model)[:2]

    def rollout_step(c, i, model_state, agent_state):  # c: a RolloutCarry, the model buffer included
        return model.rollout_step(model_state, agent_state, c)

    def adapt_iteration(c, i, ts, key):  # c: an IterationCarry
        samplers = model.input_samplers(ts.model, ts.buffer, ts.model_buffer, window, cfg.adapt.batch_size)
        return adapter.iteration(ts.model.params, *samplers, key)(i, c)

    return Units(env_step, sac_update, model_step, rollout_step, adapt_iteration)


def training_data(data, size, key, config: dynamics.DynamicsConfig) -> model_training.TrainingData:
    """``model_training.prepare`` as ``model_training.train(state, data, size, key, config)`` calls it."""
    return model_training.prepare(data, size, model_training.training_keys(key)[0], config)
