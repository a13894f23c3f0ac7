"""Generative side of the task VAE: the mixture prior p(z | y) and the transition decoders
p(r_{t+1} | s_t, a_t, z), p(s_{t+1} | s_t, a_t, z), plus the closed-form KL terms of the ELBO.

Shapes: L = latent_dim, K = n_components (K_y), leading dims `...` are free (e.g. (M, B) for M
sampled latent time steps of B meta-episodes).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cfohlr.config import ModelConfig, VAEConfig

_ACTIVATIONS = {"tanh": torch.tanh, "relu": torch.relu}


class MLP(nn.Module):
    """Linear layers with `activation` ("tanh" or "relu") between them, none after the last;
    PyTorch default init. Runs the layers functionally: on the acting hot path (batches of ~10)
    the per-module call overhead is as large as the matmuls."""

    def __init__(self, in_dim: int, hidden: Sequence[int], out_dim: int,
                 activation: str = "tanh") -> None:
        super().__init__()
        widths = [in_dim, *hidden, out_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(widths))
        self.activation = activation
        self._act = _ACTIVATIONS[activation]

    def forward(self, x: Tensor) -> Tensor:
        """x (..., in_dim) -> (..., out_dim)."""
        n = len(self.layers)
        for i, layer in enumerate(self.layers):
            x = F.linear(x, layer.weight, layer.bias)
            if i < n - 1:
                x = self._act(x)
        return x


def gaussian_kl(mean_q: Tensor, logvar_q: Tensor, mean_p: Tensor, logvar_p: Tensor) -> Tensor:
    """KL(N(mean_q, exp(logvar_q)) || N(mean_p, exp(logvar_p))) of diagonal Gaussians, summed
    over the last dim: (..., L) -> (...). Arguments broadcast."""
    return 0.5 * (logvar_p - logvar_q
                  + (logvar_q.exp() + (mean_q - mean_p).pow(2)) * torch.exp(-logvar_p)
                  - 1.0).sum(-1)


def categorical_kl_uniform(logits: Tensor) -> Tensor:
    """KL(Cat(softmax(logits)) || Uniform(K)) = log K - H(q): (..., K) -> (...), in nats."""
    log_q = torch.log_softmax(logits, dim=-1)
    return (log_q.exp() * log_q).sum(-1) + math.log(logits.shape[-1])


class MixturePrior(nn.Module):
    """p(z | y = k) = N(mean_k, exp(logvar_k)), one learned Gaussian per mixture component.

    With K = 1 there is nothing to learn: the prior is the standard normal N(0, I) (VariBAD), so
    the module has no parameters and `params()` returns zeros.
    """

    def __init__(self, n_components: int, latent_dim: int) -> None:
        super().__init__()
        if n_components < 1:
            raise ValueError(f"n_components must be >= 1, got {n_components}")
        self.n_components = n_components
        self.latent_dim = latent_dim
        if n_components > 1:
            # Random means break the symmetry between components (all-zero means would make every
            # component identical and q(y|h) would get no signal to specialise).
            self.mean = nn.Parameter(torch.randn(n_components, latent_dim))
            self.logvar = nn.Parameter(torch.zeros(n_components, latent_dim))
        else:
            self.mean = None
            self.logvar = None

    def params(self) -> tuple[Tensor, Tensor]:
        """(mean (K, L), logvar (K, L)) of the components (zeros for the K = 1 standard normal)."""
        if self.mean is None:
            zeros = torch.zeros(1, self.latent_dim)
            return zeros, zeros
        return self.mean, self.logvar

    def kl(self, mean_q: Tensor, logvar_q: Tensor) -> Tensor:
        """KL(q(z | h, y=k) || p(z | y=k)) per component: (..., K, L) -> (..., K)."""
        if self.mean is None:
            zeros = torch.zeros_like(mean_q)
            return gaussian_kl(mean_q, logvar_q, zeros, zeros)
        return gaussian_kl(mean_q, logvar_q, self.mean, self.logvar)


class TransitionDecoder(nn.Module):
    """p(x | s_t, a_t, z) for x = r_{t+1} (out_dim 1) or s_{t+1} (out_dim obs_dim): a Gaussian of
    fixed unit variance, so its negative log-likelihood is a squared error.

    Input: [z, relu(E_s s_t), relu(E_a a_t)] -> MLP (ReLU) -> x; with next_state (the reward
    decoder of VariBAD and SDVT, vae.decoder_next_state) also relu(E_s s_{t+1}), through the same
    state embedding E_s: [z, e_s(s_t), e_a(a_t), e_s(s_{t+1})]. The first layer is split into a z
    part and a transition part so that `decode_pairs` can decode many (latent, transition) pairs
    without materialising their concatenation. `dropout` (SDVT's dropout_rate, on the non-latent
    embeddings) acts in training mode only; with it on, the embeddings are gathered per pair so
    that every (latent, transition) pair draws its own mask, as in SDVT's expanded batches.
    """

    def __init__(self, latent_dim: int, obs_dim: int, act_dim: int, out_dim: int,
                 hidden: Sequence[int], state_embed_dim: int, action_embed_dim: int,
                 next_state: bool = False) -> None:
        super().__init__()
        if not hidden:
            raise ValueError("decoder_hidden must have at least one layer")
        self.state_embed = nn.Linear(obs_dim, state_embed_dim)
        self.action_embed = nn.Linear(act_dim, action_embed_dim)
        self.next_state = next_state
        in_dim = latent_dim + state_embed_dim + action_embed_dim
        if next_state:
            in_dim += state_embed_dim
        # One Linear over the concatenation [z, e_s, e_a(, e_s')], applied as two matmuls.
        self.first = nn.Linear(in_dim, hidden[0])
        self.latent_dim = latent_dim
        self.rest = MLP(hidden[0], hidden[1:], out_dim, activation="relu")

    def _embeddings(self, obs: Tensor, action: Tensor, next_obs: Tensor | None) -> Tensor:
        """(..., E): the non-latent inputs [e_s(s_t), e_a(a_t)(, e_s(s_{t+1}))]."""
        parts = [torch.relu(self.state_embed(obs)), torch.relu(self.action_embed(action))]
        if self.next_state:
            if next_obs is None:
                raise ValueError("this decoder reads s_{t+1} (next_state=True): pass next_obs")
            parts.append(torch.relu(self.state_embed(next_obs)))
        return torch.cat(parts, -1)

    def _project(self, e: Tensor) -> Tensor:
        return F.linear(e, self.first.weight[:, self.latent_dim:], self.first.bias)

    def _transition_part(self, obs: Tensor, action: Tensor, next_obs: Tensor | None = None
                         ) -> Tensor:
        return self._project(self._embeddings(obs, action, next_obs))

    def _latent_part(self, z: Tensor) -> Tensor:
        return F.linear(z, self.first.weight[:, : self.latent_dim])

    def _dropping(self, dropout: float) -> bool:
        return dropout > 0.0 and self.training

    def forward(self, z: Tensor, obs: Tensor, action: Tensor, next_obs: Tensor | None = None,
                dropout: float = 0.0) -> Tensor:
        """z (..., L), obs (..., obs_dim) raw state, action (..., act_dim), next_obs
        (..., obs_dim) raw s_{t+1} (needed with next_state) -> prediction (..., out). dropout:
        probability of zeroing each non-latent embedding unit (training mode only)."""
        e = self._embeddings(obs, action, next_obs)
        if self._dropping(dropout):
            e = F.dropout(e, dropout, training=True)
        return self.rest(torch.relu(self._latent_part(z) + self._project(e)))

    def decode_pairs(self, z: Tensor, obs: Tensor, action: Tensor, idx: Tensor,
                     next_obs: Tensor | None = None, dropout: float = 0.0) -> Tensor:
        """Decode transitions idx[m] of every meta-episode from latent z[m].

        z (M, B, L), obs (T, B, obs_dim), action (T, B, act_dim), idx (M, D) long in [0, T),
        next_obs (T, B, obs_dim) (needed with next_state) -> prediction (M, D, B, out). Without
        dropout the transition part is computed once per step and gathered; with dropout (training
        mode) the embeddings are gathered to (M, D, B, E) and every pair gets its own mask.
        """
        if self._dropping(dropout):
            e = F.dropout(self._embeddings(obs, action, next_obs)[idx], dropout, training=True)
            pre = self._project(e) + self._latent_part(z).unsqueeze(1)    # (M, D, B, H0)
        else:
            u = self._transition_part(obs, action, next_obs)              # (T, B, H0)
            pre = u[idx] + self._latent_part(z).unsqueeze(1)               # (M, D, B, H0)
        return self.rest(torch.relu(pre))


def build_reward_decoder(model: ModelConfig, vae: VAEConfig, obs_dim: int, act_dim: int,
                         next_state: bool | None = None, latent_in: int | None = None
                         ) -> TransitionDecoder:
    """The reward decoder p(r_{t+1} | ...) a config asks for: reads s_{t+1} when next_state
    (default vae.decoder_next_state; VariBAD / SDVT), else (s_t, a_t) only. latent_in: the width
    of its latent input (default latent_dim; the GRU's width behind SDVT's dispersion layer)."""
    return TransitionDecoder(latent_in or model.latent_dim, obs_dim, act_dim, 1,
                             model.decoder_hidden, model.state_embed_dim, model.action_embed_dim,
                             next_state=vae.decoder_next_state if next_state is None else next_state)


DISPERSION_HIDDEN: tuple[int, ...] = (256, 256)
"""SDVT's dispersion layer z -> 256 -> 256 -> h_hat (decoder_mixture_ext.py ext1-ext3)."""


def build_dispersion(latent_dim: int, gru_hidden: int) -> MLP:
    """SDVT's dispersion layer: z (..., L) -> h_hat (..., H), ReLU between its layers. h_hat
    replaces z as the reward decoder's latent input and is trained towards the encoder's
    (detached) GRU state, so that decoding from a virtual z lands among real task beliefs."""
    return MLP(latent_dim, DISPERSION_HIDDEN, gru_hidden, activation="relu")
