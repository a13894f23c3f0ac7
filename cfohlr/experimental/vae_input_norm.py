"""Standardised VAE inputs: the task encoder and the decoders see observations (per column) and
rewards standardised by fixed statistics of the run's first iteration.

Not the paper's, VariBAD's or SDVT's (they feed raw states and rewards). Why a lever: Meta-World
positions vary by centimetres while rewards vary by units, and on fixed ML1 reach data of a
scripted explorer the VAE reads the held-out goal out of its belief at the end of rollout 1 to
3.2 cm after 500 updates with standardised inputs, against 7.4 cm on raw inputs
(docs/vae_offline.md, "What bounds it"). An online run of an earlier version (`vae.norm_obs`,
running statistics, the shipped VAE settings) fitted the reward better without a better policy
(docs/notebook/2026-12-14-s04-oracle-and-observation.md).

The statistics are fitted once, on the first iteration's collected meta-episodes before its VAE
update, and then frozen, so the belief's inputs never drift; they travel in the agent's
state_dict (buffers), so evaluation, the workbench and --resume use the same. The first
iteration acts with identity statistics (its encoder is untrained anyway).

Hooks: `build` (the agent's `InputNorm` when on), whose `obs` / `reward` the agent's
encoder_step / encode_sequence and the VAE update apply, and `InputNorm.fit_once`, called by the
trainer with each iteration's collected data (a no-op once fitted).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

NAME = "vae_input_norm"

STD_FLOOR = 1e-3
"""Columns (or rewards) whose std is below this are only centred: a constant column (the hidden
goal's zeros, an object that never moves) must not be blown up by 1 / std."""


@dataclass(frozen=True)
class Settings:
    """Standardise the VAE's observations and rewards by the first iteration's statistics."""

    enabled: bool = False
    """The task encoder and decoders see (x - mean) / std of observations (per column) and
    rewards, with statistics fitted on the first iteration's meta-episodes and then frozen;
    False = raw inputs (the paper, VariBAD, SDVT)."""


LEGACY: dict[str, str] = {}
CHANGEABLE_ON_RESUME = False
"""It changes what the encoder was trained on: a resumed run keeps it as it was."""


class InputNorm(nn.Module):
    """Fixed standardisation of the VAE's inputs: buffers obs_mean, obs_std (obs_dim,),
    reward_mean, reward_std (1,), and fitted (1,) (1 once `fit_once` ran)."""

    def __init__(self, obs_dim: int) -> None:
        super().__init__()
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.register_buffer("reward_mean", torch.zeros(1))
        self.register_buffer("reward_std", torch.ones(1))
        self.register_buffer("fitted", torch.zeros(1))

    @torch.no_grad()
    def fit_once(self, next_obs: Tensor, rewards: Tensor) -> bool:
        """Fit the statistics on next_obs (..., obs_dim) and rewards (...) raw, unless already
        fitted -> whether it fitted now."""
        if bool(self.fitted.item()):
            return False
        obs = next_obs.reshape(-1, next_obs.shape[-1]).double()
        r = rewards.reshape(-1).double()
        std = obs.std(0)
        self.obs_mean.copy_(obs.mean(0))
        self.obs_std.copy_(torch.where(std > STD_FLOOR, std, torch.ones_like(std)))
        self.reward_mean.fill_(float(r.mean()))
        r_std = float(r.std()) if r.numel() > 1 else 1.0
        self.reward_std.fill_(r_std if r_std > STD_FLOOR else 1.0)
        self.fitted.fill_(1.0)
        return True

    def obs(self, x: Tensor) -> Tensor:
        """Observations (..., obs_dim) raw -> standardised."""
        return (x - self.obs_mean) / self.obs_std

    def reward(self, r: Tensor) -> Tensor:
        """Rewards (..., 1) raw -> standardised."""
        return (r - self.reward_mean) / self.reward_std


def build(settings: Settings, obs_dim: int) -> InputNorm | None:
    """The agent's InputNorm when the lever is on, else None."""
    return InputNorm(obs_dim) if settings.enabled else None


def label(settings: Settings) -> str | None:
    return "VAE inputs standardised" if settings.enabled else None


def card(settings: Settings) -> tuple[str, str] | None:
    if not settings.enabled:
        return None
    return ("VAE inputs", "observations and rewards standardised by the first iteration's "
            "statistics before the task encoder and decoders (`--experimental.vae-input-norm."
            "enabled`); the paper feeds them raw")
