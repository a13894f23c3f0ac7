"""V-MPO (Song et al. 2020) as Million's reference trains its agent (yaoxt3/MILLION,
learning_to_be_taught/vmpo/v_mpo.py `loss` and `continuous_actions_loss`, multitask_vmpo.py,
popart_normalization.py), for the million variant (issue 35).

Per batch of N valid steps with advantages A (clamped to +-40, as the reference does):
- the top half of the advantages, by value, is kept (`top_half_mask`);
- psi = softmax(A_top / eta) over it; the policy loss is -sum_top psi * log pi(a | s);
- the temperature's loss L_eta = eta * eps_eta + eta * (logsumexp(A_top / eta) - log(N / 2));
- the KL from the old to the new policy is split into its mean part and its covariance part, each
  with its own Lagrange multiplier: alpha * (eps - KL.detach()) + alpha.detach() * KL, averaged;
- the value loss is 0.5 (V - R)^2 averaged, R and V PopArt-normalised per task
  (cfohlr.models.normalization.PopArt).
The multipliers are clamped at >= 1e-8 after every step (`Multipliers.clamp_`).

Shapes: N steps, A action dims, K tasks, F the value head's input width.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

import torch
from torch import Tensor, nn

from cfohlr.algo.token_windows import Windows, window_returns
from cfohlr.models.million import MillionAgent, log_prob

# MILLION's values (experiments/ml10_language_instructions.py and VMPO's defaults).
EPS_ETA = 0.1
"""The temperature's KL bound eps_eta of Million's ML10 script (VMPO's class default: 0.01)."""
EPS_ALPHA_MU = 0.0075
"""The bound on the mean part of the policy KL (VMPO's default)."""
EPS_ALPHA_SIGMA = 1e-5
"""The bound on the covariance part of the policy KL (VMPO's default)."""
INITIAL_ETA, INITIAL_ALPHA_MU, INITIAL_ALPHA_SIGMA = 1.0, 1.0, 1.0
"""The multipliers' starting values (VMPO's defaults)."""
LEARNING_RATE = 1e-4
"""Adam's step size for the agent and the multipliers (Million's ML10 script)."""
GAMMA = 0.99
EPOCHS = 4
"""Passes over an iteration's windows (the reference's replay ratio)."""
MINIBATCH_WINDOWS = 128
"""Windows of W tokens per gradient step (the reference's optimiser batch)."""
ADVANTAGE_CLAMP = 40.0
"""Advantages are clamped to +-40 before exp (the reference: numerical stability)."""
MULTIPLIER_FLOOR = 1e-8
"""Every multiplier is clamped at this floor after each step."""

Covariance = Literal["reference", "gaussian"]


class Multipliers(nn.Module):
    """The Lagrange multipliers eta (temperature), alpha_mu and alpha_sigma, trained by gradient
    descent with the policy (the reference puts them in the same Adam)."""

    def __init__(self) -> None:
        super().__init__()
        self.eta = nn.Parameter(torch.tensor(INITIAL_ETA))
        self.alpha_mu = nn.Parameter(torch.tensor(INITIAL_ALPHA_MU))
        self.alpha_sigma = nn.Parameter(torch.tensor(INITIAL_ALPHA_SIGMA))

    @torch.no_grad()
    def clamp_(self) -> None:
        """Keep every multiplier >= MULTIPLIER_FLOOR (they must stay positive)."""
        for p in (self.eta, self.alpha_mu, self.alpha_sigma):
            p.clamp_(min=MULTIPLIER_FLOOR)


def top_half_mask(advantage: Tensor, valid: Tensor) -> Tensor:
    """(N,) bool: the floor(n_valid / 2) largest advantages among the valid steps (ties broken by
    torch.topk). advantage, valid (N,)."""
    n_top = int(valid.sum()) // 2
    masked = advantage.masked_fill(~valid.bool(), float("-inf"))
    mask = torch.zeros_like(advantage, dtype=torch.bool)
    mask[torch.topk(masked, n_top).indices] = True
    return mask


def policy_kl_parts(mean: Tensor, scale: Tensor, old_mean: Tensor, old_scale: Tensor,
                    covariance: Covariance = "reference") -> tuple[Tensor, Tensor]:
    """The decoupled KL(old || new) of diagonal Gaussians: (mean part (N,), covariance part (N,)).

    mean / old_mean (N, A), scale / old_scale (N, A) the policies' standard deviations. With c the
    diagonal covariance entries, mean part = 0.5 sum (mu - mu_old)^2 / c_old and covariance part =
    0.5 (sum c_old / c - A + sum log c - sum log c_old). covariance "gaussian": c = scale^2, the
    KL of the V-MPO paper; "reference": c = scale, as Million's code has it (its `log_std` field
    holds the softplus std, which it puts on the covariance's diagonal)."""
    c, c_old = (scale, old_scale) if covariance == "reference" else (scale.pow(2), old_scale.pow(2))
    mu_kl = 0.5 * ((mean - old_mean).pow(2) / c_old).sum(-1)
    d = mean.shape[-1]
    sigma_kl = 0.5 * ((c_old / c).sum(-1) - d + torch.log(c).sum(-1) - torch.log(c_old).sum(-1))
    return mu_kl, sigma_kl


@dataclass(frozen=True)
class VMPOTerms:
    """The V-MPO loss's parts (scalars) of one batch; `total` is what is differentiated."""

    policy: Tensor
    temperature: Tensor
    alpha: Tensor
    value: Tensor
    mu_kl: Tensor
    sigma_kl: Tensor

    @property
    def total(self) -> Tensor:
        return self.policy + self.temperature + self.alpha + self.value


def vmpo_loss(log_prob: Tensor, advantage: Tensor, valid: Tensor, multipliers: Multipliers,
              mu_kl: Tensor, sigma_kl: Tensor, value: Tensor, target: Tensor,
              eps_eta: float = EPS_ETA, eps_alpha_mu: float = EPS_ALPHA_MU,
              eps_alpha_sigma: float = EPS_ALPHA_SIGMA) -> VMPOTerms:
    """The reference's V-MPO loss of a batch of N steps.

    log_prob (N,) log pi(a | s) of the taken actions under the new policy; advantage (N,)
    (detached here); valid (N,) bool; mu_kl, sigma_kl (N,) from `policy_kl_parts`; value (N,) the
    (normalised) value prediction, target (N,) its (normalised) return."""
    valid = valid.bool()
    adv = advantage.detach().clamp(-ADVANTAGE_CLAMP, ADVANTAGE_CLAMP)
    top = top_half_mask(adv, valid)
    eta = multipliers.eta
    log_sum = torch.logsumexp(adv[top] / eta, dim=0)
    psi = torch.exp(adv / eta - log_sum) * top                     # 0 outside the top half
    policy = -(psi.detach() * log_prob).sum()
    n_valid = valid.sum().to(adv.dtype)
    temperature = eta * eps_eta + eta * (log_sum - torch.log(0.5 * n_valid))

    def mean(x: Tensor) -> Tensor:
        return x[valid].mean()

    a_mu, a_sigma = multipliers.alpha_mu, multipliers.alpha_sigma
    alpha = (mean(a_mu * (eps_alpha_mu - mu_kl.detach()) + a_mu.detach() * mu_kl)
             + mean(a_sigma * (eps_alpha_sigma - sigma_kl.detach()) + a_sigma.detach() * sigma_kl))
    value_loss = mean(0.5 * (value - target).pow(2))
    return VMPOTerms(policy, temperature, alpha, value_loss, mean(mu_kl), mean(sigma_kl))


def vmpo_update(agent: MillionAgent, windows: Windows, multipliers: Multipliers,
                optimizer: torch.optim.Optimizer, gamma: float = GAMMA, epochs: int = EPOCHS,
                minibatch: int = MINIBATCH_WINDOWS, covariance: Covariance = "reference",
                eps_eta: float = EPS_ETA, eps_alpha_mu: float = EPS_ALPHA_MU,
                eps_alpha_sigma: float = EPS_ALPHA_SIGMA) -> dict[str, float]:
    """Million's learner on one iteration's windows: `epochs` passes over shuffled minibatches
    of windows, each recomputed from its memory snapshot under the current weights; returns
    within each window (`window_returns`, bootstrapped with the value at its last token),
    PopArt updated per minibatch, then the V-MPO loss on the acted steps. The last token of a
    window that does not end its stream only bootstraps. The eps are the KL bounds (Million's by
    default). Returns the mean of each loss term over the gradient steps, and eta's."""
    N, W = windows.reward.shape
    last = torch.arange(W) == W - 1
    sums: dict[str, float] = {}
    n_steps = 0
    for _ in range(epochs):
        for idx in torch.randperm(N).split(minibatch):
            w = windows.rows(idx)
            n = len(idx)
            out, mean, std = agent.evaluate_windows(w.tokens, w.memory)
            task = w.task.repeat_interleave(W)
            flat = out.reshape(n * W, -1)
            value, _ = agent.value(flat, task)
            returns = window_returns(w.reward, w.done, value.view(n, W)[:, -1], gamma).reshape(-1)
            valid = (w.acted & w.real & (w.done | ~last)).reshape(-1)
            if not bool(valid.any()):
                continue
            agent.value_head.update(returns[valid], task[valid])
            _, normalised = agent.value(flat, task)  # the head was rescaled by the update
            target = agent.value_head.normalize(returns, task)
            mean, std = mean.reshape(n * W, -1), std.reshape(n * W, -1)
            mu_kl, sigma_kl = policy_kl_parts(mean, std, w.mean.reshape(n * W, -1),
                                              w.std.reshape(n * W, -1), covariance)
            terms = vmpo_loss(log_prob(w.action.reshape(n * W, -1), mean, std),
                              target - normalised.detach(), valid, multipliers, mu_kl, sigma_kl,
                              normalised, target, eps_eta, eps_alpha_mu, eps_alpha_sigma)
            optimizer.zero_grad(set_to_none=True)
            terms.total.backward()
            optimizer.step()
            multipliers.clamp_()
            for f in fields(terms):
                sums[f.name] = sums.get(f.name, 0.0) + float(getattr(terms, f.name).detach())
            sums["eta"] = sums.get("eta", 0.0) + float(multipliers.eta.detach())
            n_steps += 1
    return {k: v / max(n_steps, 1) for k, v in sums.items()}
