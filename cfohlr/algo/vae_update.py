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

from cfohlr import experimental
from cfohlr.config import Config
from cfohlr.models.agent import Agent
from cfohlr.models.contrastive import holistic_contrastive_loss, local_contrastive_loss
from cfohlr.models.decoder import categorical_kl_uniform, gaussian_kl
from cfohlr.models.task_encoder import Posterior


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
    """The VAE objective of a batch: ELBO (paper eq. 2-3, in VariBAD's convention) +
    lambda_hcr * L_HCR + lambda_lcr * L_LCR (eq. 9).

    The GRU runs over the whole meta-episodes; M = min(elbo_timesteps, T + 1) ELBO timesteps
    t in {0..T} are sampled (0 = the prior belief), and from each z_t ~ q(z | h_t) the same
    D = min(decode_timesteps, T) transitions of the meta-episode, past and future, are decoded
    (a fresh draw of D per ELBO timestep). Per ELBO timestep t and meta-episode b:
        reward_loss = sum_d (r_d - r_hat_d)^2            (summed over the decoded transitions)
        state_loss  = sum_d mean_dims (s'_d - s'_hat_d)^2
                      (vae.reconstruction "mean": mean_d instead of sum_d, and sum_dims)
        kl_z        = Gaussian: KL(q_t || q_{t-1}) with q_{-1} = N(0, I) (vae.kl_to "previous",
                      VariBAD) or KL(q_t || N(0, I)) ("prior"); mixture:
                      sum_k q(y=k | h_t) KL(q(z | h_t, k) || p(z | k))
        kl_y        = KL(q(y | h_t) || uniform) (mixture only)
    elbo = mean over (t, b) of reward_loss_coef * reward_loss + state_loss_coef * state_loss
           + kl_weight * (kl_z + kl_y)   (vae.reduction "ours"). vae.reduction "varibad" / "sdvt"
           reduce the same squared errors and KLs as the reference repositories do
           (`reference_reduction`): then reward_loss, state_loss and the KL are scalars, and
           `reconstruction` is not used. Note that "varibad" sums the KL over the batch too.
    vae.tbptt truncates the GRU's backpropagation (TaskEncoder.sequence detach_every);
    vae.decoder_dropout drops the decoders' non-latent embeddings per decoded pair (training
    mode only); a reward decoder built with next_state reads s_{t+1} as well.
    hcr, lcr on the posterior means at the sampled t >= 1 (t = 0 is the same for every task).
    loss = elbo [+ lambda_hcr * hcr + lambda_lcr * lcr if cfg.use_hlc] [+ the experimental task
    decoder's loss] [sdvt: + SDVT_OCCUPANCY_COEF * occupancy_loss(y) + SDVT_DISPERSION_COEF *
    dispersion_loss(h_hat, h), the reward decoder then reading h_hat = agent.reward_latent(z)].
    hcr and lcr are always reported (without gradient when use_hlc is False).
    Metrics also hold reward_mse, the reward error per decoded transition. Returns (loss,
    metrics of floats).
    """
    vae_cfg, use_hlc = cfg.vae, cfg.use_hlc
    n_steps = batch.actions.shape[0]
    device = batch.actions.device
    enc = agent.encoder
    if vae_cfg.decoder_next_state and not agent.reward_decoder.next_state:
        raise ValueError("vae.decoder_next_state is on but the agent's reward decoder does not "
                         "read s_{t+1}: build it with cfohlr.models.decoder.build_reward_decoder")
    hs = enc.sequence(batch.next_obs, batch.actions, batch.rewards,
                      detach_every=vae_cfg.tbptt)                                # (T+1, B, H)
    n_lat = min(vae_cfg.elbo_timesteps, n_steps + 1)
    t_idx = torch.randperm(n_steps + 1, device=device)[:n_lat].sort().values
    post = enc.posterior(hs[t_idx])                                              # (M, B, ...)
    kl_z, kl_y = _kl_terms(agent, hs, t_idx, post, vae_cfg.kl_to)               # (M, B) each

    z, y = enc.sample_with_y(post)                                               # (M, B, L), (M, B, K)
    n_dec = min(vae_cfg.decode_timesteps, n_steps)
    d_idx = torch.rand(n_lat, n_steps, device=device).topk(n_dec, dim=1).indices  # (M, D)
    drop = cfg.decoder_dropout_rate  # None in the presets: the variant's reference
    z_reward = agent.reward_latent(z)  # sdvt: the dispersion layer's h_hat (M, B, H)
    r_hat = agent.reward_decoder.decode_pairs(
        z_reward, batch.prev_obs, batch.actions, d_idx, dropout=drop,
        next_obs=batch.next_obs if agent.reward_decoder.next_state else None)
    r_err = (r_hat - batch.rewards[d_idx]).pow(2).sum(-1)                        # (M, D, B)
    s_err = None
    if agent.state_decoder is not None:
        s_hat = agent.state_decoder.decode_pairs(z, batch.prev_obs, batch.actions, d_idx,
                                                 dropout=drop)
        s_err = (s_hat - batch.next_obs[d_idx]).pow(2)                           # (M, D, B, S)
    if vae_cfg.reduction == "ours":
        summed = vae_cfg.reconstruction == "sum"
        reward_loss = r_err.sum(1) if summed else r_err.mean(1)                  # (M, B)
        if s_err is not None:
            state_loss = s_err.mean(-1).sum(1) if summed else s_err.sum(-1).mean(1)  # (M, B)
        else:
            state_loss = torch.zeros_like(reward_loss)
        elbo = (vae_cfg.reward_loss_coef * reward_loss + vae_cfg.state_loss_coef * state_loss
                + vae_cfg.kl_weight * (kl_z + kl_y)).mean()
    else:
        reward_loss, state_loss, kl_loss = reference_reduction(
            vae_cfg.reduction, r_err, None if s_err is None else s_err.mean(-1), kl_z + kl_y)
        elbo = (vae_cfg.reward_loss_coef * reward_loss + vae_cfg.state_loss_coef * state_loss
                + vae_cfg.kl_weight * kl_loss)

    keep = t_idx >= 1
    mean, _ = enc.moments(post)
    reps = mean[keep].transpose(0, 1)                                            # (B, M', L)
    with torch.set_grad_enabled(use_hlc and torch.is_grad_enabled()):
        if reps.shape[1] > 0:
            kw = {"form": vae_cfg.infonce_form, "mean": vae_cfg.contrastive_mean,
                  "similarity": vae_cfg.similarity}
            hcr = holistic_contrastive_loss(reps, batch.category, vae_cfg.tau, **kw)
            lcr = local_contrastive_loss(reps, batch.category, batch.task_id, vae_cfg.tau, **kw)
        else:
            hcr = lcr = reps.sum() * 0.0
    loss = elbo
    if use_hlc:
        loss = loss + vae_cfg.lambda_hcr * hcr + vae_cfg.lambda_lcr * lcr

    metrics = {"reward_loss": reward_loss.mean(), "reward_mse": r_err.mean(),
               "state_loss": state_loss.mean(), "kl_z": kl_z.mean(), "kl_y": kl_y.mean(),
               "elbo": elbo, "hcr": hcr, "lcr": lcr}
    if cfg.variant == "sdvt":
        occupancy = occupancy_loss(y)
        dispersion = dispersion_loss(z_reward, hs[t_idx])
        loss = loss + SDVT_OCCUPANCY_COEF * occupancy + SDVT_DISPERSION_COEF * dispersion
        metrics |= {"occupancy": occupancy, "dispersion": dispersion}
    lever_loss, lever_metrics = experimental.vae_loss(cfg.experimental, agent, z, batch)
    if lever_metrics:  # a lever's loss (cfohlr.experimental), e.g. the task decoder's
        loss = loss + lever_loss
        metrics |= lever_metrics
    metrics["total"] = loss
    return loss, {k: float(v.detach()) for k, v in metrics.items()}


