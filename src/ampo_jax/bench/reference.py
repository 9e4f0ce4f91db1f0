"""The reference numbers, targets and calibration in ``reference.toml`` (no jax: a light import).

Sections: ``pytorch_mbpo_hopper`` (MBPO's PyTorch reference on hopper, quoted by ``ampo bench``),
``targets`` (what ``ampo bench`` checks its measurements against) and ``sweep_estimate`` (the rates
``sweep.estimate_seconds`` uses). Each has ``date``, ``machine`` and ``source`` strings.
"""

from __future__ import annotations

import tomllib
from importlib import resources

FILE = "reference.toml"


def load() -> dict:
    """The parsed ``reference.toml`` (a fresh dict each call: callers may change it freely)."""
    with resources.files(__package__).joinpath(FILE).open("rb") as f:
        return tomllib.load(f)


def section(name: str) -> dict:
    """One table of ``load()``; a ``KeyError`` naming the tables otherwise."""
    data = load()
    if name not in data:
        raise KeyError(f"no section {name!r} in {FILE}; sections: {', '.join(data)}")
    return data[name]
