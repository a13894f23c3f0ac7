"""V-MPO (Song et al. 2020) as Million's reference trains its agent (yaoxt3/MILLION,
learning_to_be_taught/vmpo/v_mpo.py `loss` and `continuous_actions_loss`, multitask_vmpo.py,
popart_normalization.py), for the million variant (issue 35).

Per batch of N valid steps with advantages A (clamped to +-40, as the reference does):
- the top half of the advantages, by value, is kept (`top_half_mask`);
- psi = softmax(A_top / eta) over it; the policy loss is -sum_top psi * log pi(a | s);
- the temperature's loss L_eta = eta * eps_eta + eta * (logsumexp(A_top / eta) - log(N / 2));
- the KL from the old to the new policy is split into its mean part and its covariance part, each
  with its own Lagrange multiplier: alpha * (eps - KL.detach()) + alpha.detach() * KL, averaged;
- the value loss is 0.5 (V - R)^2 averaged, R and V PopArt-normalised per task.
The multipliers are clamped at >= 1e-8 after every step (`Multipliers.clamp_`).

Shapes: N steps, A action dims, K tasks, F the value head's input width.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

# MILLION's values (experiments/ml10_language_instructions.py and VMPO's defaults).
EPS_ETA = 0.1
"""The temperature's KL bound eps_eta of Million's ML10 script (VMPO's class default: 0.01)."""
EPS_ALPHA_MU = 0.0075
"""The bound on the mean part of the policy KL (VMPO's default)."""
EPS_ALPHA_SIGMA = 1e-5
"""The bound on the covariance part of the policy KL (VMPO's default)."""
INITIAL_ETA, INITIAL_ALPHA_MU, INITIAL_ALPHA_SIGMA = 1.0, 1.0, 1.0
"""The multipliers' starting values (VMPO's defaults)."""
ADVANTAGE_CLAMP = 40.0
"""Advantages are clamped to +-40 before exp (the reference: numerical stability)."""
MULTIPLIER_FLOOR = 1e-8
"""Every multiplier is clamped at this floor after each step."""
POPART_BETA = 1e-4
"""PopArt's step size for the running mean and std of returns."""
POPART_SIGMA_RANGE = (1e-2, 1e6)
"""PopArt's std of returns is clamped to this range."""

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


class PopArt(nn.Module):
    """A linear value head with per-task PopArt normalisation (van Hasselt et al. 2016; the
    reference's PopArtLayer with one output per task): it predicts normalised values, and each
    update of a task's running mean and std of returns rescales the head so that its
    unnormalised outputs stay as they were."""

    def __init__(self, in_features: int, n_tasks: int) -> None:
        super().__init__()
        self.head = nn.Linear(in_features, n_tasks)
        self.register_buffer("mu", torch.zeros(n_tasks))
        self.register_buffer("sigma", torch.ones(n_tasks))

    def forward(self, x: Tensor, task: Tensor) -> tuple[Tensor, Tensor]:
        """x (N, F), task (N,) long -> (value (N,), normalised value (N,)); the unnormalised
        value carries no gradient (the reference trains the normalised one)."""
        normalised = self.head(x).gather(-1, task.unsqueeze(-1)).squeeze(-1)
        with torch.no_grad():
            value = normalised * self.sigma[task] + self.mu[task]
        return value, normalised

    @torch.no_grad()
    def normalize(self, returns: Tensor, task: Tensor) -> Tensor:
        """(returns - mu_task) / sigma_task: returns, task (N,)."""
        return (returns - self.mu[task]) / self.sigma[task]

    @torch.no_grad()
    def update(self, returns: Tensor, task: Tensor) -> None:
        """Move each task's mu and sigma towards the mean and std of its returns in this batch
        (step POPART_BETA; tasks absent from the batch keep theirs), then rescale the head so
        that its unnormalised outputs are unchanged. returns, task (N,)."""
        old_mu, old_sigma = self.mu.clone(), self.sigma.clone()
        for k in torch.unique(task).tolist():
            r = returns[task == k].double()
            batch_mu = r.mean()
            batch_sigma = torch.sqrt((r.pow(2).mean() - batch_mu ** 2).clamp_min(0.0))
            batch_sigma = batch_sigma.clamp(*POPART_SIGMA_RANGE)
            self.mu[k] = float((1 - POPART_BETA) * self.mu[k] + POPART_BETA * batch_mu)
            self.sigma[k] = float((1 - POPART_BETA) * self.sigma[k] + POPART_BETA * batch_sigma)
        self.head.weight.mul_((old_sigma / self.sigma).unsqueeze(-1))
        self.head.bias.copy_((old_sigma * self.head.bias + old_mu - self.mu) / self.sigma)
