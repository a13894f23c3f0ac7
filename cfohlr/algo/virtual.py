"""Virtual rewards: the policy also trains on tasks the VAE imagines (the sdvt and ldm variants).

In both, the env is stepped for real (states, actions and successes are MuJoCo's), but on the
chosen envs the reward the encoder reads and the policy is trained on comes from the VAE's
reward decoder, clamped to Meta-World's range [0, 10]; only real meta-episodes enter the VAE
buffer. One plan is drawn per iteration; the acting loop calls the plan's reward hook between
the env step and the encoder step (cfohlr.rollout.run_batch, reward_fn).

- **SDVT** (Lee et al. 2023; suyoung-lee/SDVT metalearner_ml10_SDVT.py): a whole iteration is
  virtual with probability p(env steps) (`sdvt_probability`); each env of it draws
  w ~ Dir(alpha), alpha the running mean of q(y | h) over real iterations, once for its
  meta-episode, and its reward is dec(h_hat(z_w), s_{t+1}, a_t, s_t) with
  z_w ~ q(z | h_t, y = w), h_t the encoder's memory of the virtual history so far.
- **LDM** (Lee & Chung 2021; suyoung-lee/LDM metalearner_ldm.py): n_mix of the B envs of every
  iteration are mixture envs. Per mixture env i and latent dimension j, weights
  alpha_ij = beta * Dir(1_n) - (beta - 1) / n over the n normal envs are drawn once per
  iteration; at every step z_mix[i, j] = sum_k alpha_ijk z_k[j], z_k ~ q(z | h_t) of the normal
  envs, and the mixture env's reward is dec(z_mix, s_{t+1}, a_t, s_t).

Shapes: B envs, K mixture components, L latent_dim, n normal envs, n_mix mixture envs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

if TYPE_CHECKING:
    from cfohlr.config import Config
    from cfohlr.models.agent import Agent

SDVT_RATIO_PER_1E8: dict[str, float] = {"ml10": 0.05, "ml45": 0.025}
"""SDVT's virtual_ratio growth per 1e8 frames (args_ml10_SDVT.py, args_ml45_SDVT.py)."""
SDVT_BUDGET: dict[str, float] = {"ml10": 2.5e8, "ml45": 4e8}
"""SDVT's training frames (num_frames), where its schedule ends (0.125 on ML10, 0.1 on ML45)."""
LDM_RATIO = 0.1
"""The share of mixture envs: SDVT's Meta-World LDM config makes 10% of its iterations virtual
(args_ml10_LDM.py virtual_ratio 0.1); here 10% of each iteration's envs are (1 of ML10's 10)."""
REWARD_RANGE = (0.0, 10.0)
"""Virtual rewards are clamped to Meta-World's reward range, as SDVT does (torch.clamp 0, 10)."""


@dataclass(frozen=True)
class VirtualPlan:
    """Which envs of one iteration get virtual rewards, and under which weights."""

    kind: str
    """"sdvt" or "ldm"."""
    mask: np.ndarray
    """(B,) bool: the envs whose rewards come from the decoder."""
    weights: np.ndarray | None
    """sdvt: (B, K) w per env; ldm: (n_mix, L, n) mixing weights of the mixture envs (in the
    order of mask's True rows) over the normal envs; None when no env is virtual."""
    probability: float
    """sdvt: the probability that this iteration was virtual; ldm: the share of mixture envs."""

    @property
    def any(self) -> bool:
        return bool(self.mask.any())


def sdvt_ratio_per_1e8(cfg: Config) -> float:
    """virtual.ratio_per_1e8, None resolved to SDVT's value for the benchmark (ML10's on ml1 and
    smoke)."""
    if cfg.virtual.ratio_per_1e8 is not None:
        return cfg.virtual.ratio_per_1e8
    return SDVT_RATIO_PER_1E8.get(cfg.env.benchmark, SDVT_RATIO_PER_1E8["ml10"])


def sdvt_probability(cfg: Config, env_steps: int) -> float:
    """P(an iteration that starts after env_steps steps is virtual), in [0, 1].

    schedule "sdvt": min(1, ratio + ratio_per_1e8 * env_steps / 1e8) (metalearner_ml10_SDVT.py).
    schedule "budget": ratio + (final - ratio) * env_steps / train.total_env_steps, final = the
    probability SDVT's schedule reaches at the end of SDVT's budget for the benchmark."""
    v = cfg.virtual
    ratio = 0.0 if v.ratio is None else v.ratio
    slope = sdvt_ratio_per_1e8(cfg)
    if v.schedule == "sdvt":
        return float(min(1.0, ratio + slope * env_steps / 1e8))
    budget = SDVT_BUDGET.get(cfg.env.benchmark, SDVT_BUDGET["ml10"])
    final = min(1.0, ratio + slope * budget / 1e8)
    frac = min(1.0, env_steps / max(cfg.train.total_env_steps, 1))
    return float(ratio + (final - ratio) * frac)


def ldm_mixture_count(cfg: Config) -> int:
    """Mixture envs per iteration: round(ratio * n_envs), at least 1 and at most n_envs - 1."""
    ratio = LDM_RATIO if cfg.virtual.ratio is None else cfg.virtual.ratio
    return int(min(cfg.env.n_envs - 1, max(1, round(ratio * cfg.env.n_envs))))


