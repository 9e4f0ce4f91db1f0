"""Env names as test parameters, with humanoid's cases that step its MJX model marked ``slow``.

Humanoid's step programs (Gym's model: RK4 with a Newton solver over 17 actuated joints) are the
slowest to compile: from an empty cache on 2 cores (Zen 5 EPYC, 2026-12-24, RK4's evaluations
rolled) its random rollouts took 44 s (ant's 29-36 s) and its five stepping cases 71 s together,
and every test that steps humanoid compiles or reads one of them. ``make test-slow`` runs those cases;
humanoid's checks that step nothing (its termination thresholds, its model file against Gymnasium's)
stay in ``make test``."""

import pytest

SLOW_ENVS = ("humanoid",)


def stepping(names) -> list:
    """``names`` as parameters, the ``SLOW_ENVS`` among them marked slow."""
    return [pytest.param(n, marks=pytest.mark.slow) if n in SLOW_ENVS else n for n in names]
