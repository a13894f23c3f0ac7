"""A late freeze of the task encoder: after N env steps the VAE stops training, PPO goes on.

A policy reads the belief through the encoder's current code, which moves with every VAE update;
frozen late, the policy learns against a fixed code (ours; not VariBAD's or SDVT's). While frozen
the VAE losses are still measured on one batch per iteration, so the curves go on. A schedule:
changing it on --resume bends it. Hook: `encoder_frozen(settings, env_steps)`, asked through
the registry by the trainer before each VAE update.
"""

from __future__ import annotations

from dataclasses import dataclass

NAME = "encoder_freeze"


@dataclass(frozen=True)
class Settings:
    """Freeze the task encoder and its decoders late in training."""

    at_env_steps: int | None = None
    """Env steps after which the task encoder and decoders stop training; None = they train
    throughout (the paper, VariBAD)."""


RANGES = {"at_env_steps": (0, None, False)}
LEGACY = {"train.freeze_encoder_at": "at_env_steps"}
CHANGEABLE_ON_RESUME = True
"""A schedule, like train.*: --resume may set or move it."""


def encoder_frozen(settings: Settings, env_steps: int) -> bool:
    """Whether the encoder is frozen for the iteration that starts after `env_steps`."""
    return settings.at_env_steps is not None and env_steps >= settings.at_env_steps


def label(settings: Settings) -> str | None:
    if settings.at_env_steps is None:
        return None
    return f"task encoder frozen from {settings.at_env_steps:,} env steps"


def card(settings: Settings) -> tuple[str, str] | None:
    if settings.at_env_steps is None:
        return None
    return ("encoder schedule", f"the task encoder and decoders stopped training at "
            f"{settings.at_env_steps:,} env steps (`--experimental.encoder-freeze.at-env-steps`); "
            "the policy alone trained after")
