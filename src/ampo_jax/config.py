"""Run configuration: one frozen dataclass per component, presets as data, dotted overrides.

``resolve(env, algo, preset, overrides)`` builds the full ``Config`` of a run from the preset tables
below (docs/paper_settings.md) and ``--set key=value`` overrides such as ``sac.actor_lr=1e-4`` or
``loop.epoch_length=500``. Every failure is a ``ConfigError`` whose message is one line naming the
bad value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Any, Mapping, Sequence

from ampo_jax import adaptation, algorithms, dynamics, planner, sac, slbo, trpo
from ampo_jax.envs import ENV_NAMES, ENVS, MODELS as ENV_MODELS

ALGOS = algorithms.NAMES
# paper: the AMPO paper's settings (for mbpo too: the paper compares both under them; for pets the
# PETS code's planner, for slbo the SLBO code's stages); mbpo: the MBPO paper's own settings (G3 and
# rollout schedule); cpu (pets, slbo): sizes 2 CPU cores can carry; smoke: tiny sizes for CI. Each
# algorithm has some of them
# (``algorithms.Algorithm.presets``).
PRESETS = ("paper", "mbpo", "cpu", "smoke")


class ConfigError(ValueError):
    """A bad configuration value; the message is one line for the user."""


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """The compiled training loop (docs/design.md, "The compiled epoch")."""

    epoch_length: int = 1000  # real env steps per epoch
    init_steps: int = 5000  # uniform random exploration steps before the first epoch
    updates_per_step: int = 1  # G3: SAC updates after each real env step
    eval_episodes: int = 10  # deterministic evaluation episodes per epoch
    eval_max_steps: int = 1000  # an evaluation episode is cut here
    replay_capacity: int = 1_000_000  # real-data buffer (clipped to the run's total env steps)


@dataclasses.dataclass(frozen=True)
class MBPOConfig:
    """Model rollouts and the real/model data mix (docs/design.md)."""

    model_train_freq: int = 250  # E: real steps between model trainings (and rollouts)
    rollout_batch_size: int = 100_000  # F: rollout start states drawn from the real buffer
    # [a, b, x, y]: k = x up to epoch a, rising linearly to y at epoch b, y after (int, truncated)
    rollout_schedule: tuple[int, ...] = (0, 1, 1, 1)
    retain_epochs: int = 1  # the model buffer keeps this many epochs of rollouts
    real_ratio: float = 0.05  # share of real transitions in each SAC batch
    compounding_horizon: int = 10  # h of the compounding-error metric
    compounding_windows: int = 64  # h-step windows of recent real data it averages over


@dataclasses.dataclass(frozen=True)
class Config:
    env: str = "hopper"
    env_model: str = "gym"  # the env's model files: "gym" (Gym's own, the paper's tasks) or "fast" (Brax's, tuned)
    algo: str = "sac"
    preset: str = "paper"
    seed: int = 0  # seed i of a run is seed + i
    seeds: int = 1  # seeds trained side by side in one vmapped program
    epochs: int = 300
    loop: LoopConfig = LoopConfig()
    sac: sac.SACConfig = sac.SACConfig()
    model: dynamics.DynamicsConfig = dynamics.DynamicsConfig()
    mbpo: MBPOConfig = MBPOConfig()
    adapt: adaptation.AdaptConfig = adaptation.AdaptConfig()
    planner: planner.PlannerConfig = planner.PlannerConfig()
    slbo: slbo.SLBOConfig = slbo.SLBOConfig()
    trpo: trpo.TRPOConfig = trpo.TRPOConfig()

    @property
    def model_based(self) -> bool:
        """Trains a dynamics model and learns from its rollouts (``algorithms.ALGORITHMS``)."""
        return algorithms.get(self.algo).model_based

    @property
    def adapts(self) -> bool:
        """AMPO and its variants adapt the model's features."""
        return algorithms.get(self.algo).adapts

    @property
    def adaptation_phase(self) -> bool:
        """An adaptation phase runs in the epoch: to adapt, or (mbpo, ``adapt.monitor``) to train a
        critic that only measures the W1 estimate (``algorithms.adaptation_variant``)."""
        return algorithms.adaptation_variant(self) is not None


