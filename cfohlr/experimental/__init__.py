"""Research levers that are not the paper's method: one module each, and their registry.

Every lever module declares
    NAME       its field under `Config.experimental` and its CLI prefix (--experimental.NAME.*)
    Settings   a frozen dataclass whose defaults switch the lever off
    LEGACY     {"section.field": "settings_field"}: where checkpoints written before the
               redesign kept its options (cfohlr.config_migration.upgrade_config moves them here)
    label(s)   what ship's benchmark label appends when the lever is on (None when off); runs
               with different labels are never pooled in a report
    card(s)    the model card's (field, text) row when the lever is on (None when off)
and, where it has them, its hooks, which the rest of cfohlr reaches through this registry only
(so adding or graduating a lever touches its own module and the LEVERS line):
    RANGES                      {settings_field: (low, high, low_exclusive)} for config checks
    CHANGEABLE_ON_RESUME        True for a schedule that --resume may set or move
    LEGACY_TENSORS              {old tensor name: today's} of checkpoints before the redesign
    goal_observable(s)          the observation flag: the envs show the goal
    encoder_frozen(s, steps)    the schedule: the VAE does not train this iteration
    build(s, model_cfg, mlp)    an agent part (nn.Module) or None when off; held as agent.NAME
    wants_goals(s)              the VAE batches carry each task's hidden goal (the targets)
    fit_goals(part, goals)      the part sees the train goals (N, 3) before training
    vae_loss(s, part, z, batch) (weighted loss, metrics) added to the VAE objective

This package is the bottom layer: it imports nothing else of cfohlr (import-linter checks), so
config, models, tasks and the trainer may all read it.
"""

from __future__ import annotations

import dataclasses
from types import ModuleType
from typing import Any

from cfohlr.experimental import encoder_freeze, oracle, task_decoder

LEVERS: tuple[ModuleType, ...] = (oracle, task_decoder, encoder_freeze)
"""Every lever module, in the order cards and labels list them."""

ExperimentalConfig = dataclasses.make_dataclass(
    "ExperimentalConfig",
    [(m.NAME, m.Settings, dataclasses.field(default_factory=m.Settings)) for m in LEVERS],
    frozen=True)
ExperimentalConfig.__module__ = __name__
ExperimentalConfig.__doc__ = ("Research levers, all off by default; none is the paper's method "
                              "(cfohlr/experimental/, docs/method.md).")


def settings_of(experimental: Any, lever: ModuleType) -> Any:
    """The lever's Settings from an ExperimentalConfig or from config.json's "experimental"
    dict (missing: the lever's defaults, i.e. off)."""
    if isinstance(experimental, dict) or experimental is None:
        return lever.Settings(**(experimental or {}).get(lever.NAME, {}))
    return getattr(experimental, lever.NAME)


def labels(experimental: Any) -> list[str]:
    """The label fragments of the levers that are on."""
    return [t for m in LEVERS if (t := m.label(settings_of(experimental, m))) is not None]


def card_rows(experimental: Any) -> list[tuple[str, str]]:
    """The model card's (field, text) rows of the levers that are on."""
    return [r for m in LEVERS if (r := m.card(settings_of(experimental, m))) is not None]


def ranges() -> dict[str, tuple[float | None, float | None, bool]]:
    """{"experimental.NAME.field": (low, high, low_exclusive)}: every lever's RANGES."""
    return {f"experimental.{m.NAME}.{name}": r for m in LEVERS
            for name, r in getattr(m, "RANGES", {}).items()}


def changeable_on_resume() -> list[str]:
    """The "experimental.NAME" sections that --resume may change (the schedules)."""
    return [f"experimental.{m.NAME}" for m in LEVERS if getattr(m, "CHANGEABLE_ON_RESUME", False)]


def legacy_tensors() -> dict[str, str]:
    """{old tensor name or prefix: today's} of every lever (checkpoints before the redesign)."""
    return {old: new for m in LEVERS for old, new in getattr(m, "LEGACY_TENSORS", {}).items()}


def goal_observable(experimental: Any) -> bool:
    """Whether a lever puts the hidden goal into the observation (the envs to build)."""
    return any(m.goal_observable(settings_of(experimental, m)) for m in LEVERS
               if hasattr(m, "goal_observable"))


def encoder_frozen(experimental: Any, env_steps: int) -> bool:
    """Whether a lever's schedule keeps the task encoder from training in the iteration that
    starts after `env_steps`."""
    return any(m.encoder_frozen(settings_of(experimental, m), env_steps) for m in LEVERS
               if hasattr(m, "encoder_frozen"))


PART_NAMES: tuple[str, ...] = tuple(m.NAME for m in LEVERS if hasattr(m, "build"))
"""The agent attributes that levers may fill with a part of the VAE (None when off)."""


def build_parts(experimental: Any, model_cfg: Any, mlp: Any) -> dict[str, Any]:
    """{NAME: nn.Module or None} for every lever with an agent part, in LEVERS order (a lever
    that is off builds nothing, so it draws no random weights). mlp: cfohlr.models' MLP class
    (this layer imports no models)."""
    return {m.NAME: m.build(settings_of(experimental, m), model_cfg, mlp) for m in LEVERS
            if hasattr(m, "build")}


def wants_goals(experimental: Any) -> bool:
    """Whether a lever's VAE loss needs each task's hidden goal in the VAE batches."""
    return any(m.wants_goals(settings_of(experimental, m)) for m in LEVERS
               if hasattr(m, "wants_goals"))


def fit_goals(agent: Any, goals: Any) -> None:
    """Show every lever part of the agent that wants them the train goals (N, 3) in metres."""
    for m in LEVERS:
        part = getattr(agent, m.NAME, None) if hasattr(m, "fit_goals") else None
        if part is not None:
            m.fit_goals(part, goals)


def vae_loss(experimental: Any, agent: Any, z: Any, batch: Any) -> tuple[Any, dict[str, Any]]:
    """(sum of the levers' weighted VAE losses or 0.0, their metrics) for sampled latents z
    (M, B, L) and the VAE batch (cfohlr.algo.vae_update.VAEBatch)."""
    total: Any = 0.0
    metrics: dict[str, Any] = {}
    for m in LEVERS:
        part = getattr(agent, m.NAME, None) if hasattr(m, "vae_loss") else None
        if part is not None:
            loss, more = m.vae_loss(settings_of(experimental, m), part, z, batch)
            total, metrics = total + loss, metrics | more
    return total, metrics


def any_on(experimental: Any) -> bool:
    """Whether any lever is switched on."""
    return bool(labels(experimental))
