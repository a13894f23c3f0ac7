"""The task-encoder update (Algorithm 1): the VAE objective ELBO + lambda_HCR L_HCR +
lambda_LCR L_LCR (paper eq. 9), its buffer of recent meta-episodes, and its gradient steps.

The encoder and decoders have their own optimiser and see only this loss; the policy's PPO loss
never reaches them (the agent detaches the belief it feeds policy and critic).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

from cfohlr.config import Config
from cfohlr.models.agent import Agent
from cfohlr.models.contrastive import holistic_contrastive_loss, local_contrastive_loss
from cfohlr.models.decoder import categorical_kl_uniform


@dataclass
class VAEBatch:
    """Meta-episodes for the VAE update, time-major.

    prev_obs (T, B, obs_dim): the raw obs acted on at t; actions (T, B, act_dim) as sent to the
    env; rewards (T, B, 1) raw; next_obs (T, B, obs_dim) raw, what step t produced (before any
    reset at a rollout end); rollout_done (T, B) bool; category (B,) long; task_id (B,) long,
    distinct per task; task_goal (B, 3) the hidden goal position in metres, or None (needed only
    by the experimental task decoder).
    """

    prev_obs: Tensor
    actions: Tensor
    rewards: Tensor
    next_obs: Tensor
    rollout_done: Tensor
    category: Tensor
    task_id: Tensor
    task_goal: Tensor | None = None

    def to(self, device: torch.device | str) -> VAEBatch:
        """A copy with every tensor on `device`."""
        return VAEBatch(**{f.name: None if getattr(self, f.name) is None
                           else getattr(self, f.name).to(device)
                           for f in dataclasses.fields(self)})


def vae_loss(agent: Agent, batch: VAEBatch, cfg: Config) -> tuple[Tensor, dict[str, float]]:
    """ELBO (paper eq. 2-3) + lambda_hcr * L_HCR + lambda_lcr * L_LCR (eq. 9) of a batch.

    The GRU runs over the whole meta-episodes; M = min(elbo_timesteps, T + 1) latent steps
    t in {0..T} are sampled (0 = the prior belief), and from each sampled z_t (drawn from
    q(z | h_t)) D = min(decode_timesteps, T) transitions of the whole meta-episode, past and
    future, are decoded. Terms (means over latents, transitions and meta-episodes):
        reward_loss = (r - r_hat)^2,  state_loss = ||s' - s'_hat||^2 (sum over obs dims),
        kl_z = sum_k q(y=k|h) KL(q(z|h,k) || p(z|k)),  kl_y = KL(q(y|h) || Uniform(K)),
        hcr, lcr on posterior means at the sampled steps t >= 1 (the prior belief at t = 0 is
        the same for every task).
    loss = reward_loss_coef * reward_loss + state_loss_coef * state_loss
           + kl_weight * (kl_z + kl_y) [+ lambda_hcr * hcr + lambda_lcr * lcr if cfg.use_hlc]
           [+ the experimental task decoder's loss, when the agent has one].
    hcr and lcr are always reported (without gradient when use_hlc is False) so the ablations
    can be compared on them. Returns (loss, metrics of floats).
    """
    vae_cfg, use_hlc = cfg.vae, cfg.use_hlc
    n_steps = batch.actions.shape[0]
    device = batch.actions.device
    enc = agent.encoder
    hs = enc.sequence(batch.next_obs, batch.actions, batch.rewards)             # (T+1, B, H)
    n_lat = min(vae_cfg.elbo_timesteps, n_steps + 1)
    t_idx = torch.randperm(n_steps + 1, device=device)[:n_lat].sort().values
    post = enc.posterior(hs[t_idx])                                              # (M, B, ...)

    kl_z = (post.probs * agent.latent_prior.kl(post.mean, post.logvar)).sum(-1).mean()
    if agent.n_components > 1:
        kl_y = categorical_kl_uniform(post.logits).mean()
    else:
        kl_y = hs.new_zeros(())

    z = enc.sample(post)                                                         # (M, B, L)
    n_dec = min(vae_cfg.decode_timesteps, n_steps)
    d_idx = torch.rand(n_lat, n_steps, device=device).topk(n_dec, dim=1).indices  # (M, D)
    r_hat = agent.reward_decoder.decode_pairs(z, batch.prev_obs, batch.actions, d_idx)
    reward_loss = (r_hat - batch.rewards[d_idx]).pow(2).mean()
    if agent.state_decoder is not None:
        s_hat = agent.state_decoder.decode_pairs(z, batch.prev_obs, batch.actions, d_idx)
        state_loss = (s_hat - batch.next_obs[d_idx]).pow(2).sum(-1).mean()
    else:
        state_loss = hs.new_zeros(())

    loss = (vae_cfg.reward_loss_coef * reward_loss + vae_cfg.state_loss_coef * state_loss
            + vae_cfg.kl_weight * (kl_z + kl_y))

    keep = t_idx >= 1
    mean, _ = enc.moments(post)
    reps = mean[keep].transpose(0, 1)                                            # (B, M', L)
    with torch.set_grad_enabled(use_hlc and torch.is_grad_enabled()):
        if reps.shape[1] > 0:
            hcr = holistic_contrastive_loss(reps, batch.category, vae_cfg.tau, vae_cfg.infonce_form)
            lcr = local_contrastive_loss(reps, batch.category, batch.task_id, vae_cfg.tau,
                                         vae_cfg.infonce_form)
        else:
            hcr = lcr = reps.sum() * 0.0
    if use_hlc:
        loss = loss + vae_cfg.lambda_hcr * hcr + vae_cfg.lambda_lcr * lcr

    metrics = {"reward_loss": reward_loss, "state_loss": state_loss, "kl_z": kl_z,
               "kl_y": kl_y, "hcr": hcr, "lcr": lcr}
    if agent.task_decoder is not None:
        if batch.task_goal is None:
            raise ValueError("the agent has a task decoder: the VAE batch needs task_goal (B, 3)")
        task_loss, task_metrics = agent.task_decoder.loss(z, batch.task_goal)
        loss = loss + cfg.experimental.task_decoder.coef * task_loss
        metrics |= task_metrics
    metrics["total"] = loss
    return loss, {k: float(v.detach()) for k, v in metrics.items()}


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


def vae_update(agent: Agent, optimizer: torch.optim.Optimizer, buffer: VAEBuffer, cfg: Config,
               generator: torch.Generator | None = None, device: str | torch.device = "cpu",
               train: bool = True) -> dict[str, float]:
    """cfg.vae.updates_per_iter gradient steps on batches of the buffer; mean of the metrics.
    train=False: the metrics of one batch, no step (a frozen encoder)."""
    sums: dict[str, float] = {}
    n = cfg.vae.updates_per_iter if train else 1
    for _ in range(n):
        batch = buffer.sample(cfg.vae.batch_meta_episodes, generator=generator, device=device)
        with torch.set_grad_enabled(train):
            loss, metrics = vae_loss(agent, batch, cfg)
        if train:
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        for k, v in metrics.items():
            sums[k] = sums.get(k, 0.0) + float(v)
    return {f"vae/{k}": v / n for k, v in sums.items()}
