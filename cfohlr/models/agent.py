"""The agent: task encoder + decoders + prior (the VAE), coarse experts + gate + hypernetwork
fine head or an MLP policy, and the critic, switched by the Config variant.

Shapes: B envs / meta-episodes, T steps of a meta-episode, F = latent_feat_dim, D = instruction
embedding width, K = n_experts. `obs` given to act / evaluate_actions / value is normalised by the
trainer; `feat` is the raw belief, which the agent normalises itself (`belief_rms`, when
cfg.ppo.norm_belief) so that every caller of act sees the same policy. The encoder and decoders
see raw observations and rewards.

Policy: a Gaussian with state-independent learned log-std. Its mean is tanh-squashed into
[-1, 1]; samples are not squashed (the trainer clips them before the env and keeps the unclipped
action for log-probabilities), so log-probabilities and entropies are those of a plain Gaussian.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from cfohlr.config import Config, VAEConfig
from cfohlr.models.contrastive import holistic_contrastive_loss, local_contrastive_loss
from cfohlr.models.decoder import MLP, MixturePrior, TransitionDecoder, categorical_kl_uniform, gaussian_kl
from cfohlr.models.experts import InstructionGate, SkillExperts, mixture_of_experts
from cfohlr.models.hyper_policy import HyperHead
from cfohlr.models.normalization import RunningMeanStd
from cfohlr.models.task_encoder import TaskEncoder
from cfohlr.tasks.goals import GOAL_DIM

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)

# Parts that belong to the VAE (trained by vae_loss only); everything else is trained by PPO.
_VAE_PARTS = ("encoder", "latent_prior", "reward_decoder", "state_decoder", "task_decoder")
_POLICY_PARTS = ("experts", "gate", "hypernet", "policy_mlp", "critic", "log_std")


@dataclass
class VAEBatch:
    """Meta-episodes for the VAE update, time-major.

    prev_obs (T, B, obs_dim): the raw obs acted on at t; actions (T, B, act_dim) as sent to the
    env; rewards (T, B, 1) raw; next_obs (T, B, obs_dim) raw, what step t produced (before any
    reset at a rollout end); rollout_done (T, B) bool; category (B,) long; task_id (B,) long,
    distinct per task; task_goal (B, 3) the hidden goal position in metres, or None (needed only
    by the task decoder, vae.task_loss_coef > 0).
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


