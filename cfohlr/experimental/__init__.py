"""Research levers that are not the paper's method: one module each, and their registry.

Every lever module declares
    NAME       its field under `Config.experimental` and its CLI prefix (--experimental.NAME.*)
    Settings   a frozen dataclass whose defaults switch the lever off
    LEGACY     {"section.field": "settings_field"}: where checkpoints written before the
               redesign kept its options (cfohlr.config_migration.upgrade_config moves them here)
    label(s)   what ship's benchmark label appends when the lever is on (None when off); runs
               with different labels are never pooled in a report
    card(s)    the model card's (field, text) row when the lever is on (None when off)
and its hook into training or evaluation, which the one place that needs it calls.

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


def any_on(experimental: Any) -> bool:
    """Whether any lever is switched on."""
    return bool(labels(experimental))
