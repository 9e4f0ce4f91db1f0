"""The kinds of learner, one module each; a row of ``algorithms.ALGORITHMS`` names its learner.

- ``dyna``: a SAC agent on real data and, model-based, on branched model rollouts, with an optional
  adaptation phase (sac, mbpo, ampo and its variants);
- ``planning``: CEM planning through the ensemble at every real step (pets);
- ``stages``: SLBO's stages of TRPO on virtual rollouts from start states (slbo).

Each module has a ``LEARNER`` (``base.Learner``): its epoch pieces (``make``), its metrics.csv
columns, its memory and time estimates, its cost line and its progress lines. ``loop`` composes the
epoch from the pieces, ``cost``, ``run`` and ``rundir``'s callers ask the rest; nothing outside the
learner's module and the table asks which learner an algorithm has. A new kind of learner is a
module here and its name in ``KINDS``.
"""

from __future__ import annotations

from ampo_jax import algorithms
from ampo_jax.learners import dyna, planning, stages
from ampo_jax.learners.base import Learner

KINDS = {"dyna": dyna.LEARNER, "planning": planning.LEARNER, "stages": stages.LEARNER}


def get(algo: str) -> Learner:
    """The learner of algorithm ``algo`` (its row's ``learner``)."""
    return KINDS[algorithms.get(algo).learner]
