"""``ampo bench`` and the measurement code it shares with the speed scripts in experiments/.

What a run costs, phase by phase, and how far the compiled pipeline is from eager code, from
hand-written per-step jit code and from the hardware. Five parts, measured in one invocation (on a
shared machine only ratios measured side by side mean much; the load is recorded before and after):

1. **Phases** (``phases``) at the paper preset of ``--env`` (default hopper), one seed, AMPO's sizes.
   Each phase's *unit* (a real env step, a SAC update, a model-training minibatch step, a rollout
   step of all F samples, an adaptation iteration; ``units``) in three modes: ``eager`` (under
   ``jax.disable_jit()``), ``per_step`` (one jitted call per unit, carry donated) and ``compiled``
   (the phase as the epoch runs it, through the components' own public functions), with XLA's
   FLOPs per unit against a float32 matmul chain timed in the same run.
2. **Epochs** (``epochs``): one smoke-size AMPO epoch compiled, against the same units driven from
   Python one jitted call at a time.
3. **Seeds scaling**: that epoch vmapped over 1, 2, 4, 8 seeds (1, 2 with ``--quick``), with peak RSS
   and XLA's memory figures.
4. **Compile time** of that epoch program cold and from the persistent cache.
5. **PETS planner step** (``plans``): one real step's CEM plan on ``--env`` at the pets paper and
   cpu presets, the whole plan compiled as one program against one jitted CEM iteration per call
   from Python, with its FLOPs against the same matmul chains.

Parts 2 to 4 run in child processes (``python -m ampo_jax.bench WORKER_JSON``).
``suite.run_bench`` measures them all and writes ``bench.json`` and ``bench.md`` (``report``).
``harness`` is the one timing harness; ``reference`` loads ``reference.toml``, the reference numbers
and targets.

This module imports no jax: ``from ampo_jax.bench import reference`` stays light.
"""

from __future__ import annotations


class BenchError(ValueError):
    """Bad bench input (one line for the user)."""


__all__ = ["BenchError"]