# docs/paper_settings.md, AMPO table (humanoid from the MBPO table): per-env facts shared by all algorithms.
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
PAPER_SAC = dict(loop=dict(updates_per_step=1))
# Model-based, AMPO paper table: G3, model training period E and rollout schedule per env (humanoid,
# which the AMPO paper does not run, from the MBPO table).
PAPER_MODEL_BASED = {
    "inverted_pendulum": dict(loop=dict(updates_per_step=30), mbpo=dict(model_train_freq=125)),
    "swimmer": dict(loop=dict(updates_per_step=20)),
    "hopper": dict(loop=dict(updates_per_step=20), mbpo=dict(rollout_schedule=(5, 45, 1, 20))),
    "walker2d": dict(loop=dict(updates_per_step=20)),
    "ant": dict(loop=dict(updates_per_step=20), mbpo=dict(rollout_schedule=(10, 50, 1, 20))),
    "halfcheetah": dict(loop=dict(updates_per_step=40), mbpo=dict(rollout_schedule=(1, 30, 1, 5))),
    "humanoid": dict(loop=dict(updates_per_step=20),
                     mbpo=dict(model_train_freq=1000, rollout_schedule=(20, 300, 1, 25), retain_epochs=5),
                     model=dict(hidden_sizes=(400, 400, 400, 400))),
}
# Adaptation, AMPO paper table: G2 (extractor steps per model training), the stop epoch and the
# per-member batch. mbpo uses the same numbers for its monitoring critic. Humanoid, which the AMPO
# paper does not run, keeps the defaults (hopper's).
PAPER_ADAPT = {
    "inverted_pendulum": dict(steps=(6,), stop_epoch=6, batch_size=64),
    "swimmer": dict(steps=(40,), stop_epoch=6),
    "hopper": dict(steps=(400,), stop_epoch=40),
    "walker2d": dict(steps=(1000,), stop_epoch=80),
    "ant": dict(steps=(3000,), stop_epoch=60),
    "halfcheetah": dict(steps=(0, 30, 100, 1000), stop_epoch=30),
    "humanoid": dict(),
}
# The MMD variant's own settings in the reference code (docs/paper_settings.md, "MMD variant overrides").
PAPER_MMD = {
    "hopper": dict(mbpo=dict(rollout_schedule=(5, 45, 1, 15)), adapt=dict(steps=(1000,), stop_epoch=45)),
    "walker2d": dict(mbpo=dict(rollout_schedule=(20, 150, 1, 1)), adapt=dict(steps=(1000,), stop_epoch=60)),
    "ant": dict(mbpo=dict(model_train_freq=200, real_ratio=0.1, rollout_schedule=(10, 60, 1, 20)),
                adapt=dict(steps=(2000,), stop_epoch=60)),
}
# The MBPO paper's own settings where they differ from the AMPO table (the `mbpo` preset, from MBPO's
# reference configs); the swimmer, which MBPO does not run, keeps the AMPO settings.
MBPO_OWN = {
    "inverted_pendulum": dict(loop=dict(updates_per_step=10, init_steps=500), mbpo=dict(model_train_freq=250)),
    "hopper": dict(epochs=125, mbpo=dict(rollout_schedule=(20, 150, 1, 15))),
    "halfcheetah": dict(epochs=400, mbpo=dict(rollout_schedule=(0, 1, 1, 1))),
    "ant": dict(mbpo=dict(rollout_schedule=(20, 100, 1, 25))),
}
# PETS (docs/design.md, "PETS: planning through the ensemble"): the ensemble as for MBPO, trained on all real data every
# mbpo.model_train_freq real steps; paper: the PETS code's planner (PlannerConfig's defaults) and one
# model training per epoch (a PETS trial: an episode's worth of steps); cpu: a planner about 66 times
# cheaper per step, an epoch of 1000 steps (a trial) with the model trained every 250 and 2
# evaluation episodes (an evaluation step costs a training step's plan per episode).
# The planner's reward per env (planner.REWARDS), in every preset: "known" where the PETS code
# defines a task cost (the env's known_reward_source), "learned" elsewhere, as mbrl-lib plans.
PETS_REWARD = {
    "inverted_pendulum": "known",  # the PETS code's cartpole cost: its cartpole is this model file
    "halfcheetah": "known",  # the PETS code's halfcheetah cost
    "swimmer": "learned",  # mbrl-lib (a reward head, the env's termination); likewise below
    "hopper": "learned",
    "walker2d": "learned",
    "ant": "learned",
    "humanoid": "learned",
}
PAPER_PETS = {env: dict(mbpo=dict(model_train_freq=facts["epoch_length"]), planner=dict(reward=PETS_REWARD[env]))
              for env, facts in PAPER_ENV.items()}
