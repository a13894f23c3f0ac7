"""A meta-episode: n_roll rollouts of H steps on one task (the encoder's memory spans them all).

MetaEpisodeStats turns the sampler's StepResults into per-rollout returns and success; the one
acting loop (cfohlr.rollout) feeds it, for agents and scripted policies alike.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from cfohlr.tasks.sampler import StepResult


class MetaEpisodeStats:
    """Per-rollout returns and success of B meta-episodes run in lock-step.

    success[b, k] is 1 if info["success"] was set at any step of rollout k (Meta-World's
    criterion); returns[b, k] is the sum of the raw rewards of rollout k.
    """

    def __init__(self, n_envs: int, n_roll: int) -> None:
        self.n_envs = n_envs
        self.n_roll = n_roll
        self.returns = np.zeros((n_envs, n_roll), np.float64)
        """(B, n_roll) float64: undiscounted return of each rollout."""
        self.success = np.zeros((n_envs, n_roll), np.float32)
        """(B, n_roll) float32: 1.0 where the rollout succeeded at some step."""
        self.steps = 0
        """Steps consumed so far."""
        self.done = False
        """The meta-episode has ended (a StepResult with meta_done arrived)."""

    def add(self, result: StepResult) -> None:
        """Consume one StepResult (reward and success of shape (B,))."""
        if self.done:
            raise RuntimeError("this meta-episode has ended; start a new MetaEpisodeStats")
        k = result.rollout_index
        if not 0 <= k < self.n_roll:
            raise ValueError(f"rollout_index {k} out of range for n_roll={self.n_roll}")
        self.returns[:, k] += result.reward
        np.maximum(self.success[:, k], result.success, out=self.success[:, k])
        self.steps += 1
        self.done = bool(np.all(result.meta_done))

    @property
    def max_success(self) -> np.ndarray:
        """(B,) float32: success in any rollout (the paper's "maximum success")."""
        return self.success.max(axis=1)
