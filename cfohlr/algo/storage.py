"""What one training iteration collects: B meta-episodes of T = n_roll * H steps each."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class MetaEpisodeStorage:
    """Preallocated (T, B, ...) tensors of one iteration, filled step by step by the trainer's
    on_step hook of the acting loop (cfohlr.rollout.run_batch).

    `policy_obs` is the normalised observation the policy acted on; `prev_obs`/`next_obs` are the
    raw observations the task encoder and decoders see. `feats` are the detached latent features
    the policy saw, so the PPO update never re-runs (or differentiates) the encoder.
    """

    policy_obs: torch.Tensor  # (T, B, obs_dim)
    prev_obs: torch.Tensor  # (T, B, obs_dim)
    next_obs: torch.Tensor  # (T, B, obs_dim)
    actions: torch.Tensor  # (T, B, act_dim) unclipped samples (for log-probs)
    env_actions: torch.Tensor  # (T, B, act_dim) clipped to [-1, 1] (what the env received)
    logps: torch.Tensor  # (T, B)
    values: torch.Tensor  # (T, B)
    rewards: torch.Tensor  # (T, B) raw rewards the agent got: the env's, or the decoder's on virtual rows
    env_rewards: torch.Tensor  # (T, B) raw env rewards (metrics; equal to rewards on real rows)
    successes: torch.Tensor  # (T, B)
    rollout_done: torch.Tensor  # (T, B)
    feats: torch.Tensor  # (T, B, F)
    step: int = 0

    @classmethod
    def empty(cls, T: int, B: int, obs_dim: int, act_dim: int, feat_dim: int) -> MetaEpisodeStorage:
        z = torch.zeros
        return cls(
            policy_obs=z(T, B, obs_dim), prev_obs=z(T, B, obs_dim), next_obs=z(T, B, obs_dim),
            actions=z(T, B, act_dim), env_actions=z(T, B, act_dim), logps=z(T, B), values=z(T, B),
            rewards=z(T, B), env_rewards=z(T, B), successes=z(T, B), rollout_done=z(T, B),
            feats=z(T, B, feat_dim),
        )

    def insert(self, **tensors: torch.Tensor) -> None:
        """Write every named (B, ...) tensor at the current step, then advance."""
        for name, value in tensors.items():
            getattr(self, name)[self.step] = value
        self.step += 1

    @property
    def full(self) -> bool:
        return self.step == self.rewards.shape[0]