SDVT_OCCUPANCY_COEF = 1.0
"""SDVT's occ_loss_coeff (args_ml10_SDVT.py), with occ_loss_type 'exp' (occupancy_loss)."""
SDVT_DISPERSION_COEF = 10.0
"""SDVT's weight of the dispersion (extrapolation) loss (vae_mixture_ext.py, total loss)."""


def occupancy_coefficients(n_components: int) -> Tensor:
    """SDVT's 'exp' occupancy costs c_k = ln K * e^k / e^K for k = 1..K: (K,). The last component
    costs ln K (the size of the categorical KL's range), earlier ones exponentially less."""
    k = torch.arange(1, n_components + 1, dtype=torch.float64)
    return (torch.log(torch.tensor(float(n_components))) * torch.exp(k - n_components)).float()


def occupancy_loss(y: Tensor) -> Tensor:
    """SDVT's occupancy regulariser: mean over the leading dims of sum_k c_k y_k, y (..., K) the
    component draws of the ELBO's samples -> scalar. It makes high-index components costly, so
    the ones not needed fall out of use (SDVT, vae_mixture_ext.py occupancy_loss)."""
    c = occupancy_coefficients(y.shape[-1]).to(y)
    return (y * c).sum(-1).mean()


def dispersion_loss(h_hat: Tensor, hidden: Tensor) -> Tensor:
    """SDVT's dispersion (extrapolation) loss: mean over every element of (h_hat - h)^2, h_hat
    (..., H) the dispersion layer's output for the sampled z, hidden (..., H) the GRU states
    they were inferred from, detached (the target teaches the layer, not the encoder)."""
    return (h_hat - hidden.detach()).pow(2).mean()