CPU_PETS = dict(
    loop=dict(epoch_length=1000, eval_episodes=2),
    mbpo=dict(model_train_freq=250),
    planner=dict(horizon=15, population=100, num_elites=10, iterations=3, particles=5),
)
SMOKE_PETS = dict(
    mbpo=dict(model_train_freq=25),
    model=dict(hidden_sizes=(32, 32, 32, 32), batch_size=32, max_passes=10),
    planner=dict(horizon=5, population=16, num_elites=4, iterations=2, particles=5),
)
# SLBO (docs/design.md, "SLBO: stages of TRPO in the model"): the ensemble trained on the multi-step
# loss (H 2, windows of 128), no warm-up (stage 0 collects with the initial policy). paper: the official
# code's stages of 10,000 real steps, 100 stages; cpu: 20 stages of 2,000 steps, 5 rounds of 100 model
# steps and 10 TRPO updates on 4 x 500 virtual steps (100k rollout steps a stage, 1/32 of paper).
PAPER_SLBO = dict(
    epochs=100,
    loop=dict(epoch_length=10_000, init_steps=0),
    model=dict(loss="multistep", multistep_h=2, batch_size=128),
)
CPU_SLBO = dict(
    epochs=20,
    loop=dict(epoch_length=2_000),
    slbo=dict(iterations=5, policy_updates=10, virtual_envs=4),
)
SMOKE_SLBO = dict(
    loop=dict(init_steps=0),
    model=dict(hidden_sizes=(32, 32, 32, 32), batch_size=32),
    slbo=dict(iterations=2, model_steps=5, policy_updates=2, virtual_envs=2, rollout_steps=20, start_states=16),
    trpo=dict(value_batch=16),
)
# Tiny sizes that finish in seconds on 2 CPU cores (the CLI smoke tests and CI).
SMOKE = dict(
    epochs=2,
    loop=dict(epoch_length=50, init_steps=100, updates_per_step=1, eval_episodes=2, eval_max_steps=50,
              replay_capacity=10_000),
    sac=dict(hidden_sizes=(32, 32), batch_size=32),
)
SMOKE_MODEL_BASED = dict(
    loop=dict(updates_per_step=2),
    mbpo=dict(model_train_freq=25, rollout_batch_size=64, rollout_schedule=(0, 2, 1, 3)),
    model=dict(hidden_sizes=(32, 32, 32, 32), batch_size=32, max_passes=10),
    # adaptation in epoch 0 only, so a 2-epoch smoke run takes both sides of the on/off branch
    adapt=dict(steps=(2,), stop_epoch=0, batch_size=16, critic_hidden=16),
)
# Shorthands accepted by --set: one name setting several fields.
ALIASES = {"sac.lr": ("sac.actor_lr", "sac.critic_lr", "sac.alpha_lr"), "pets.reward": ("planner.reward",)}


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


def get_field(cfg: Any, dotted: str) -> Any:
    """The value of a dotted field name (``"sac.actor_lr"``) of a config."""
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
    _one_of("env_model", cfg.env_model, ENV_MODELS)
    _one_of("preset", cfg.preset, PRESETS)
    _one_of("algo", cfg.algo, ALGOS)
    positive = ["seeds", "epochs", "loop.epoch_length", "loop.updates_per_step", "loop.eval_episodes",
                "loop.eval_max_steps", "loop.replay_capacity", "sac.batch_size"]
    for name in positive:
        if get_field(cfg, name) < 1:
            raise ConfigError(f"{name} must be a positive integer, got {get_field(cfg, name)}")
    if cfg.loop.init_steps < 0:
        raise ConfigError(f"loop.init_steps must be >= 0, got {cfg.loop.init_steps}")
    for name in ("sac.actor_lr", "sac.critic_lr", "sac.alpha_lr", "sac.tau"):
        if not get_field(cfg, name) > 0:
            raise ConfigError(f"{name} must be > 0, got {get_field(cfg, name)}")
    if not 0 <= cfg.sac.gamma <= 1:
        raise ConfigError(f"sac.gamma must be in [0, 1], got {cfg.sac.gamma}")
    if not cfg.sac.hidden_sizes or min(cfg.sac.hidden_sizes) < 1:
        raise ConfigError(f"sac.hidden_sizes must be positive layer widths, got {cfg.sac.hidden_sizes}")
    _check_preset(cfg.algo, cfg.preset)
    if cfg.model_based:
        _validate_model_based(cfg)
    LEARNER_CHECKS.get(algorithms.get(cfg.algo).learner, lambda cfg: None)(cfg)


