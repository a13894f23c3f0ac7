"""VariBAD's task decoder (`decode_task`): the encoder also learns to decode each train task's
hidden goal position from z.

It supervises the encoder with the goal during training only: the policy never sees the goal and
evaluation runs without the decoder. The targets are standardised per axis by the train goals
(std floored at 1 cm, so a fixed axis does not blow up); the loss is the squared error summed
over x, y, z of the standardised goal, averaged over latents and meta-episodes, weighted by
`coef` in the VAE objective. Hook: `TaskDecoder.loss`, called by cfohlr.algo.vae_update when the
agent has a task decoder (`build` returns None when the lever is off).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from torch import Tensor, nn

NAME = "task_decoder"
GOAL_DIM = 3
"""x, y, z of the goal in metres (Meta-World's `_target_pos`)."""


@dataclass(frozen=True)
class Settings:
    """Decode the hidden goal from z (training only)."""

    coef: float = 0.0
    """Weight of the task-decoder loss in the VAE objective; 0 = off (the paper's objective, which
    infers the goal from reward and state reconstruction alone)."""


LEGACY = {"vae.task_loss_coef": "coef"}
LEGACY_TENSORS = {"agent.goal_mean": "agent.task_decoder.goal_mean",
                  "agent.goal_std": "agent.task_decoder.goal_std",
                  "agent.task_decoder.layers.": "agent.task_decoder.net.layers."}
"""Tensor names of checkpoints written before the redesign -> today's (prefixes end in '.')."""


@functools.cache
def _decoder_class() -> type[nn.Module]:
    """The TaskDecoder module class, defined on first use: importing the lever (the config does,
    and the workbench reads configs) then costs no torch import."""
    import torch
    from torch import nn

    class TaskDecoder(nn.Module):
        """p(goal | z): `net` maps z (..., L) to the standardised goal (..., 3)."""

        def __init__(self, net: nn.Module) -> None:
            super().__init__()
            self.net = net
            self.register_buffer("goal_mean", torch.zeros(GOAL_DIM))
            self.register_buffer("goal_std", torch.ones(GOAL_DIM))

        @torch.no_grad()
        def set_goal_stats(self, goals: Tensor) -> None:
            """Standardise targets by the train goals (N, 3) in metres."""
            self.goal_mean.copy_(goals.mean(0))
            self.goal_std.copy_(goals.std(0, correction=0).clamp_min(0.01))

        def forward(self, z: Tensor) -> Tensor:
            """z (..., L) -> decoded goal (..., 3) in standard units."""
            return self.net(z)

        def loss(self, z: Tensor, goal: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
            """z (M, B, L) sampled latents, goal (B, 3) metres -> (loss, {task_loss, task_error_m}),
            task_error_m the mean distance in metres between decoded and true goal."""
            g_hat = self(z)
            loss = (g_hat - (goal - self.goal_mean) / self.goal_std).pow(2).sum(-1).mean()
            error = (g_hat * self.goal_std + self.goal_mean - goal).norm(dim=-1).mean()
            return loss, {"task_loss": loss, "task_error_m": error}

    return TaskDecoder


def build(settings: Settings, make_net: Callable[[], nn.Module]) -> nn.Module | None:
    """The decoder (a TaskDecoder: `net` = make_net(), an MLP from z to 3 values, and the goal
    statistics) or None when the lever is off (then make_net is not called, so no random
    weights are drawn)."""
    return _decoder_class()(make_net()) if settings.coef > 0 else None


def label(settings: Settings) -> str | None:
    return "encoder trained with the goal as a target (training only)" if settings.coef > 0 else None


def card(settings: Settings) -> tuple[str, str] | None:
    if not settings.coef > 0:
        return None
    return ("goal supervision", "the task encoder was also trained to decode each train task's "
            f"hidden goal position from z (`--experimental.task-decoder.coef` = {settings.coef:g}, "
            "VariBAD's decode_task); the policy never saw the goal, and evaluation ran without it")