def sdvt_plan(rng: np.random.Generator, p: float, alpha: np.ndarray, n_envs: int,
              allowed: bool = True) -> VirtualPlan:
    """SDVT's plan of one iteration: all envs virtual with probability p (one uniform draw; never
    when not `allowed`, e.g. before the VAE buffer holds a real meta-episode), each with its own
    w ~ Dir(alpha), alpha (K,) the running mean of q(y | h). The draw of w happens only for a
    virtual iteration (so a real one consumes one number of rng)."""
    virtual = bool(rng.random() < p) and allowed
    if not virtual:
        return VirtualPlan("sdvt", np.zeros(n_envs, bool), None, p)
    return VirtualPlan("sdvt", np.ones(n_envs, bool), dirichlet_rows(rng, alpha, n_envs), p)


def dirichlet_rows(rng: np.random.Generator, alpha: np.ndarray, n: int) -> np.ndarray:
    """n draws of Dir(alpha): (n, K) float32. alpha is floored at 1e-3 (a component q(y | h)
    never visits would make numpy's sampler return NaN); a draw that still fails becomes the
    one-hot of alpha's largest entry."""
    a = np.maximum(np.asarray(alpha, np.float64), 1e-3)
    w = rng.dirichlet(a, size=n)
    bad = ~np.isfinite(w).all(1)
    if bad.any():
        w[bad] = np.eye(len(a))[int(np.argmax(a))]
    return w.astype(np.float32)


def ldm_mixing_weights(rng: np.random.Generator, n_mix: int, latent_dim: int, n_normal: int,
                       beta: float) -> np.ndarray:
    """LDM's weights (n_mix, L, n): beta * Dir(1_n) - (beta - 1) / n per mixture env and latent
    dimension. Each row sums to 1; beta > 1 extrapolates beyond the normal envs' latents."""
    d = rng.dirichlet(np.ones(n_normal), size=(n_mix, latent_dim))
    return (beta * d - (beta - 1.0) / n_normal).astype(np.float32)


def ldm_plan(rng: np.random.Generator, n_envs: int, n_mix: int, latent_dim: int, beta: float
             ) -> VirtualPlan:
    """LDM's plan of one iteration: n_mix envs drawn without replacement, and their weights."""
    rows = rng.choice(n_envs, size=n_mix, replace=False)
    mask = np.zeros(n_envs, bool)
    mask[rows] = True
    weights = ldm_mixing_weights(rng, n_mix, latent_dim, n_envs - n_mix, beta)
    return VirtualPlan("ldm", mask, weights, n_mix / n_envs)


def mix_latents(z_normal: Tensor, weights: Tensor) -> Tensor:
    """LDM's mixed latents: z_normal (n, L) the normal envs' samples, weights (n_mix, L, n) ->
    (n_mix, L) with z_mix[i, j] = sum_k weights[i, j, k] * z_normal[k, j]."""
    return torch.einsum("mjk,kj->mj", weights, z_normal)


def decoder_reward(agent: Agent, z: Tensor, obs: Tensor, action: Tensor, next_obs: Tensor,
                   dropout: float) -> Tensor:
    """clamp(dec(z, s_{t+1}, a_t, s_t), 0, 10): z (N, L), obs / next_obs (N, obs_dim) raw,
    action (N, act_dim) -> (N, 1). The decoder's dropout acts as in its training (SDVT never puts
    its decoders in eval mode), i.e. when the agent is in training mode."""
    r = agent.reward_decoder(agent.reward_latent(z), obs, action, next_obs, dropout=dropout)
    return r.clamp(*REWARD_RANGE)


def reward_hook(agent: Agent, plan: VirtualPlan, dropout: float
                ) -> Callable[[Tensor, Tensor, Tensor, Tensor, Tensor], Tensor] | None:
    """The acting loop's reward_fn for a plan (None when no env is virtual): (obs, env_action,
    next_obs, reward (B, 1), hidden (B, H)) -> (B, 1), the env's reward on real rows and the
    decoder's on virtual ones. Draws its latent noise from torch's global RNG."""
    if not plan.any:
        return None
    enc = agent.encoder
    device = agent.log_std.device
    mask = torch.from_numpy(plan.mask).to(device)
    weights = torch.from_numpy(plan.weights).to(device)

    def sdvt(obs: Tensor, action: Tensor, next_obs: Tensor, reward: Tensor, hidden: Tensor
             ) -> Tensor:
        post = enc.posterior(hidden[mask])
        eps = torch.randn(post.mean.shape[0], enc.latent_dim, device=device)
        z = enc.sample_at(post, weights[mask], eps)
        out = reward.clone()
        out[mask] = decoder_reward(agent, z, obs[mask], action[mask], next_obs[mask], dropout)
        return out

    def ldm(obs: Tensor, action: Tensor, next_obs: Tensor, reward: Tensor, hidden: Tensor
            ) -> Tensor:
        z_normal = enc.sample(enc.posterior(hidden[~mask]))                   # (n, L)
        z = mix_latents(z_normal, weights)
        out = reward.clone()
        out[mask] = decoder_reward(agent, z, obs[mask], action[mask], next_obs[mask], dropout)
        return out

    return sdvt if plan.kind == "sdvt" else ldm
