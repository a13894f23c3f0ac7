"""Million's agent (issue 35; yaoxt3/MILLION vmpo/compressive_transformer.py): the gated
transformer over a stream of tokens, a Gaussian policy head and a per-task PopArt value.

The stream of one env: its instruction's words (GloVe vectors, cfohlr.tasks.million_language),
then one observation token per agent step, and the words again after a failed rollout. An
observation token is [obs, instruction phase (0: the agent reads it after the words), step in
the rollout / H, rollout success so far] padded to `in_dim` with U(-1, 1) noise
(language_meta_world.py `get_full_observation`). The agent acts after each observation token,
never after a word (declared deviation: the reference samples an action at every word too and
ignores it). It never sees the reward.

Heads as the reference's: policy MLP [256] -> 2 A, mean tanh, std softplus (both read the
transformer's output, so the std depends on the state); value MLP [256] -> per-task PopArt.

Shapes: B envs, N windows, W tokens of a window, A = act_dim, d = transformer dim.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cfohlr.models.gated_transformer import ActingState, GatedTransformer, TransformerShape
from cfohlr.models.normalization import PopArt

HEAD_HIDDEN = 256
"""Width of the policy's and the value's hidden layer (MILLION: MlpModel hidden_sizes [256])."""
OBS_FLAGS = 3
"""Entries an observation token adds to the observation: phase, time in rollout, success."""
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class MillionAgent(nn.Module):
    """Transformer, policy head and PopArt value head; acts one token at a time."""

    def __init__(self, obs_dim: int, act_dim: int, n_tasks: int,
                 shape: TransformerShape | None = None) -> None:
        super().__init__()
        self.shape = shape or TransformerShape()
        if obs_dim + OBS_FLAGS > self.shape.in_dim:
            raise ValueError(f"an observation of {obs_dim} values and {OBS_FLAGS} flags does not "
                             f"fit a token of {self.shape.in_dim}")
        self.obs_dim, self.act_dim, self.n_tasks = obs_dim, act_dim, n_tasks
        self.transformer = GatedTransformer(self.shape)
        d = self.shape.dim
        self.pi_head = nn.Sequential(nn.Linear(d, HEAD_HIDDEN), nn.ReLU(),
                                     nn.Linear(HEAD_HIDDEN, 2 * act_dim))
        self.value_trunk = nn.Sequential(nn.Linear(d, HEAD_HIDDEN), nn.ReLU())
        self.value_head = PopArt(HEAD_HIDDEN, n_tasks)

    # ------------------------------------------------------------------ tokens
    def observation_token(self, obs: Tensor, t_frac: Tensor, success: Tensor,
                          generator: torch.Generator | None = None) -> Tensor:
        """obs (B, obs_dim), t_frac (B,) step in the rollout / H, success (B,) 0/1 so far ->
        tokens (B, in_dim): [obs, 0, t_frac, success, U(-1, 1) noise]."""
        B = obs.shape[0]
        flags = torch.stack([torch.zeros_like(t_frac), t_frac, success.to(t_frac)], dim=-1)
        pad = self.shape.in_dim - self.obs_dim - OBS_FLAGS
        noise = torch.rand(B, pad, generator=generator, dtype=obs.dtype) * 2 - 1
        return torch.cat([obs, flags.to(obs), noise.to(obs.device)], dim=-1)

    # ------------------------------------------------------------------ acting
    def initial_state(self, B: int) -> ActingState:
        return self.transformer.initial_state(B)

    def read(self, tokens: Tensor, state: ActingState) -> tuple[Tensor, ActingState]:
        """One token per env (B, in_dim) -> the transformer's output (B, d) and the new state."""
        return self.transformer.step(tokens, state)

    def policy(self, out: Tensor) -> tuple[Tensor, Tensor]:
        """Transformer outputs (..., d) -> the policy's mean (..., A) in [-1, 1] and std (..., A)."""
        mean, std = self.pi_head(out).chunk(2, dim=-1)
        return torch.tanh(mean), F.softplus(std)

    def value(self, out: Tensor, task: Tensor) -> tuple[Tensor, Tensor]:
        """Outputs (N, d), task (N,) long -> (value (N,), PopArt-normalised value (N,))."""
        return self.value_head(self.value_trunk(out), task)

    @torch.no_grad()
    def act(self, out: Tensor, deterministic: bool = False, noise: Tensor | None = None
            ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Outputs (B, d) -> (action (B, A) unclipped, logp (B,), mean (B, A), std (B, A));
        noise (B, A): the standard-normal draw to use (default: torch's RNG)."""
        mean, std = self.policy(out)
        if deterministic:
            action = mean
        else:
            action = mean + std * (torch.randn_like(mean) if noise is None else noise.to(mean))
        return action, log_prob(action, mean, std), mean, std

    # ------------------------------------------------------------------ training
    def evaluate_windows(self, tokens: Tensor, memory: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Windows of tokens (N, W, in_dim) from their memory snapshots (L, N, W, d) ->
        outputs (N, W, d), and the policy's mean and std (N, W, A)."""
        out, _ = self.transformer(tokens, memory)
        mean, std = self.policy(out)
        return out, mean, std


def log_prob(action: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """log N(action; mean, diag(std^2)) summed over the last dim: (..., A) -> (...)."""
    z = (action - mean) / std
    return (-0.5 * z.pow(2) - torch.log(std) - _HALF_LOG_2PI).sum(-1)
