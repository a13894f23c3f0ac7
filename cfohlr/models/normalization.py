"""Running normalisers of observations and rewards, kept as buffers so checkpoints hold them;
Million's per-task PopArt value head."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class RunningMeanStd(nn.Module):
    """Running mean and variance over the leading dimensions (Chan et al. parallel update).

    Statistics are float64 buffers, so they travel in the state_dict / safetensors file.
    """

    def __init__(self, shape: tuple[int, ...] = (), epsilon: float = 1e-4, clip: float = 10.0,
                 min_std: float = 0.0):
        """min_std floors the std used by normalize (columns that barely vary stay near 0
        instead of blowing up a rare change to +-clip)."""
        super().__init__()
        self.min_std = min_std
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(epsilon, dtype=torch.float64))
        self.clip = clip

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """x: (..., *shape); every leading index is one sample (on any device: the statistics
        stay where the module is, e.g. CPU storage folded into a CUDA agent's normaliser)."""
        x = x.reshape(-1, *self.mean.shape).to(self.mean)
        batch_mean, batch_var, n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + n
        self.mean += delta * n / total
        m2 = self.var * self.count + batch_var * n + delta.pow(2) * self.count * n / total
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """(x - mean) / std, clipped to +-clip; same dtype as x."""
        std = torch.sqrt(self.var + 1e-8).clamp_min(self.min_std).to(x.dtype)
        return ((x - self.mean.to(x.dtype)) / std).clamp(-self.clip, self.clip)


class RewardScaler(nn.Module):
    """Scales rewards by the running std of the discounted return (as VariBAD / SB3 VecNormalize).

    The running return is per env and restarts at each meta-episode, so the scale reflects the
    returns the critic has to predict.
    """

    def __init__(self, gamma: float, clip: float = 10.0):
        super().__init__()
        self.ret_rms = RunningMeanStd(())
        self.gamma = gamma
        self.clip = clip

    @torch.no_grad()
    def scale_meta_episode(self, rewards: torch.Tensor, update: bool = True) -> torch.Tensor:
        """rewards: (T, B) raw -> (T, B) scaled; updates the statistics with this meta-episode."""
        returns = torch.zeros_like(rewards[0], dtype=torch.float64)
        discounted = torch.empty_like(rewards, dtype=torch.float64)
        for t in range(rewards.shape[0]):
            returns = returns * self.gamma + rewards[t].to(torch.float64)
            discounted[t] = returns
        if update:
            self.ret_rms.update(discounted)
        std = torch.sqrt(self.ret_rms.var + 1e-8).to(rewards.device)
        return (rewards.to(torch.float64) / std).clamp(-self.clip, self.clip).to(rewards.dtype)


# Million's values (yaoxt3/MILLION vmpo/popart_normalization.py).
POPART_BETA = 1e-4
"""PopArt's step size for the running mean and std of returns."""
POPART_SIGMA_RANGE = (1e-2, 1e6)
"""PopArt's std of returns is clamped to this range."""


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
