"""Task encoder q_phi: (s_{t+1}, a_t, r_{t+1}) embeddings -> GRU -> q(y | h) and q(z | h, y).

The GRU memory spans the whole meta-episode (all n_roll rollouts; it is never reset at a rollout
boundary), so h_t summarises every transition seen on the task so far. h_0 = 0 is the belief before
any transition (the prior of the meta-episode).

Shapes: H = gru_hidden, K = n_components (K_y), L = latent_dim, F = feat_dim.
With K = 1 (VariBAD) q(y | h) is the constant 1 and there is no y head.

Latent feature the policy sees (`features`), F wide:
    [m (L), log v (L)]              if K = 1  (F = 2L: VariBAD's mean and log-variance)
    [m (L), log v (L), q(y|h) (K)]  if K > 1  (F = 2L + K)
where m and v are the moment-matched mean and variance of the mixture posterior
q(z | h) = sum_k q(y=k | h) N(mu_k, sigma_k^2).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cfohlr.config import ModelConfig


class Posterior(NamedTuple):
    """q(y | h) and q(z | h, y) at some hidden states (leading dims `...`)."""

    logits: Tensor  # (..., K) of q(y | h); zeros (..., 1) when K = 1
    mean: Tensor    # (..., K, L) of q(z | h, y = k)
    logvar: Tensor  # (..., K, L)

    @property
    def probs(self) -> Tensor:
        """q(y | h): (..., K)."""
        return torch.softmax(self.logits, dim=-1)


def mixture_moments(probs: Tensor, mean: Tensor, logvar: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and log-variance of sum_k probs_k N(mean_k, exp(logvar_k)), per latent dim.

    probs (..., K), mean (..., K, L), logvar (..., K, L) -> (mean (..., L), logvar (..., L)).
    The variance is sum_k p_k (var_k + (mean_k - m)^2), never negative, unlike
    E[z^2] - m^2 computed in floats.
    """
    p = probs.unsqueeze(-2)                                   # (..., 1, K): sums as matmuls
    m = p @ mean                                              # (..., 1, L)
    d = mean - m
    var = p @ torch.addcmul(logvar.exp(), d, d)
    return m.squeeze(-2), torch.log(var).squeeze(-2)


