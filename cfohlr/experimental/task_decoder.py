"""VariBAD's task decoder (`decode_task`): the encoder also learns to decode each train task's
hidden goal position from z.

It supervises the encoder with the goal during training only: the policy never sees the goal and
evaluation runs without the decoder. The targets are standardised per axis by the train goals
(std floored at 1 cm, so a fixed axis does not blow up); the loss is the squared error summed
over x, y, z of the standardised goal, averaged over latents and meta-episodes, weighted by
`coef` in the VAE objective. Hooks (through the registry, cfohlr.experimental): `build` (the
agent's `task_decoder`, None when the lever is off), `wants_goals` and `fit_goals` (the trainer's
targets), `vae_loss` (cfohlr.algo.vae_update).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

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


RANGES = {"coef": (0, None, False)}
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


def build(settings: Settings, model_cfg: Any, mlp: Any) -> nn.Module | None:
    """The decoder (a TaskDecoder: `net` = mlp(latent_dim, decoder_hidden, 3) with ReLUs, the
    reward decoder's shape, and the goal statistics) or None when the lever is off (then no
    random weights are drawn). model_cfg: cfohlr.config.ModelConfig; mlp: cfohlr.models' MLP."""
    if not settings.coef > 0:
        return None
    return _decoder_class()(mlp(model_cfg.latent_dim, model_cfg.decoder_hidden, GOAL_DIM,
                                activation="relu"))


def wants_goals(settings: Settings) -> bool:
    """The VAE batches carry each task's goal (B, 3) when the decoder is on."""
    return settings.coef > 0


def fit_goals(decoder: nn.Module, goals: Tensor) -> None:
    """Standardise the targets by the train goals (N, 3) in metres."""
    decoder.set_goal_stats(goals)


def vae_loss(settings: Settings, decoder: nn.Module, z: Tensor, batch: Any
             ) -> tuple[Tensor, dict[str, Tensor]]:
    """(coef * the decoder's loss, {task_loss, task_error_m}) for sampled latents z (M, B, L)
    and a VAE batch whose task_goal (B, 3) holds the goals in metres."""
    if batch.task_goal is None:
        raise ValueError("the agent has a task decoder: the VAE batch needs task_goal (B, 3)")
    loss, metrics = decoder.loss(z, batch.task_goal)
    return settings.coef * loss, metrics


def label(settings: Settings) -> str | None:
    return "encoder trained with the goal as a target (training only)" if settings.coef > 0 else None


def card(settings: Settings) -> tuple[str, str] | None:
    if not settings.coef > 0:
        return None
    return ("goal supervision", "the task encoder was also trained to decode each train task's "
            f"hidden goal position from z (`--experimental.task-decoder.coef` = {settings.coef:g}, "
            "VariBAD's decode_task); the policy never saw the goal, and evaluation ran without it")
