"""Vmapped studies: several values of scalar settings trained in one program, beside the seeds.

A study names config keys and their values (``--vmap sac.lr=1e-4,3e-4`` or a sweep file's ``[vmap]``
table). With two or more keys the values are combined one of two ways, always said explicitly:

- ``zip``: the i-th value of every key together (every key lists the same number of values);
- ``cross``: every combination, the first key's values outermost.

Each combination is a *point*. A point's config is resolved exactly as a separate run's would be
(the point's values as ``--set`` overrides), so its run folder is that run's. The program trains
``points x seeds`` members on one vmapped axis, point-major (member ``p * seeds + s`` is seed
``seed + s`` of point ``p``); the study's fields enter the compiled program as per-member traced
values (``traced``) instead of constants. Only fields that change no shape, loop length or static
branch can do that: ``VMAPPABLE`` names them and where each is used; any other key is refused with
its reason (``check_keys``) before anything is written.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from ampo_jax import algorithms
from ampo_jax import config as config_lib

MODES = ("zip", "cross")

# field -> where its traced value is used (docs/usage.md, "Vmapped studies")
VMAPPABLE = {
    "sac.actor_lr": "the actor's Adam step size",
    "sac.critic_lr": "the critics' Adam step size",
    "sac.alpha_lr": "the temperature's Adam step size",
    "sac.tau": "the target critics' Polyak weight",
    "sac.gamma": "the discount in the critics' target",
    "sac.target_entropy": "the temperature's target",
    "model.learning_rate": "the dynamics ensemble's Adam step size",
    "adapt.learning_rate": "the WGAN critic's and the extractors' Adam step size",
    "adapt.mmd_learning_rate": "the MMD extractors' Adam step size",
    "adapt.gp_weight": "the gradient penalty's weight",
    "adapt.critic_weight_decay": "the critic's L2 weight",
    "adapt.mmd_sigma_scale": "the factor on every MMD RBF bandwidth",
    "adapt.stop_epoch": "the last adapting epoch (a per-member predicate: the adaptation's loop runs while "
                        "any member adapts, masked for the others)",
    "adapt.steps": "G2, the adaptation's loop count (one count, or schedules of one length)",
}
# Why some often-studied fields are not vmappable (any other: STATIC_DEFAULT).
STATIC_WHY = {
    "mbpo.real_ratio": "it splits each SAC batch into int(batch x ratio) real and the rest model rows, a shape",
    "loop.updates_per_step": "G3 is the length of the update scan after each real step",
    "mbpo.rollout_schedule": "its largest k sizes the model buffer",
    "mbpo.model_train_freq": "E sets the epoch's chunks (a loop length)",
    "mbpo.rollout_batch_size": "F is the rollouts' batch shape",
    "loop.epoch_length": "it is the epoch's loop length",
    "seeds": "the seeds are the other vmapped axis (--seeds)",
    "seed": "the seeds are the other vmapped axis (--seed)",
    "epochs": "every member trains the same epochs",
    "adapt.mmd_sigmas": "their number is a shape; vmap adapt.mmd_sigma_scale to scale them",
}
STATIC_DEFAULT = "it is static in the compiled program (a shape, a loop length or a branch)"


class StudyError(config_lib.ConfigError):
    """A bad vmapped study; one line for the user."""


@dataclasses.dataclass(frozen=True)
class Study:
    """Keys (as given: ``sac.lr`` stays ``sac.lr``), their values' texts (what ``--set`` parses), and
    how several keys combine."""

    keys: tuple[str, ...]
    values: tuple[tuple[str, ...], ...]  # per key
    mode: str = "zip"

    @property
    def points(self) -> list[tuple[str, ...]]:
        """One tuple of value texts (in key order) per point."""
        if self.mode == "cross":
            return list(itertools.product(*self.values))
        return list(zip(*self.values))

    def overrides(self, point: Sequence[str]) -> dict[str, str]:
        return dict(zip(self.keys, point))

    def labels(self) -> list[str]:
        """Each point's name: ``key=value`` joined by commas (its folder and its curve's label)."""
        return [",".join(f"{k}={v}" for k, v in zip(self.keys, point)) for point in self.points]

    @property
    def fields(self) -> list[str]:
        """The config fields the keys set (an alias such as ``sac.lr`` sets several)."""
        return [f for key in self.keys for f in config_lib.ALIASES.get(key, (key,))]

    def to_dict(self) -> dict:
        return {"keys": list(self.keys), "values": [list(v) for v in self.values], "mode": self.mode}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Study":
        return cls(tuple(d["keys"]), tuple(tuple(v) for v in d["values"]), d["mode"])


def _value_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):  # a schedule (adapt.steps = [0, 30, 100, 1000])
        return ",".join(str(v) for v in value)
    return str(value)


def make(values: Mapping[str, Sequence[Any]], mode: Optional[str], where: str) -> Study:
    """A study from key -> values (texts or TOML values); ``mode`` is required with two or more keys."""
    if not values:
        raise StudyError(f"{where}: no keys to vmap")
    if mode is not None and mode not in MODES:
        raise StudyError(f"{where}: unknown mode {mode!r}; valid: {', '.join(MODES)}")
    if len(values) > 1 and mode is None:
        raise StudyError(f"{where}: {len(values)} keys ({', '.join(values)}) need a mode: zip (the i-th values "
                         "together) or cross (every combination)")
    keys, texts = [], []
    for key, vals in values.items():
        if not isinstance(vals, (list, tuple)) or len(vals) < 1:
            raise StudyError(f"{where}: {key} needs a non-empty list of values, got {vals!r}")
        keys.append(key)
        texts.append(tuple(_value_text(v) for v in vals))
        if len(set(texts[-1])) != len(texts[-1]):
            raise StudyError(f"{where}: {key} lists a value twice ({', '.join(texts[-1])})")
    if (mode or "zip") == "zip" and len({len(t) for t in texts}) > 1:
        counts = ", ".join(f"{k} {len(t)}" for k, t in zip(keys, texts))
        raise StudyError(f"{where}: zip needs as many values for every key, got {counts}")
    return Study(tuple(keys), tuple(texts), mode or "zip")


def parse_cli(items: Sequence[str], mode: Optional[str]) -> Optional[Study]:
    """``--vmap KEY=V1,V2,...`` (repeatable) and ``--vmap-mode``; None without ``--vmap``. A schedule
    value (adapt.steps) is written with colons: ``adapt.steps=0:30:100:1000,0:30:50:500``."""
    if not items:
        if mode is not None:
            raise StudyError("--vmap-mode needs --vmap KEY=V1,V2,...")
        return None
    values = {}
    for item in items:
        key, eq, text = item.partition("=")
        key = key.strip()
        parts = [p.strip().replace(":", ",") for p in text.split(",")]
        if not eq or not key or not all(parts):
            raise StudyError(f"--vmap expects KEY=V1,V2,..., got {item!r}")
        if key in values:
            raise StudyError(f"--vmap {key} is given twice")
        values[key] = parts
    return make(values, mode, "--vmap")


def check_keys(study: Study) -> None:
    """Refuse a key that cannot be a traced value, with its reason."""
    valid = set(config_lib.field_names(config_lib.Config()))
    for key in study.keys:
        targets = config_lib.ALIASES.get(key, (key,))
        for target in targets:
            if target not in valid:
                raise StudyError(f"--vmap {key}: no such config field")
            if target not in VMAPPABLE:
                why = STATIC_WHY.get(target, STATIC_DEFAULT)
                raise StudyError(f"--vmap {key}: cannot be vmapped: {why}; vmappable: "
                                 f"{', '.join(list(VMAPPABLE) + ['sac.lr'])}")


def check_overrides(study: Study, overrides: Mapping[str, str], where: str = "--set") -> None:
    """Refuse an override of a field the study vmaps (which would silently lose to it)."""
    for key in overrides:
        both = set(config_lib.ALIASES.get(key, (key,))) & set(study.fields)
        if both:
            raise StudyError(f"{where} {key} and --vmap both set {', '.join(sorted(both))}: give its values to --vmap only")


def resolve(study: Study, resolve_point: Callable[[dict], config_lib.Config]) -> list[config_lib.Config]:
    """Every point's config, ``resolve_point(overrides)`` with the point's values added to the
    overrides; they may differ only in the study's fields (and share one shape: adapt.steps
    schedules of one length)."""
    check_keys(study)
    configs = []
    for label, point in zip(study.labels(), study.points):
        try:
            configs.append(resolve_point(study.overrides(point)))
        except config_lib.ConfigError as err:
            raise StudyError(f"--vmap point {label}: {err}") from None
    fields = study.fields
    for key in study.keys:
        unused = [f for f in config_lib.ALIASES.get(key, (key,)) if not used(configs[0], f)]
        if unused:
            raise StudyError(f"--vmap {key}: {configs[0].algo} does not use {', '.join(unused)}, so its values "
                             "would train the same program")
    for cfg, label in zip(configs[1:], study.labels()[1:]):
        for name in config_lib.field_names(cfg):
            if name not in fields and config_lib.get_field(cfg, name) != config_lib.get_field(configs[0], name):
                raise StudyError(f"--vmap point {label}: {name} differs from the first point's, but is not vmapped")
        if len(cfg.adapt.steps) != len(configs[0].adapt.steps):
            raise StudyError("--vmap adapt.steps: every point needs one count, or schedules a,b,x,y alike "
                             f"(got {','.join(map(str, configs[0].adapt.steps))} and {','.join(map(str, cfg.adapt.steps))})")
    return configs


def used(cfg: config_lib.Config, field: str) -> bool:
    """Whether ``cfg``'s algorithm reads a vmappable field (``VMAPPABLE``)."""
    row = algorithms.get(cfg.algo)
    group, _, name = field.partition(".")
    if group == "sac":
        return row.sac
    if group == "model":
        return row.model_based
    variant = algorithms.adaptation_variant(cfg)
    if variant is None:
        return False
    if name == "stop_epoch":
        return variant.stops
    if name.startswith("mmd_"):
        return variant.loss == "mmd"
    return name == "steps" or variant.loss != "mmd"


