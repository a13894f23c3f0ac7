"""The task-encoder update (Algorithm 1): ELBO + lambda_HCR L_HCR + lambda_LCR L_LCR.

The encoder and decoders have their own optimiser and see only this loss; the policy's PPO loss
never reaches them (the stored latent features are detached).
"""

from __future__ import annotations

import torch
from torch import nn

from cfohlr.config import VAEConfig
from cfohlr.models.agent import VAEBatch


class VAEBuffer:
    """The most recent `capacity` meta-episodes, stored on the CPU as (T, ...) tensors each."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.episodes: list[dict[str, torch.Tensor]] = []

    def __len__(self) -> int:
        return len(self.episodes)

    def add(self, prev_obs: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor,
            next_obs: torch.Tensor, rollout_done: torch.Tensor, category: torch.Tensor,
            task_id: torch.Tensor, task_goal: torch.Tensor | None = None) -> None:
        """Add B meta-episodes: sequences (T, B, ...), labels (B,), goals (B, 3) or None."""
        for b in range(prev_obs.shape[1]):
            episode = {
                "prev_obs": prev_obs[:, b].clone(), "actions": actions[:, b].clone(),
                "rewards": rewards[:, b].reshape(-1, 1).clone(), "next_obs": next_obs[:, b].clone(),
                "rollout_done": rollout_done[:, b].clone(),
                "category": category[b].clone(), "task_id": task_id[b].clone(),
            }
            if task_goal is not None:
                episode["task_goal"] = task_goal[b].clone()
            self.episodes.append(episode)
        del self.episodes[: max(0, len(self.episodes) - self.capacity)]

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """The stored episodes as stacked (N, T, ...) tensors, for the resume state of a run."""
        if not self.episodes:
            return {}
        return {k: torch.stack([e[k] for e in self.episodes]) for k in self.episodes[0]}

    def load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        """Inverse of state_tensors."""
        n = len(next(iter(tensors.values()))) if tensors else 0
        self.episodes = [{k: v[i].clone() for k, v in tensors.items()} for i in range(n)]
        del self.episodes[: max(0, len(self.episodes) - self.capacity)]

    def sample(self, n: int, generator: torch.Generator | None = None,
               device: str | torch.device = "cpu") -> VAEBatch:
        """n meta-episodes drawn without replacement (all of them if fewer are stored)."""
        idx = torch.randperm(len(self.episodes), generator=generator)[:n].tolist()
        eps = [self.episodes[i] for i in idx]

        def stack(key: str, dim: int) -> torch.Tensor:
            return torch.stack([e[key] for e in eps], dim=dim).to(device)

        return VAEBatch(prev_obs=stack("prev_obs", 1), actions=stack("actions", 1),
                        rewards=stack("rewards", 1), next_obs=stack("next_obs", 1),
                        rollout_done=stack("rollout_done", 1), category=stack("category", 0),
                        task_id=stack("task_id", 0),
                        task_goal=stack("task_goal", 0) if "task_goal" in eps[0] else None)


def vae_update(agent: nn.Module, optimizer: torch.optim.Optimizer, buffer: VAEBuffer,
               cfg: VAEConfig, use_hlc: bool, generator: torch.Generator | None = None,
               device: str | torch.device = "cpu", train: bool = True) -> dict[str, float]:
    """cfg.updates_per_iter gradient steps on batches of the buffer; mean of the metrics.
    train=False: the metrics of one batch, no step (a frozen encoder)."""
    sums: dict[str, float] = {}
    n = cfg.updates_per_iter if train else 1
    for _ in range(n):
        batch = buffer.sample(cfg.batch_meta_episodes, generator=generator, device=device)
        with torch.set_grad_enabled(train):
            loss, metrics = agent.vae_loss(batch, cfg, use_hlc)
        if train:
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        for k, v in metrics.items():
            sums[k] = sums.get(k, 0.0) + float(v)
    return {f"vae/{k}": v / n for k, v in sums.items()}