def reference_reduction(convention: str, r_err: Tensor, s_err: Tensor | None, kl: Tensor
                        ) -> tuple[Tensor, Tensor, Tensor]:
    """The reference repositories' reductions of the ELBO terms (vae.reduction "varibad" or
    "sdvt"; lmzintgraf/varibad and SDVT `compute_loss`, vae_avg_elbo_terms =
    vae_avg_reconstruction_terms = False resp. True).

    r_err (M, D, B) squared reward errors of M ELBO timesteps x D decoded transitions x B
    meta-episodes; s_err (M, D, B) state errors averaged over the state's dimensions, or None;
    kl (M, B) the KL of each ELBO timestep -> scalars (reward, state, kl):
      "varibad": reward = mean_B sum_M sum_D r_err, state likewise, kl = sum_B sum_M kl;
      "sdvt":    reward = mean_{M, D, B} r_err, state likewise, kl = mean_{M, B} kl.
    """
    if convention == "varibad":
        reward = r_err.sum((0, 1)).mean()
        state = s_err.sum((0, 1)).mean() if s_err is not None else r_err.new_zeros(())
        return reward, state, kl.sum()
    if convention == "sdvt":
        state = s_err.mean() if s_err is not None else r_err.new_zeros(())
        return r_err.mean(), state, kl.mean()
    raise ValueError(f"unknown ELBO reduction {convention!r}: ours, varibad or sdvt")


def _kl_terms(agent: Agent, hs: Tensor, t_idx: Tensor, post: Posterior, kl_to: str
              ) -> tuple[Tensor, Tensor]:
    """(kl_z, kl_y), each (M, B), at the sampled ELBO timesteps t_idx (M,) of hiddens hs
    (T + 1, B, H) whose posterior is `post`."""
    if agent.n_components > 1:
        kl_z = (post.probs * agent.latent_prior.kl(post.mean, post.logvar)).sum(-1)
        return kl_z, categorical_kl_uniform(post.logits)
    mean, logvar = post.mean[..., 0, :], post.logvar[..., 0, :]                 # (M, B, L)
    prior_mean, prior_logvar = torch.zeros_like(mean), torch.zeros_like(logvar)
    if kl_to == "previous":
        before = agent.encoder.posterior(hs[(t_idx - 1).clamp_min(0)])
        first = (t_idx == 0).view(-1, 1, 1)                                      # q_{-1} = N(0, I)
        prior_mean = torch.where(first, prior_mean, before.mean[..., 0, :])
        prior_logvar = torch.where(first, prior_logvar, before.logvar[..., 0, :])
    kl_z = gaussian_kl(mean, logvar, prior_mean, prior_logvar)
    return kl_z, torch.zeros_like(kl_z)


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
            if cfg.vae.grad_clip > 0:
                metrics |= clip_vae_gradients(agent, cfg.vae.grad_clip)
            optimizer.step()
        elif cfg.vae.grad_clip > 0:  # no step: the same columns, no gradient
            metrics |= {f"grad_norm_{name}": 0.0 for name, _ in _clip_parts(agent)}
        for k, v in metrics.items():
            sums[k] = sums.get(k, 0.0) + float(v)
    return {f"vae/{k}": v / n for k, v in sums.items()}


VAE_CLIP_PARTS: tuple[str, ...] = ("encoder", "latent_prior", "reward_decoder", "state_decoder",
                                   *experimental.PART_NAMES, "dispersion")
"""The VAE parts whose gradient norms vae.grad_clip clips, each on its own (VariBAD and SDVT clip
the encoder and each decoder separately)."""


def _clip_parts(agent: Agent) -> list[tuple[str, list[torch.nn.Parameter]]]:
    """(name, parameters) of the VAE parts the agent has that have parameters."""
    parts = []
    for name in VAE_CLIP_PARTS:
        part = getattr(agent, name, None)
        params = [] if part is None else list(part.parameters())
        if params:
            parts.append((name, params))
    return parts


def clip_vae_gradients(agent: Agent, max_norm: float) -> dict[str, float]:
    """Clip the gradient norm of each VAE part (VAE_CLIP_PARTS; absent or parameter-free ones
    skipped) to max_norm, in place -> {"grad_norm_<part>": its norm before clipping} (0 for a
    part without gradients), so that a run's progress columns do not depend on the batch."""
    norms: dict[str, float] = {}
    for name, params in _clip_parts(agent):
        with_grad = [p for p in params if p.grad is not None]
        norms[f"grad_norm_{name}"] = (float(torch.nn.utils.clip_grad_norm_(with_grad, max_norm))
                                      if with_grad else 0.0)
    return norms
