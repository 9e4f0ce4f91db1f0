"""Run configuration: one frozen dataclass per component, presets as data, dotted overrides.

``resolve(env, algo, preset, overrides)`` builds the full ``Config`` of a run from the preset tables
below (PAPER_SETTINGS.md) and ``--set key=value`` overrides such as ``sac.actor_lr=1e-4`` or
``loop.epoch_length=500``. Every failure is a ``ConfigError`` whose message is one line naming the
bad value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Any, Mapping, Sequence

from ampo_jax import sac
from ampo_jax.envs import ENV_NAMES

ALGOS = ("sac",)  # the algorithms this version implements
PLANNED_ALGOS = ("mbpo", "ampo", "ampo-mmd", "ampo-sw", "ampo-adda", "ampo-nostop")
PRESETS = ("paper", "smoke")


class ConfigError(ValueError):
    """A bad configuration value; the message is one line for the user."""


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """The compiled training loop (DESIGN.md section 4)."""

    epoch_length: int = 1000  # real env steps per epoch
    init_steps: int = 5000  # uniform random exploration steps before the first epoch
    updates_per_step: int = 1  # G3: SAC updates after each real env step
    eval_episodes: int = 10  # deterministic evaluation episodes per epoch
    eval_max_steps: int = 1000  # an evaluation episode is cut here
    replay_capacity: int = 1_000_000  # real-data buffer (clipped to the run's total env steps)


@dataclasses.dataclass(frozen=True)
class Config:
    env: str = "hopper"
    algo: str = "sac"
    preset: str = "paper"
    seed: int = 0  # seed i of a run is seed + i
    seeds: int = 1  # seeds trained side by side in one vmapped program
    epochs: int = 300
    loop: LoopConfig = LoopConfig()
    sac: sac.SACConfig = sac.SACConfig()


# PAPER_SETTINGS.md, AMPO table (humanoid from the MBPO table): per-env facts shared by all algorithms.
PAPER_ENV = {
    "inverted_pendulum": dict(epoch_length=250, init_steps=300, target_entropy=-0.05, epochs=80),
    "swimmer": dict(epoch_length=1000, init_steps=2000, target_entropy=-1.0, epochs=300),
    "hopper": dict(epoch_length=1000, init_steps=5000, target_entropy=-1.0, epochs=300),
    "walker2d": dict(epoch_length=1000, init_steps=5000, target_entropy=-3.0, epochs=300),
    "ant": dict(epoch_length=1000, init_steps=5000, target_entropy=-4.0, epochs=300),
    "halfcheetah": dict(epoch_length=1000, init_steps=5000, target_entropy=-3.0, epochs=300),
    "humanoid": dict(epoch_length=1000, init_steps=5000, target_entropy=-2.0, epochs=300),
}
# Model-free SAC: one update per real step (the SAC baseline of the MBPO and AMPO papers).
PAPER_ALGO = {"sac": dict(updates_per_step=1)}
# Tiny sizes that finish in seconds on 2 CPU cores (the CLI smoke tests and CI).
SMOKE = dict(
    epochs=2,
    loop=dict(epoch_length=50, init_steps=100, updates_per_step=1, eval_episodes=2, eval_max_steps=50,
              replay_capacity=10_000),
    sac=dict(hidden_sizes=(32, 32), batch_size=32),
)
# Shorthands accepted by --set: one name setting several fields.
ALIASES = {"sac.lr": ("sac.actor_lr", "sac.critic_lr", "sac.alpha_lr")}


def _one_of(what: str, value: Any, allowed: Sequence[str]) -> None:
    if value not in allowed:
        raise ConfigError(f"unknown {what} {value!r}; valid: {', '.join(allowed)}")


def field_names(obj: Any, prefix: str = "") -> list[str]:
    """All dotted leaf field names of a (nested) config dataclass."""
    names = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            names += field_names(value, prefix + f.name + ".")
        else:
            names.append(prefix + f.name)
    return names


def _parse(key: str, text: str, current: Any) -> Any:
    """Parse ``text`` into the type of the field's current value."""
    kind = type(current)
    try:
        if kind is bool:
            low = text.strip().lower()
            if low not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return low in ("true", "1", "yes")
        if kind is int:
            return int(text)
        if kind is float:
            return float(text)
        if kind is tuple:
            elem = type(current[0]) if current else int
            return tuple(elem(p) for p in text.replace("(", "").replace(")", "").split(",") if p.strip())
        return text
    except ValueError:
        shown = "comma-separated numbers" if kind is tuple else kind.__name__
        raise ConfigError(f"--set {key}={text}: expected {shown}, got {text!r}") from None


