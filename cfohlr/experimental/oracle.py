"""The oracle switch for calibration: the goal in the observation, so nothing is left to infer.

Meta-World's ML benchmarks hide the goal (the agent must infer it from rewards); with this on the
sampler builds Meta-World's goal-observable envs instead. What PPO reaches then bounds what task
inference can give. Hook: `goal_observable(settings)`, read through the registry by the sampler
factories.
"""

from __future__ import annotations

from dataclasses import dataclass

NAME = "oracle"


@dataclass(frozen=True)
class Settings:
    """Calibration oracle: not meta-RL."""

    goal_observable: bool = False
    """Put the goal into the observation (Meta-World's non-partially-observable envs); off = the
    benchmarks' goal-hidden envs, the paper's setting."""


LEGACY = {"env.goal_observable": "goal_observable"}


def goal_observable(settings: Settings) -> bool:
    """Whether the envs show the goal."""
    return settings.goal_observable


def label(settings: Settings) -> str | None:
    return "goal in the observation (oracle, nothing to infer)" if settings.goal_observable else None


def card(settings: Settings) -> tuple[str, str] | None:
    if not settings.goal_observable:
        return None
    return ("oracle", "the goal was in the observation (`--experimental.oracle.goal-observable`): "
                      "nothing was left to infer, so this measures the learner, not task inference")