class Agent(nn.Module):
    """Encoder, policy and critic of one variant.

    cfohlr / no_hlc: coarse experts gated by the instruction + hypernetwork fine head.
    no_c2f / varibad / gmvae: one MLP policy on [s, feat] (instr ignored).
    varibad needs n_components = 1 (Gaussian latent, prior N(0, I)).
    Parameters are created on the CPU; move the agent with `.to(cfg.device)`.
    """

    def __init__(self, cfg: Config, obs_dim: int, act_dim: int, instr_dim: int,
                 n_components: int) -> None:
        super().__init__()
        m = cfg.model
        if not cfg.use_mixture and n_components != 1:
            raise ValueError(f"variant {cfg.variant} has a Gaussian latent: n_components must be 1,"
                             f" got {n_components}")
        if n_components < 1:
            raise ValueError(f"n_components must be >= 1, got {n_components}")
        self.variant = cfg.variant
        self.use_c2f = cfg.use_c2f
        self.obs_dim, self.act_dim, self.instr_dim = obs_dim, act_dim, instr_dim
        self.n_components = n_components
        self.latent_dim = m.latent_dim

        # VAE. Construction order is fixed so that torch.manual_seed fixes every weight.
        self.encoder = TaskEncoder(obs_dim, act_dim, m, n_components)
        self.latent_prior = MixturePrior(n_components, m.latent_dim)
        self.reward_from_next_state = m.reward_decoder_input == "next_state"
        self.reward_decoder = TransitionDecoder(m.latent_dim, obs_dim,
                                                0 if self.reward_from_next_state else act_dim, 1,
                                                m.decoder_hidden, m.state_embed_dim,
                                                m.action_embed_dim)
        self.state_decoder = (TransitionDecoder(m.latent_dim, obs_dim, act_dim, obs_dim,
                                                m.decoder_hidden, m.state_embed_dim,
                                                m.action_embed_dim)
                              if m.decode_state else None)

        # Policy and critic.
        self.policy_reads_gru = m.policy_belief == "posterior+gru"
        self.policy_reads_goal = m.policy_belief == "posterior+goal"
        if self.policy_reads_goal and not cfg.vae.task_loss_coef > 0:
            raise ValueError('model.policy_belief "posterior+goal" reads the task decoder\'s goal '
                             "estimate: set vae.task_loss_coef > 0 (e.g. --vae.task-loss-coef 1)")
        feat_dim = (self.encoder.feat_dim + (m.gru_hidden if self.policy_reads_gru else 0)
                    + (GOAL_DIM if self.policy_reads_goal else 0))
        self.experts: SkillExperts | None = None
        self.gate: InstructionGate | None = None
        self.hypernet: HyperHead | None = None
        self.policy_mlp: MLP | None = None
        if self.use_c2f:
            self.experts = SkillExperts(obs_dim, m.expert_hidden, m.moe_dim, m.n_experts)
            self.gate = InstructionGate(instr_dim, m.n_experts)
            self.hypernet = HyperHead(feat_dim, m.moe_dim, act_dim, m.hyper_hidden)
        else:
            self.policy_mlp = MLP(obs_dim + feat_dim, m.policy_hidden, act_dim)
        self.critic = MLP(obs_dim + feat_dim, m.critic_hidden, 1)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(m.init_log_std)))
        # Running statistics of the belief features the policy and critic see (VariBAD's
        # norm_latent_for_policy): posterior means spread ~0.3 while normalised observations
        # have unit scale, so unnormalised the task signal is a small input. Buffers only, so
        # it is neither a VAE nor a policy parameter, and travels in the state_dict.
        self.belief_rms = RunningMeanStd((feat_dim,)) if cfg.ppo.norm_belief else None
        # Running statistics of the states the VAE reads (cfg.vae.norm_obs); buffers, like
        # belief_rms. The floor of 1 cm keeps near-constant columns (a resting object) near 0.
        self.vae_obs_rms = (RunningMeanStd((obs_dim,), min_std=0.01) if cfg.vae.norm_obs
                            else None)
        # The task decoder p(goal | z) (vae.task_loss_coef) is built last, so that every other
        # weight is the same with and without it for a seed. goal_mean / goal_std standardise its
        # targets (set from the train goals by the trainer; buffers, saved with the weights).
        self.task_decoder = (MLP(m.latent_dim, m.decoder_hidden, GOAL_DIM, activation="relu")
                             if cfg.vae.task_loss_coef > 0 else None)
        if self.task_decoder is not None:
            self.register_buffer("goal_mean", torch.zeros(GOAL_DIM))
            self.register_buffer("goal_std", torch.ones(GOAL_DIM))

    # ------------------------------------------------------------------ belief
    @property
    def latent_feat_dim(self) -> int:
        """F: 2 * latent_dim (+ n_components when n_components > 1; layout in task_encoder), then
        the GRU state (gru_hidden) when model.policy_belief = "posterior+gru", or the decoded
        goal (3, standardised by the train goals) when it is "posterior+goal"."""
        return (self.encoder.feat_dim
                + (self.encoder.gru.hidden_size if self.policy_reads_gru else 0)
                + (GOAL_DIM if self.policy_reads_goal else 0))

    def _features(self, hidden: Tensor) -> Tensor:
        """Belief features (..., F) of GRU states (..., H)."""
        post = self.encoder.posterior(hidden)
        feat = self.encoder.features(post)
        if self.policy_reads_gru:
            return torch.cat([feat, hidden], dim=-1)
        if self.policy_reads_goal:
            # The decoder's goal estimate at the posterior mean (it is trained on samples of
            # q(z | h)); standardised units, as the decoder outputs them.
            return torch.cat([feat, self.task_decoder(self.encoder.moments(post)[0])], dim=-1)
        return feat

    def belief_change(self, feat_before: Tensor, feat_after: Tensor) -> Tensor:
        """KL(b_after || b_before) in nats between the Gaussian beliefs N(m, exp(log v)) that two
        latent features (..., F) carry (the moment-matched q(z | h) for a mixture): how much one
        transition taught the encoder about the task. -> (...)."""
        L = self.latent_dim
        return gaussian_kl(feat_after[..., :L], feat_after[..., L:2 * L],
                           feat_before[..., :L], feat_before[..., L:2 * L])

    @torch.no_grad()
    def update_belief_stats(self, feats: Tensor) -> None:
        """Fold raw belief features (..., F) into belief_rms (no-op when norm_belief is off)."""
        if self.belief_rms is not None:
            self.belief_rms.update(feats)

    @torch.no_grad()
    def update_vae_obs_stats(self, obs: Tensor) -> None:
        """Fold raw states (..., obs_dim) into vae_obs_rms (no-op when vae.norm_obs is off)."""
        if self.vae_obs_rms is not None:
            self.vae_obs_rms.update(obs)

    @torch.no_grad()
    def set_goal_stats(self, goals: Tensor) -> None:
        """Standardise the task decoder's targets by the train goals (N, 3) in metres: per-axis
        mean and std (floored at 1 cm, so a fixed axis does not blow up)."""
        if self.task_decoder is None:
            raise ValueError("this agent has no task decoder (vae.task_loss_coef is 0)")
        self.goal_mean.copy_(goals.mean(0))
        self.goal_std.copy_(goals.std(0, correction=0).clamp_min(0.01))

    def _vae_obs(self, obs: Tensor) -> Tensor:
        return self.vae_obs_rms.normalize(obs) if self.vae_obs_rms is not None else obs

    def _policy_feat(self, feat: Tensor) -> Tensor:
        # detach: policy gradients never reach the encoder.
        feat = feat.detach()
        return self.belief_rms.normalize(feat) if self.belief_rms is not None else feat

    def prior(self, batch: int) -> tuple[Tensor, Tensor]:
        """Belief before any transition: (feat (B, F), hidden (B, gru_hidden) zeros)."""
        hidden = self.encoder.initial_hidden(batch)
        return self._features(hidden), hidden

    def encoder_step(self, next_obs: Tensor, action: Tensor, reward: Tensor, hidden: Tensor
                     ) -> tuple[Tensor, Tensor]:
        """Belief after one transition. next_obs (B, obs_dim) raw, action (B, act_dim) as sent to
        the env, reward (B, 1) raw, hidden (B, H) -> (feat (B, F), hidden (B, H)). Never reset
        hidden at a rollout boundary; only at the start of a meta-episode (use prior)."""
        hidden = self.encoder.step(self._vae_obs(next_obs), action, reward, hidden)
        return self._features(hidden), hidden

    def encode_sequence(self, next_obs: Tensor, actions: Tensor, rewards: Tensor,
                        hidden: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Beliefs along meta-episodes in one nn.GRU call. next_obs (T, B, obs_dim), actions
        (T, B, act_dim), rewards (T, B, 1); hidden (B, H) or None (start of a meta-episode)
        -> (feat (T + 1, B, F), hiddens (T + 1, B, H)); row 0 is the belief before the first
        transition. feat[..., :latent_dim] is the posterior mean of z."""
        hs = self.encoder.sequence(self._vae_obs(next_obs), actions, rewards, hidden)
        return self._features(hs), hs

    # ------------------------------------------------------------------ policy
    def gate_weights(self, instr: Tensor) -> Tensor | None:
        """Expert gate alpha (N, K) for instruction embeddings instr (N, D); None for the
        MLP-policy variants."""
        if self.gate is None:
            return None
        return self.gate(instr)

    def _action_mean(self, obs: Tensor, feat: Tensor, instr: Tensor | None, obs_feat: Tensor
                     ) -> Tensor:
        if self.policy_mlp is not None:
            return torch.tanh(self.policy_mlp(obs_feat))
        if instr is None:
            raise ValueError(f"variant {self.variant} gates its experts by the instruction: "
                             "pass instr (B, D)")
        o_moe = mixture_of_experts(self.gate(instr), self.experts(obs))
        return torch.tanh(self.hypernet(feat, o_moe))

    def _log_prob(self, action: Tensor, mean: Tensor) -> Tensor:
        z = (action - mean) * torch.exp(-self.log_std)
        return (-0.5 * z.pow(2) - self.log_std - _HALF_LOG_2PI).sum(-1)

    def act(self, obs: Tensor, feat: Tensor, instr: Tensor | None, deterministic: bool = False
            ) -> tuple[Tensor, Tensor, Tensor]:
        """obs (B, obs_dim) normalised, feat (B, F) raw belief, instr (B, D) -> (action
        (B, act_dim) unclipped, logp (B,), value (B,)). deterministic: the action is the mean."""
        feat = self._policy_feat(feat)
        obs_feat = torch.cat([obs, feat], dim=-1)
        mean = self._action_mean(obs, feat, instr, obs_feat)
        # log N(mean + std * eps; mean, std) = -|eps|^2 / 2 - sum(log_std) - A log(2 pi) / 2:
        # fewer ops than _log_prob on the hot path; the value is the same. (Policy gradients
        # come from evaluate_actions, which scores a stored action.)
        norm = self.log_std.sum() + self.act_dim * _HALF_LOG_2PI
        if deterministic:
            action = mean
            logp = (-norm).expand(mean.shape[0])
        else:
            eps = torch.randn_like(mean)
            action = torch.addcmul(mean, torch.exp(self.log_std), eps)
            logp = -0.5 * (eps * eps).sum(-1) - norm
        return action, logp, self.critic(obs_feat).squeeze(-1)

    def evaluate_actions(self, obs: Tensor, feat: Tensor, instr: Tensor | None, action: Tensor
                         ) -> tuple[Tensor, Tensor, Tensor]:
        """obs (N, obs_dim), feat (N, F) raw belief, instr (N, D), action (N, act_dim) unclipped
        -> (logp (N,), entropy (N,) in nats, value (N,))."""
        feat = self._policy_feat(feat)
        obs_feat = torch.cat([obs, feat], dim=-1)
        mean = self._action_mean(obs, feat, instr, obs_feat)
        entropy = (0.5 + _HALF_LOG_2PI + self.log_std).sum().expand(obs.shape[0])
        return self._log_prob(action, mean), entropy, self.critic(obs_feat).squeeze(-1)

    def value(self, obs: Tensor, feat: Tensor, instr: Tensor | None = None) -> Tensor:
        """V(s, feat): obs (B, obs_dim), feat (B, F) -> (B,). instr is unused (the critic
        conditions on the belief, not the instruction)."""
        return self.critic(torch.cat([obs, self._policy_feat(feat)], dim=-1)).squeeze(-1)

    # ------------------------------------------------------------------ VAE objective
    def vae_loss(self, batch: VAEBatch, vae_cfg: VAEConfig, use_hlc: bool
                 ) -> tuple[Tensor, dict[str, float]]:
        """ELBO (paper eq. 2-3) + lambda_hcr * L_HCR + lambda_lcr * L_LCR (eq. 9).

        The GRU runs over the whole meta-episodes; M = min(elbo_timesteps, T + 1) latent steps
        t in {0..T} are sampled (0 = the prior belief), and from each sampled z_t (drawn from
        q(z | h_t)) D = min(decode_timesteps, T) transitions of the whole meta-episode, past and
        future, are decoded. Terms (means over latents, transitions and meta-episodes):
            reward_loss = (r - r_hat)^2,  state_loss = ||s' - s'_hat||^2 (sum over obs dims),
            task_loss = ||g_std - g_std_hat(z_t)||^2 (sum over x, y, z of the standardised
            goal; only with a task decoder, which also reports task_error_m, the mean
            distance in metres between decoded and true goal),
            kl_z = sum_k q(y=k|h) KL(q(z|h,k) || p(z|k)),  kl_y = KL(q(y|h) || Uniform(K)),
            hcr, lcr on posterior means at the sampled steps t >= 1 (the prior belief at t = 0 is
            the same for every task).
        loss = reward_loss_coef * reward_loss + state_loss_coef * state_loss
               + kl_weight * (kl_z + kl_y) [+ lambda_hcr * hcr + lambda_lcr * lcr if use_hlc]
               [+ task_loss_coef * task_loss with a task decoder].
        hcr and lcr are always reported (without gradient when use_hlc is False) so the
        ablations can be compared on them. Returns (loss, metrics of floats).
        """
        n_steps = batch.actions.shape[0]
        device = batch.actions.device
        enc = self.encoder
        prev_in, next_in = self._vae_obs(batch.prev_obs), self._vae_obs(batch.next_obs)
        hs = enc.sequence(next_in, batch.actions, batch.rewards)                 # (T+1, B, H)
        n_lat = min(vae_cfg.elbo_timesteps, n_steps + 1)
        t_idx = torch.randperm(n_steps + 1, device=device)[:n_lat].sort().values
        post = enc.posterior(hs[t_idx])                                          # (M, B, ...)

        kl_z = (post.probs * self.latent_prior.kl(post.mean, post.logvar)).sum(-1).mean()
        if self.n_components > 1:
            kl_y = categorical_kl_uniform(post.logits).mean()
        else:
            kl_y = hs.new_zeros(())

        z = enc.sample(post)                                                     # (M, B, L)
        n_dec = min(vae_cfg.decode_timesteps, n_steps)
        d_idx = torch.rand(n_lat, n_steps, device=device).topk(n_dec, dim=1).indices  # (M, D)
        if self.reward_from_next_state:
            r_hat = self.reward_decoder.decode_pairs(z, next_in, None, d_idx)
        else:
            r_hat = self.reward_decoder.decode_pairs(z, prev_in, batch.actions, d_idx)
        reward_loss = (r_hat - batch.rewards[d_idx]).pow(2).mean()
        if self.state_decoder is not None:
            s_hat = self.state_decoder.decode_pairs(z, prev_in, batch.actions, d_idx)
            state_loss = (s_hat - batch.next_obs[d_idx]).pow(2).sum(-1).mean()
        else:
            state_loss = hs.new_zeros(())

        loss = (vae_cfg.reward_loss_coef * reward_loss + vae_cfg.state_loss_coef * state_loss
                + vae_cfg.kl_weight * (kl_z + kl_y))

        keep = t_idx >= 1
        mean, _ = enc.moments(post)
        reps = mean[keep].transpose(0, 1)                                        # (B, M', L)
        with torch.set_grad_enabled(use_hlc and torch.is_grad_enabled()):
            if reps.shape[1] > 0:
                hcr = holistic_contrastive_loss(reps, batch.category, vae_cfg.tau,
                                                vae_cfg.infonce_form)
                lcr = local_contrastive_loss(reps, batch.category, batch.task_id, vae_cfg.tau,
                                             vae_cfg.infonce_form)
            else:
                hcr = lcr = reps.sum() * 0.0
        if use_hlc:
            loss = loss + vae_cfg.lambda_hcr * hcr + vae_cfg.lambda_lcr * lcr

        metrics = {"reward_loss": reward_loss, "state_loss": state_loss, "kl_z": kl_z,
                   "kl_y": kl_y, "hcr": hcr, "lcr": lcr}
        if self.task_decoder is not None:
            if batch.task_goal is None:
                raise ValueError("vae.task_loss_coef > 0: the VAE batch needs task_goal (B, 3)")
            g_hat = self.task_decoder(z)                                         # (M, B, 3)
            task_loss = (g_hat - (batch.task_goal - self.goal_mean) / self.goal_std
                         ).pow(2).sum(-1).mean()
            loss = loss + vae_cfg.task_loss_coef * task_loss
            metrics["task_loss"] = task_loss
            metrics["task_error_m"] = (g_hat * self.goal_std + self.goal_mean
                                       - batch.task_goal).norm(dim=-1).mean()
        metrics["total"] = loss
        return loss, {k: float(v.detach()) for k, v in metrics.items()}

    # ------------------------------------------------------------------ parameters
    def _params_of(self, parts: tuple[str, ...]) -> list[nn.Parameter]:
        return [p for name, p in self.named_parameters() if name.split(".")[0] in parts]

    def policy_parameters(self) -> list[nn.Parameter]:
        """Experts, gate, hypernetwork or MLP policy, critic, log-std (trained by PPO)."""
        return self._params_of(_POLICY_PARTS)

    def vae_parameters(self) -> list[nn.Parameter]:
        """Encoder, prior and decoders (trained by vae_loss). Disjoint from policy_parameters."""
        return self._params_of(_VAE_PARTS)

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per part (0 for parts the variant lacks), plus 'vae', 'policy', 'total'."""
        counts = {name: 0 for name in (*_VAE_PARTS, *_POLICY_PARTS)}
        for name, p in self.named_parameters():
            counts[name.split(".")[0]] += p.numel()
        counts["vae"] = sum(counts[k] for k in _VAE_PARTS)
        counts["policy"] = sum(counts[k] for k in _POLICY_PARTS)
        counts["total"] = counts["vae"] + counts["policy"]
        return counts
