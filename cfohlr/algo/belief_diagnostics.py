"""What the belief holds and what the expert gate does, measured every training iteration.

Belief, from the beliefs the policy acted on:

At the end of rollout 1 (after H transitions: what rollout 2 acts on), over the iteration's B
meta-episodes:
    belief/posterior_std   mean over tasks and dims of the posterior std (moment-matched for a
                           mixture)
    belief/mean_spread     std across the batch's tasks of the posterior mean, averaged over dims;
                           against posterior_std it says whether tasks are told apart
    belief/kl_dim{i}       KL(q(z_i | h) || N(0, 1)) per latent dim i (nats): which dims carry
                           anything
and, where the tasks' goals are known (ML1 and smoke, one Meta-World class), `GoalReadout`:
    belief/goal_readout_m  mean error (metres) of a ridge read-out of the goal position from the
                           posterior mean, fitted on the recent meta-episodes of some goals and
                           scored on the others (5 folds grouped by goal), so it measures held-out
                           goals. The goals serve this measurement only; nothing trains on them.
Gate, from alpha = softmax(W e(instruction)) of each train class's instruction (`gate_metrics`):
    gate/entropy_mean      mean over classes of the gate's entropy (nats; uniform: log K)
    gate/tv_mean           mean total variation between the gates of two classes (0: every class
                           mixes the experts alike; 1: disjoint experts); with 2 or more classes
    gate/usage{j}          mean weight of expert j over the classes
"""

from __future__ import annotations

from collections import deque

import numpy as np
from torch import Tensor


def belief_metrics(feats: Tensor, latent_dim: int, horizon: int) -> dict[str, float]:
    """feats (T, B, F) raw belief features as stored (row t = the belief before step t; layout
    [mean L, logvar L, ...]) -> the metrics above, at row `horizon` (the end of rollout 1)."""
    at = feats[min(horizon, feats.shape[0] - 1)].double()
    mean, logvar = at[:, :latent_dim], at[:, latent_dim:2 * latent_dim]
    out = {"belief/posterior_std": float((0.5 * logvar).exp().mean()),
           "belief/mean_spread": float(mean.std(0, correction=0).mean())}
    kl = 0.5 * (logvar.exp() + mean.pow(2) - 1.0 - logvar)                       # (B, L)
    out |= {f"belief/kl_dim{i}": float(v) for i, v in enumerate(kl.mean(0))}
    return out


class GoalReadout:
    """A FIFO of (posterior mean at the end of rollout 1, goal) pairs and its held-out read-out."""

    def __init__(self, capacity: int = 100, folds: int = 5) -> None:
        self.pairs: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=capacity)
        self.folds = folds

    def add(self, means: Tensor, goals: Tensor) -> None:
        """means (B, L), goals (B, 3) metres."""
        for m, g in zip(means.double().numpy(), goals.double().numpy(), strict=True):
            self.pairs.append((m, g))

    def error_m(self) -> float:
        """Mean held-out read-out error in metres (min(folds, goals held) folds); NaN while fewer
        than 2 distinct goals are held."""
        from sklearn.linear_model import RidgeCV
        from sklearn.model_selection import GroupKFold

        x = np.stack([p[0] for p in self.pairs]) if self.pairs else np.zeros((0, 1))
        y = np.stack([p[1] for p in self.pairs]) if self.pairs else np.zeros((0, 3))
        groups = np.unique(y.round(6), axis=0, return_inverse=True)[1].ravel() if len(y) else y
        n_goals = len(np.unique(groups))
        if n_goals < 2:
            return float("nan")
        errors = []
        for train, test in GroupKFold(min(self.folds, n_goals)).split(x, y, groups):
            mu, sd = x[train].mean(0), x[train].std(0) + 1e-8
            ridge = RidgeCV(alphas=np.logspace(-3, 3, 7)).fit((x[train] - mu) / sd, y[train])
            errors.append(np.linalg.norm(ridge.predict((x[test] - mu) / sd) - y[test], axis=1))
        return float(np.concatenate(errors).mean())


def gate_metrics(alpha: Tensor) -> dict[str, float]:
    """alpha (C, K): the gate of each of C classes -> the gate metrics above."""
    alpha = alpha.double()
    out = {"gate/entropy_mean": float(-(alpha * alpha.clamp_min(1e-12).log()).sum(-1).mean())}
    c = alpha.shape[0]
    if c >= 2:
        tv = 0.5 * (alpha.unsqueeze(0) - alpha.unsqueeze(1)).abs().sum(-1)       # (C, C)
        out["gate/tv_mean"] = float(tv.sum() / (c * (c - 1)))
    out |= {f"gate/usage{j}": float(v) for j, v in enumerate(alpha.mean(0))}
    return out