def _validate_stages(cfg: Config) -> None:
    batch = cfg.slbo.virtual_envs * cfg.slbo.rollout_steps
    if batch < cfg.trpo.value_batch:
        raise ConfigError(f"a TRPO batch of slbo.virtual_envs x slbo.rollout_steps = {batch} samples is smaller "
                          f"than one value minibatch (trpo.value_batch = {cfg.trpo.value_batch})")


def _validate_planning(cfg: Config) -> None:
    """What involves two fields (``planner.PlannerConfig`` checks each field alone)."""
    p = cfg.planner
    if p.num_elites > p.population:
        raise ConfigError(f"planner.num_elites ({p.num_elites}) must be <= planner.population ({p.population})")
    if p.particles % cfg.model.num_elites:
        raise ConfigError(f"planner.particles ({p.particles}) must be a multiple of model.num_elites "
                          f"({cfg.model.num_elites}): each elite propagates the same number of particles")
    known = [name for name, (cls, _) in ENVS.items() if cls.known_reward_source]
    if p.reward == "known" and cfg.env not in known:
        raise ConfigError(f"planner.reward 'known' is not defined for {cfg.env}; a known task reward exists for "
                          f"{', '.join(known)} (elsewhere use planner.reward=learned)")


def _check_preset(algo: str, preset: str) -> None:
    """Each algorithm has some of the presets (``algorithms.Algorithm.presets``)."""
    if preset not in algorithms.get(algo).presets:
        raise ConfigError(f"preset {preset!r} is not defined for {algo}; valid: {', '.join(algorithms.get(algo).presets)}")


def _validate_model_based(cfg: Config) -> None:
    m = cfg.mbpo
    for name in ("mbpo.model_train_freq", "mbpo.rollout_batch_size", "mbpo.retain_epochs",
                 "mbpo.compounding_horizon", "mbpo.compounding_windows", "model.batch_size",
                 "model.max_passes"):
        if get_field(cfg, name) < 1:
            raise ConfigError(f"{name} must be a positive integer, got {get_field(cfg, name)}")
    chunked = algorithms.get(cfg.algo).chunked  # slbo trains after collecting: no E, no warm-up needed
    if chunked and cfg.loop.epoch_length % m.model_train_freq:
        raise ConfigError(f"loop.epoch_length ({cfg.loop.epoch_length}) must be a multiple of "
                          f"mbpo.model_train_freq ({m.model_train_freq})")
    schedule = m.rollout_schedule
    if len(schedule) != 4 or schedule[1] <= schedule[0] or min(schedule[2:]) < 1:
        raise ConfigError(f"mbpo.rollout_schedule must be a,b,x,y with a < b and lengths x, y >= 1, got "
                          f"{','.join(map(str, schedule))}")
    if not 0 <= m.real_ratio <= 1:
        raise ConfigError(f"mbpo.real_ratio must be in [0, 1], got {m.real_ratio}")
    if chunked and cfg.loop.init_steps < 1:
        raise ConfigError(f"{cfg.algo} needs real data before its first model training: loop.init_steps "
                          f"must be >= 1, got {cfg.loop.init_steps}")
    if not cfg.model.hidden_sizes or min(cfg.model.hidden_sizes) < 1:
        raise ConfigError(f"model.hidden_sizes must be positive layer widths, got {cfg.model.hidden_sizes}")
    if cfg.adaptation_phase and cfg.adapt.stop_epoch < 0:
        raise ConfigError(f"adapt.stop_epoch must be >= 0, got {cfg.adapt.stop_epoch}")