def member_values(configs: Sequence[config_lib.Config], fields: Sequence[str], seeds: int) -> dict:
    """{field: [points x seeds] (or [points x seeds, n] for a schedule)}: each member's value, point-major;
    floats as float32, ints as int32."""
    out = {}
    for name in fields:
        per_point = [config_lib.get_field(cfg, name) for cfg in configs]
        kind = np.int32 if isinstance(per_point[0], (int, tuple)) else np.float32
        out[name] = np.repeat(np.asarray(per_point, kind), seeds, axis=0)
    return out


def traced(cfg: Any, values: Mapping[str, Any]) -> Any:
    """``cfg`` with the dotted fields of ``values`` set to them (traced arrays inside a vmapped
    program; a schedule's [n] array becomes a tuple of n scalars), copied level by level without the
    component configs' checks (they compare values in Python; the points were checked on the host)."""
    for dotted, value in values.items():
        if isinstance(config_lib.get_field(cfg, dotted), tuple):
            value = tuple(value[i] for i in range(len(config_lib.get_field(cfg, dotted))))
        cfg = _put(cfg, dotted.split("."), value)
    return cfg


def _put(obj: Any, parts: list[str], value: Any) -> Any:
    new = copy.copy(obj)
    object.__setattr__(new, parts[0], value if len(parts) == 1 else _put(getattr(obj, parts[0]), parts[1:], value))
    return new
