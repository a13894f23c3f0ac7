"""A logit scale (inverse temperature) for the expert gate: alpha = softmax(s * W e(instruction)).

Eq. 4 has no scale. Measured on the shipped ML10 checkpoints (docs/method.md, "Why the gates stay
flat"), W e spreads over the experts by ~0.02 at initialisation and ~0.2 after 2M env steps, too
little for softmax to leave uniform, while the instruction embeddings, the experts and the
action's dependence on the gate all differ enough. A scale s multiplies the logits' spread at
initialisation and every PPO step's effect on them by s: the usual gate temperature of
mixture-of-experts practice. Not yet shown to help (it needs an ML10 retrain), hence here.
Hook: `scale(settings)`, read by cfohlr.models.experts.InstructionGate.
"""

from __future__ import annotations

from dataclasses import dataclass

NAME = "gate_scale"


@dataclass(frozen=True)
class Settings:
    """Scale of the expert gate's logits."""

    logit_scale: float = 1.0
    """s in alpha = softmax(s * W e); 1 = eq. 4 as printed."""


LEGACY: dict[str, str] = {}


def scale(settings: Settings) -> float:
    """The factor on the gate's logits."""
    return float(settings.logit_scale)


def label(settings: Settings) -> str | None:
    return None if settings.logit_scale == 1.0 else f"gate logits scaled by {settings.logit_scale:g}"


def card(settings: Settings) -> tuple[str, str] | None:
    if settings.logit_scale == 1.0:
        return None
    return ("gate scale", f"the expert gate was softmax({settings.logit_scale:g} x W e(instruction)) "
            "(`--experimental.gate-scale.logit-scale`), eq. 4 with a temperature")
