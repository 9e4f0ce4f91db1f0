"""The reference numbers and targets of ``ampo bench``, in ``reference.toml`` (no jax: a light import).

Sections: ``pytorch_mbpo_hopper`` (MBPO's PyTorch reference on hopper, quoted by ``ampo bench``) and
``targets`` (what ``ampo bench`` checks its measurements against). Each has ``date``, ``machine`` and
``source`` strings. (The rates the cost estimates use are the estimator's: ``ampo_jax.cost``.)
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