def _get(cfg: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _set(cfg: Any, dotted: str, value: Any) -> Any:
    head, _, rest = dotted.partition(".")
    if not rest:
        return dataclasses.replace(cfg, **{head: value})
    return dataclasses.replace(cfg, **{head: _set(getattr(cfg, head), rest, value)})


def _apply_dict(cfg: Any, values: Mapping[str, Any], prefix: str = "") -> Any:
    for name, value in values.items():
        if isinstance(value, Mapping):
            cfg = _apply_dict(cfg, value, prefix + name + ".")
        else:
            cfg = _set(cfg, prefix + name, value)
    return cfg


def parse_overrides(items: Sequence[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"--set expects key=value, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def validate(cfg: Config) -> None:
    _one_of("env", cfg.env, ENV_NAMES)
    _one_of("preset", cfg.preset, PRESETS)
    if cfg.algo not in ALGOS:
        if cfg.algo in PLANNED_ALGOS:
            raise ConfigError(f"algo {cfg.algo!r} is not implemented yet; available: {', '.join(ALGOS)}")
        _one_of("algo", cfg.algo, ALGOS)
    positive = ["seeds", "epochs", "loop.epoch_length", "loop.updates_per_step", "loop.eval_episodes",
                "loop.eval_max_steps", "loop.replay_capacity", "sac.batch_size"]
    for name in positive:
        if _get(cfg, name) < 1:
            raise ConfigError(f"{name} must be a positive integer, got {_get(cfg, name)}")
    if cfg.loop.init_steps < 0:
        raise ConfigError(f"loop.init_steps must be >= 0, got {cfg.loop.init_steps}")
    for name in ("sac.actor_lr", "sac.critic_lr", "sac.alpha_lr", "sac.tau"):
        if not _get(cfg, name) > 0:
            raise ConfigError(f"{name} must be > 0, got {_get(cfg, name)}")
    if not 0 <= cfg.sac.gamma <= 1:
        raise ConfigError(f"sac.gamma must be in [0, 1], got {cfg.sac.gamma}")
    if not cfg.sac.hidden_sizes or min(cfg.sac.hidden_sizes) < 1:
        raise ConfigError(f"sac.hidden_sizes must be positive layer widths, got {cfg.sac.hidden_sizes}")


def resolve(env: str, algo: str, preset: str = "paper", overrides: Mapping[str, str] | None = None,
            **top: Any) -> Config:
    """The full config of a run: defaults <- paper tables <- smoke preset <- ``top`` <- overrides."""
    _one_of("env", env, ENV_NAMES)
    _one_of("preset", preset, PRESETS)
    cfg = Config(env=env, algo=algo, preset=preset)
    facts = PAPER_ENV[env]
    cfg = _apply_dict(cfg, {
        "epochs": facts["epochs"],
        "loop": {"epoch_length": facts["epoch_length"], "init_steps": facts["init_steps"],
                 **PAPER_ALGO.get(algo, {})},
        "sac": {"target_entropy": facts["target_entropy"]},
    })
    if preset == "smoke":
        cfg = _apply_dict(cfg, SMOKE)
    cfg = _apply_dict(cfg, {k: v for k, v in top.items() if v is not None})
    valid = field_names(cfg)
    for key, text in (overrides or {}).items():
        targets = ALIASES.get(key, (key,))
        for target in targets:
            if target not in valid:
                close = difflib.get_close_matches(key, valid + list(ALIASES), n=3)
                hint = f"; did you mean {', '.join(close)}?" if close else f"; valid keys: {', '.join(valid)}"
                raise ConfigError(f"--set {key}: no such config field{hint}")
            if target in ("env", "algo", "preset"):
                raise ConfigError(f"--set {key}: use --{key} instead")
            cfg = _set(cfg, target, _parse(key, text, _get(cfg, target)))
    validate(cfg)
    return cfg


def to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)