class TaskEncoder(nn.Module):
    """Recurrent inference network of the task VAE (VariBAD encoder with a GMVAE head, as SDVT)."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: ModelConfig, n_components: int) -> None:
        super().__init__()
        if n_components < 1:
            raise ValueError(f"n_components must be >= 1, got {n_components}")
        self.n_components = n_components
        self.latent_dim = cfg.latent_dim
        self.hidden_dim = cfg.gru_hidden
        self.state_embed = nn.Linear(obs_dim, cfg.state_embed_dim)
        self.action_embed = nn.Linear(act_dim, cfg.action_embed_dim)
        self.reward_embed = nn.Linear(1, cfg.reward_embed_dim)
        in_dim = cfg.state_embed_dim + cfg.action_embed_dim + cfg.reward_embed_dim
        # The sequence path (nn.GRU) and the acting path (torch.gru_cell) use these same weights;
        # there is no separate GRUCell module, so nothing is duplicated in the state_dict.
        self.gru = nn.GRU(in_dim, cfg.gru_hidden)
        # One Linear for all heads (fewer small matmuls on the acting path): the first 2 K L
        # outputs are q(z | h, y = k), one mean and log-variance per component, then K logits of
        # q(y | h) when K > 1.
        self._n_z = 2 * n_components * cfg.latent_dim
        self.head = nn.Linear(cfg.gru_hidden, self._n_z + (n_components if n_components > 1 else 0))
        self.feat_dim = 2 * cfg.latent_dim + (n_components if n_components > 1 else 0)

    def initial_hidden(self, batch: int) -> Tensor:
        """h_0 = 0: (batch, H)."""
        return self.head.weight.new_zeros(batch, self.hidden_dim)

    def embed(self, next_obs: Tensor, action: Tensor, reward: Tensor) -> Tensor:
        """GRU input of transitions: next_obs (..., obs_dim) raw, action (..., act_dim), reward
        (..., 1) raw -> (..., E)."""
        s, a, r = self.state_embed, self.action_embed, self.reward_embed
        return torch.cat([torch.relu(F.linear(next_obs, s.weight, s.bias)),
                          torch.relu(F.linear(action, a.weight, a.bias)),
                          torch.relu(F.linear(reward, r.weight, r.bias))], dim=-1)

    def step(self, next_obs: Tensor, action: Tensor, reward: Tensor, hidden: Tensor) -> Tensor:
        """One transition: next_obs (B, obs_dim), action (B, act_dim), reward (B, 1), hidden (B, H)
        -> hidden (B, H)."""
        g = self.gru
        return torch.gru_cell(self.embed(next_obs, action, reward), hidden,
                              g.weight_ih_l0, g.weight_hh_l0, g.bias_ih_l0, g.bias_hh_l0)

    def sequence(self, next_obs: Tensor, action: Tensor, reward: Tensor,
                 hidden: Tensor | None = None, detach_every: int = 0) -> Tensor:
        """Whole meta-episodes: next_obs (T, B, obs_dim), action (T, B, act_dim), reward (T, B, 1),
        hidden (B, H) or None for h_0 = 0 -> hiddens (T + 1, B, H), row 0 the initial hidden.

        detach_every = N > 0: truncated backpropagation through time (VariBAD's tbptt_stepsize):
        the GRU runs in chunks of N transitions and the hidden state handed from one chunk to the
        next is detached, so gradients reach at most N - 1 transitions back. The values are
        those of the untruncated pass (to float rounding); 0 = one pass, full backpropagation."""
        if hidden is None:
            hidden = self.initial_hidden(next_obs.shape[1])
        x = self.embed(next_obs, action, reward)
        if detach_every <= 0 or detach_every >= x.shape[0]:
            out, _ = self.gru(x, hidden.unsqueeze(0))
        else:
            chunks, h = [], hidden.unsqueeze(0)
            for lo in range(0, x.shape[0], detach_every):
                piece, h = self.gru(x[lo:lo + detach_every], h)
                chunks.append(piece)
                h = h.detach()
            out = torch.cat(chunks, dim=0)
        return torch.cat([hidden.unsqueeze(0), out], dim=0)

    def posterior(self, hidden: Tensor) -> Posterior:
        """hidden (..., H) -> Posterior with logits (..., K), mean and logvar (..., K, L)."""
        lead = hidden.shape[:-1]
        out = F.linear(hidden, self.head.weight, self.head.bias)
        zp = out[..., : self._n_z].unflatten(-1, (self.n_components, 2, self.latent_dim))
        if self.n_components == 1:
            logits = hidden.new_zeros(*lead, 1)
        else:
            logits = out[..., self._n_z:]
        return Posterior(logits, zp[..., 0, :], zp[..., 1, :])

    def moments(self, post: Posterior) -> tuple[Tensor, Tensor]:
        """Moment-matched (mean (..., L), logvar (..., L)) of the mixture posterior q(z | h)."""
        if self.n_components == 1:
            return post.mean[..., 0, :], post.logvar[..., 0, :]
        return mixture_moments(post.probs, post.mean, post.logvar)

    def features(self, post: Posterior) -> Tensor:
        """The policy's latent feature (..., F); layout in the module docstring."""
        if self.n_components == 1:
            return torch.cat([post.mean[..., 0, :], post.logvar[..., 0, :]], dim=-1)
        probs = post.probs
        m, logvar = mixture_moments(probs, post.mean, post.logvar)
        return torch.cat([m, logvar, probs], dim=-1)

    def sample(self, post: Posterior) -> Tensor:
        """Reparameterised z ~ q(z | h) (..., L); `sample_with_y` without its y."""
        return self.sample_with_y(post)[0]

    def sample_with_y(self, post: Posterior) -> tuple[Tensor, Tensor]:
        """Reparameterised z ~ q(z | h) (..., L) and the y it was drawn under (..., K).

        K > 1: y is drawn with the straight-through Gumbel-softmax (one-hot forward, softmax
        gradient; temperature 1), so the reconstruction also trains q(y | h); then
        z = mu_y + sigma_y * eps. K = 1: y is the constant 1.
        """
        eps = torch.randn_like(post.mean[..., 0, :])
        if self.n_components == 1:
            z = post.mean[..., 0, :] + torch.exp(0.5 * post.logvar[..., 0, :]) * eps
            return z, torch.ones_like(post.logits)
        y = F.gumbel_softmax(post.logits, tau=1.0, hard=True)                 # (..., K)
        return self.sample_at(post, y, eps), y

    @staticmethod
    def sample_at(post: Posterior, w: Tensor, eps: Tensor) -> Tensor:
        """z = sum_k w_k mu_k + (sum_k w_k sigma_k) eps: post with mean, logvar (..., K, L), w
        (..., K) mixture weights (one-hot: exactly component k), eps (..., L) -> (..., L). For a
        mixed w this interpolates the components' moments linearly (SDVT's virtual latent
        q(z | h, y = w) is an MLP of [h, w]; docs/method.md)."""
        w = w.unsqueeze(-1)                                                   # (..., K, 1)
        mean = (w * post.mean).sum(-2)
        std = (w * torch.exp(0.5 * post.logvar)).sum(-2)
        return mean + std * eps
