"""The belief as the policy reads it, SDVT's way (models/policy.py there): each part of the
belief features, the posterior's [mean, log-variance] and, with K_y > 1, the mixture weights
q(y | h), goes through its own Linear + tanh of width `model.belief_embed_dim`, and the parts
are concatenated. The policy and the critic share it, so both losses train it (as in SDVT,
where one embedded input feeds the actor and the critic layers)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class BeliefEmbedding(nn.Module):
    """feat (..., 2 L [+ K]) -> (..., width * parts), parts = 1 (K = 1) or 2 (K > 1)."""

    def __init__(self, latent_dim: int, n_components: int, width: int) -> None:
        super().__init__()
        self.split = 2 * latent_dim
        self.latent = nn.Linear(2 * latent_dim, width)
        self.probs = nn.Linear(n_components, width) if n_components > 1 else None
        self.out_dim = self.out_width(n_components, width)

    @staticmethod
    def out_width(n_components: int, width: int) -> int:
        """The embedded belief's width: one `width` per part (2 parts when K_y > 1)."""
        return width * (2 if n_components > 1 else 1)

    def forward(self, feat: Tensor) -> Tensor:
        """feat (..., F) in the layout of TaskEncoder.features -> (..., out_dim)."""
        latent = torch.tanh(F.linear(feat[..., : self.split], self.latent.weight,
                                     self.latent.bias))
        if self.probs is None:
            return latent
        probs = torch.tanh(F.linear(feat[..., self.split:], self.probs.weight, self.probs.bias))
        return torch.cat([latent, probs], dim=-1)
