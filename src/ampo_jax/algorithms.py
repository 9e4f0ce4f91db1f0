"""What each algorithm is, and the per-epoch schedules every part of the project derives from it.

``ALGORITHMS`` is the one table of algorithms: name -> its learner (``learners``) and which phases
its epoch runs. The loop composes its epoch from the row's learner (``loop.make_train``), config
resolves presets by the rows, sweep, plot, bench and the experiment scripts read them; nothing else
lists algorithms. Adding an algorithm is adding a row here (and the module of a new learner or phase
it needs).

The schedules (``rollout_length``, ``adapt_steps``, ``adapting``) are the one place that turns a
config and an epoch index into the rollout length k, the adaptation steps G2 and whether adaptation
runs. They work on Python ints (host code: sweep estimates, plots) and on traced int32 scalars
(inside the compiled epoch), with the same integer arithmetic.

This module imports no jax at import time, so ``plot`` stays light.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional

Config = Any  # a ``config.Config``, read by field: config imports this table, so this module imports no config


class Variant(NamedTuple):
    """What an adaptation phase does. loss: ``"wgan"`` (WGAN-GP critic, the paper's AMPO), ``"mmd"``
    (the appendix's MMD) or ``"monitor"`` (a critic that only measures W1; nothing adapts);
    extractors: ``"two"`` (a real and a simulated copy), ``"shared"`` (one copy maps both, AMPO-SW) or
    ``"frozen_real"`` (the real copy never moves, ADDA); stops: whether adaptation ends after
    ``adapt.stop_epoch``."""

    loss: str
    extractors: str = "two"
    stops: bool = True


class Algorithm(NamedTuple):
    """One row of the table. model_based: trains the dynamics ensemble (MBPO's model phase);
    learner: what acts and learns, the module of that name in ``learners`` (``learners.KINDS``):
    ``"dyna"`` (a SAC agent on real data and, model-based, on branched model rollouts),
    ``"planning"`` (PETS' CEM through the model: no agent, no rollouts, no model pool) or
    ``"stages"`` (SLBO's stages: TRPO on virtual rollouts from start states); adaptation: the variant
    of its adaptation phase, None if it has none; presets: the ``config`` presets it has; adapts: the
    adaptation changes the model's features (False for mbpo's monitoring critic)."""

    name: str
    model_based: bool
    adaptation: Optional[Variant] = None
    description: str = ""
    learner: str = "dyna"
    presets: tuple = ("paper", "mbpo", "smoke")

    @property
    def sac(self) -> bool:
        """Learns a SAC agent (reads the ``sac`` settings)."""
        return self.learner == "dyna"

    @property
    def rollouts(self) -> bool:
        """Learns from branched model rollouts (MBPO and the AMPO variants)."""
        return self.model_based and self.sac

    @property
    def chunked(self) -> bool:
        """Trains its model at the start of every ``mbpo.model_train_freq`` real steps (so it needs
        real data before the first), where SLBO's stages train after collecting."""
        return self.model_based and self.learner != "stages"

    @property
    def adapts(self) -> bool:
        return self.adaptation is not None and self.adaptation.loss != "monitor"

    @property
    def monitored(self) -> bool:
        """Its adaptation phase is the W1 monitoring critic (mbpo, when ``adapt.monitor`` is on)."""
        return self.adaptation is not None and self.adaptation.loss == "monitor"


ALGORITHMS = {a.name: a for a in (
    Algorithm("sac", model_based=False, description="model-free SAC on real data only"),
    Algorithm("mbpo", model_based=True, adaptation=Variant("monitor"),
              description="MBPO: ensemble, branched rollouts, SAC on mixed data (optional W1 monitoring critic)"),
    Algorithm("ampo", model_based=True, adaptation=Variant("wgan"),
              description="MBPO + WGAN-GP feature adaptation (the paper's method)"),
    Algorithm("ampo-mmd", model_based=True, adaptation=Variant("mmd"),
              description="MBPO + MMD feature adaptation (the paper's appendix)"),
    Algorithm("ampo-sw", model_based=True, adaptation=Variant("wgan", extractors="shared"),
              description="adaptation with one extractor shared by real and simulated data"),
    Algorithm("ampo-adda", model_based=True, adaptation=Variant("wgan", extractors="frozen_real"),
              description="adaptation with the real-data extractor frozen (ADDA)"),
    Algorithm("ampo-nostop", model_based=True, adaptation=Variant("wgan", stops=False),
              description="ampo with adaptation never stopped"),
    Algorithm("pets", model_based=True, learner="planning", presets=("paper", "cpu", "smoke"),
              description="PETS: the same ensemble, CEM planning through it at every real step"),
    Algorithm("slbo", model_based=True, learner="stages", presets=("paper", "cpu", "smoke"),
              description="SLBO: the ensemble on the multi-step loss, TRPO on its rollouts from start states"),
)}
NAMES = tuple(ALGORITHMS)


def get(name: str) -> Algorithm:
    """The row of ``name``; a ``KeyError`` naming the valid names otherwise."""
    if name not in ALGORITHMS:
        raise KeyError(f"unknown algo {name!r}; valid: {', '.join(NAMES)}")
    return ALGORITHMS[name]


def adaptation_variant(cfg: Config) -> Optional[Variant]:
    """The variant of the adaptation phase ``cfg``'s epoch runs, or None: an adapting algorithm's own;
    mbpo's monitoring critic only while ``adapt.monitor`` is on."""
    variant = get(cfg.algo).adaptation
    if variant is not None and variant.loss == "monitor" and not cfg.adapt.monitor:
        return None
    return variant


# ----------------------------------------------------------------------------------------------
# Schedules
# ----------------------------------------------------------------------------------------------


def schedule_value(schedule, epoch):
    """A schedule ``(a, b, x, y)`` at ``epoch``: x up to epoch a, rising linearly to y at epoch b, y
    after, truncated to an int: ``int(x + min(1, max(0, (e - a) / (b - a))) * (y - x))``, computed
    exactly in integers as ``x + floor(t (y - x) / (b - a))`` with ``t = clip(e - a, 0, b - a)`` (equal
    to the truncation for values >= 0). A Python int epoch gives an int; a jax scalar (or a traced
    schedule: a vmapped study's G2) an int32 array."""
    import jax

    if isinstance(epoch, int) and not any(isinstance(v, jax.Array) for v in schedule):
        a, b, x, y = (int(v) for v in schedule)
        t = min(max(epoch - a, 0), b - a)
        return x + (t * (y - x)) // (b - a)
    import jax.numpy as jnp

    a, b, x, y = (v if isinstance(v, jax.Array) else int(v) for v in schedule)

    t = jnp.clip(jnp.asarray(epoch, jnp.int32) - a, 0, b - a)
    return (x + (t * (y - x)) // (b - a)).astype(jnp.int32)


def rollout_length(cfg: Config, epoch):
    """k(e): model rollout steps in epoch ``epoch`` (``mbpo.rollout_schedule``); 0 without rollouts."""
    if not get(cfg.algo).rollouts:
        if isinstance(epoch, int):
            return 0
        import jax.numpy as jnp

        return jnp.zeros((), jnp.int32)
    return schedule_value(cfg.mbpo.rollout_schedule, epoch)


def adapt_steps(cfg: Config, epoch):
    """G2(e): adaptation iterations per model training in epoch ``epoch`` (``adapt.steps``), whether
    or not adaptation runs then (``adapting``)."""
    return schedule_value(cfg.adapt.schedule, epoch)


def adapting(cfg: Config, epoch):
    """Whether the adaptation phase runs in epoch ``epoch``: while ``epoch <= adapt.stop_epoch`` for a
    variant that stops, always for one that does not, never without an adaptation phase."""
    variant = adaptation_variant(cfg)
    if variant is None:
        return False
    if not variant.stops:
        if isinstance(epoch, int):
            return True
        import jax.numpy as jnp

        return jnp.asarray(True)
    return epoch <= cfg.adapt.stop_epoch


# ----------------------------------------------------------------------------------------------
# Sizes: static shapes and pool windows derived from the config
# ----------------------------------------------------------------------------------------------


def chunks_per_epoch(cfg: Config) -> int:
    """Model trainings per epoch: epoch_length / E for a chunked learner (``Algorithm.chunked``),
    else (model-free, or SLBO's stages, which train after collecting) one chunk."""
    return cfg.loop.epoch_length // cfg.mbpo.model_train_freq if get(cfg.algo).chunked else 1


def replay_capacity(cfg: Config) -> int:
    """The real buffer's slots: ``loop.replay_capacity``, but never more than the run takes env steps."""
    total = cfg.loop.init_steps + cfg.epochs * cfg.loop.epoch_length
    return max(1, min(cfg.loop.replay_capacity, total))


def real_batch_size(cfg: Config) -> int:
    """Real transitions in each SAC batch: ``int(batch * real_ratio)`` (MBPO's split); all for SAC."""
    if not get(cfg.algo).rollouts:
        return cfg.sac.batch_size
    return int(cfg.sac.batch_size * cfg.mbpo.real_ratio)


def max_rollout_length(cfg: Config) -> int:
    return max(cfg.mbpo.rollout_schedule[2:])


def model_buffer_capacity(cfg: Config) -> int:
    """Rollouts of ``retain_epochs`` epochs at the largest k: F * k_max * (epoch_length / E) * retain."""
    m = cfg.mbpo
    return m.rollout_batch_size * max_rollout_length(cfg) * chunks_per_epoch(cfg) * m.retain_epochs


def model_window(cfg: Config, k):
    """The model pool SAC samples from: the newest F * k * (epoch_length / E) * retain rollout samples
    (MBPO sizes its pool this way for the current k). ``k`` an int or a traced int32 scalar."""
    m = cfg.mbpo
    return (m.rollout_batch_size * chunks_per_epoch(cfg) * m.retain_epochs) * k