def _dyna_presets(cfg: Config, env: str, algo: str, preset: str) -> Config:
    """SAC's paper settings, or MBPO's and the adaptation's (ampo-mmd's own, MBPO's own preset)."""
    if not algorithms.get(algo).model_based:
        cfg = _apply_dict(cfg, PAPER_SAC)
    else:
        cfg = _apply_dict(cfg, PAPER_MODEL_BASED[env])
        cfg = _apply_dict(cfg, {"adapt": PAPER_ADAPT[env]})
        if algo == "ampo-mmd":
            cfg = _apply_dict(cfg, PAPER_MMD.get(env, {}))
        if preset == "mbpo":
            cfg = _apply_dict(cfg, MBPO_OWN.get(env, {}))
    if preset == "smoke":
        cfg = _apply_dict(cfg, SMOKE)
        if algorithms.get(algo).model_based:
            cfg = _apply_dict(cfg, SMOKE_MODEL_BASED)
    return cfg


def _planning_presets(cfg: Config, env: str, algo: str, preset: str) -> Config:
    cfg = _apply_dict(cfg, PAPER_PETS[env])
    if preset == "cpu":
        facts = PAPER_ENV[env]
        cfg = _apply_dict(cfg, dict(CPU_PETS, epochs=max(1, facts["epochs"] * facts["epoch_length"] // 1000)))
    return _apply_dict(_apply_dict(cfg, SMOKE), SMOKE_PETS) if preset == "smoke" else cfg


def _stages_presets(cfg: Config, env: str, algo: str, preset: str) -> Config:
    cfg = _apply_dict(cfg, PAPER_SLBO)
    if preset == "cpu":
        cfg = _apply_dict(cfg, CPU_SLBO)
    return _apply_dict(_apply_dict(cfg, SMOKE), SMOKE_SLBO) if preset == "smoke" else cfg


# What each kind of learner (``learners.KINDS``) adds: its preset layers on top of the env's
# facts, and its checks of settings that involve two fields.
LEARNER_PRESETS = {"dyna": _dyna_presets, "planning": _planning_presets, "stages": _stages_presets}
LEARNER_CHECKS = {"planning": _validate_planning, "stages": _validate_stages}


def resolve(env: str, algo: str, preset: str = "paper", overrides: Mapping[str, str] | None = None,
            **top: Any) -> Config:
    """The full config of a run: defaults <- paper tables (<- MBPO's own) <- smoke <- ``top`` <- overrides."""
    _one_of("env", env, ENV_NAMES)
    _one_of("preset", preset, PRESETS)
    _one_of("algo", algo, ALGOS)
    _check_preset(algo, preset)
    cfg = Config(env=env, algo=algo, preset=preset)
    facts = PAPER_ENV[env]
    cfg = _apply_dict(cfg, {
        "epochs": facts["epochs"],
        "loop": {"epoch_length": facts["epoch_length"], "init_steps": facts["init_steps"]},
        "sac": {"target_entropy": facts["target_entropy"]},
    })
    cfg = LEARNER_PRESETS[algorithms.get(algo).learner](cfg, env, algo, preset)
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
            try:
                cfg = _set(cfg, target, _parse(key, text, get_field(cfg, target)))
            except ConfigError:
                raise
            except ValueError as err:  # a component config's own consistency check
                raise ConfigError(f"--set {key}={text}: {err}") from None
    validate(cfg)
    return cfg


def to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(values: Mapping[str, Any]) -> Config:
    """The inverse of ``to_dict`` (also of its JSON round trip, which turns tuples into lists); a
    value of the wrong type or a field this code does not know is a ``ConfigError``."""

    def build(cls, data: Mapping[str, Any], prefix: str):
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise ConfigError(f"config field {prefix}{unknown[0]} is not known to this version of ampo_jax")
        kwargs = {}
        for name, value in data.items():
            default = getattr(cls(), name)
            if dataclasses.is_dataclass(default):
                value = build(type(default), value, prefix + name + ".")
            elif isinstance(default, tuple):
                value = tuple(value)
            kwargs[name] = value
        return cls(**kwargs)

    # a config written before env_model existed trained on Brax's model files, now the "fast" model
    cfg = build(Config, {"env_model": "fast", **values}, "")
    validate(cfg)
    return cfg
