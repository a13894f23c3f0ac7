"""The agent: task encoder + decoders + prior (the VAE), coarse experts + gate + hypernetwork
fine head or an MLP policy, and the critic, switched by the Config variant.

Shapes: B envs / meta-episodes, T steps of a meta-episode, F = latent_feat_dim, D = instruction
embedding width, K = n_experts. `obs` given to act / evaluate_actions / value is normalised by the
trainer; `feat` is the raw belief, which the agent normalises itself (`belief_rms`, when
cfg.ppo.norm_belief) so that every caller of act sees the same policy. The encoder and decoders
see raw observations and rewards.

Policy: a Gaussian with state-independent learned log-std (soft-clipped into
[model.action_std_min, model.action_std_max] in log space when those are set, SDVT's
DiagGaussian). Its mean is tanh-squashed into [-1, 1]; samples are not squashed (the trainer
clips them before the env and keeps the unclipped action for log-probabilities), so
log-probabilities and entropies are those of a plain Gaussian.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from cfohlr import experimental
from cfohlr.config import Config
from cfohlr.models.belief_embedding import BeliefEmbedding
from cfohlr.models.decoder import (
    MLP,
    MixturePrior,
    TransitionDecoder,
    build_dispersion,
    build_reward_decoder,
)
from cfohlr.models.experts import InstructionGate, SkillExperts, mixture_of_experts
from cfohlr.models.hyper_policy import HyperHead
from cfohlr.models.normalization import RunningMeanStd
from cfohlr.models.task_encoder import TaskEncoder

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)

# Parts that belong to the VAE (trained by the VAE objective only, cfohlr.algo.vae_update);
# everything else is trained by PPO.
_VAE_PARTS = ("encoder", "latent_prior", "reward_decoder", "state_decoder",
              *experimental.PART_NAMES, "dispersion")
_POLICY_PARTS = ("experts", "gate", "hypernet", "policy_mlp", "critic", "log_std",
                 "belief_embed")


class Agent(nn.Module):
    """Encoder, policy and critic of one variant.

    cfohlr / no_hlc: coarse experts gated by the instruction + hypernetwork fine head.
    no_c2f / varibad / gmvae: one MLP policy on [s, feat] (instr ignored).
    varibad needs n_components = 1 (Gaussian latent, prior N(0, I)).
    Parameters are created on the CPU; move the agent with `.to(cfg.launch.device)`.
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
        # sdvt: SDVT's dispersion layer maps z to the GRU's width for the reward decoder.
        use_dispersion = cfg.variant == "sdvt"
        self.reward_decoder = build_reward_decoder(
            m, cfg.vae, obs_dim, act_dim, next_state=cfg.reward_decoder_next_state,
            latent_in=m.gru_hidden if use_dispersion else None)
        self.state_decoder = (TransitionDecoder(m.latent_dim, obs_dim, act_dim, obs_dim,
                                                m.decoder_hidden, m.state_embed_dim,
                                                m.action_embed_dim)
                              if m.decode_state else None)
        self.dispersion = build_dispersion(m.latent_dim, m.gru_hidden) if use_dispersion else None

        # Policy and critic. seen_dim: the width of the belief they read (embedded or raw).
        feat_dim = self.encoder.feat_dim
        seen_dim = (BeliefEmbedding.out_width(n_components, m.belief_embed_dim)
                    if m.belief_embed_dim else feat_dim)
        self.experts: SkillExperts | None = None
        self.gate: InstructionGate | None = None
        self.hypernet: HyperHead | None = None
        self.policy_mlp: MLP | None = None
        if self.use_c2f:
            self.experts = SkillExperts(obs_dim, m.expert_hidden, m.moe_dim, m.n_experts)
            self.gate = InstructionGate(instr_dim, m.n_experts, m.gate_logit_scale)
            self.hypernet = HyperHead(seen_dim, m.moe_dim, act_dim, m.hyper_hidden)
        else:
            self.policy_mlp = MLP(obs_dim + seen_dim, m.policy_hidden, act_dim)
        self.critic = MLP(obs_dim + seen_dim, m.critic_hidden, 1)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(m.init_log_std)))
        self._log_std_range = ((math.log(m.action_std_min), math.log(m.action_std_max))
                               if m.action_std_max > 0 else None)
        # Running statistics of the belief features the policy and critic see (VariBAD's
        # norm_latent_for_policy): posterior means spread ~0.3 while normalised observations
        # have unit scale, so unnormalised the task signal is a small input. Buffers only, so
        # it is neither a VAE nor a policy parameter, and travels in the state_dict.
        self.belief_rms = RunningMeanStd((feat_dim,)) if cfg.ppo.norm_belief else None
        # The experimental levers' parts (cfohlr.experimental, e.g. `self.task_decoder`), built
        # last so that every other weight is the same with and without them for a seed; None
        # when off.
        for name, part in experimental.build_parts(cfg.experimental, m, MLP).items():
            setattr(self, name, part)
        # SDVT's embedded belief (model.belief_embed_dim), built after every other part so that
        # the other weights of a seed are the same with and without it; None when off.
        self.belief_embed = (BeliefEmbedding(m.latent_dim, n_components, m.belief_embed_dim)
                             if m.belief_embed_dim else None)

    # ------------------------------------------------------------------ belief
    @property
    def latent_feat_dim(self) -> int:
        """F: 2 * latent_dim (+ n_components when n_components > 1; layout in task_encoder)."""
        return self.encoder.feat_dim

    def _features(self, hidden: Tensor) -> Tensor:
        """Belief features (..., F) of GRU states (..., H)."""
        return self.encoder.features(self.encoder.posterior(hidden))

    def reward_latent(self, z: Tensor) -> Tensor:
        """The reward decoder's latent input for samples z (..., L): z itself, or SDVT's
        dispersion h_hat(z) (..., gru_hidden) for the sdvt variant."""
        return z if self.dispersion is None else self.dispersion(z)

    @torch.no_grad()
    def update_belief_stats(self, feats: Tensor) -> None:
        """Fold raw belief features (..., F) into belief_rms (no-op when norm_belief is off)."""
        if self.belief_rms is not None:
            self.belief_rms.update(feats)

    def policy_feat(self, feat: Tensor) -> Tensor:
        """The belief as the policy and critic read it: raw features (..., F) -> normalised
        (belief_rms) and embedded (belief_embed), each when configured: (..., F') with F' = F
        or model.belief_embed_dim per part. Detached first: policy gradients never reach the
        encoder."""
        feat = feat.detach()
        if self.belief_rms is not None:
            feat = self.belief_rms.normalize(feat)
        return self.belief_embed(feat) if self.belief_embed is not None else feat

    def action_log_std(self) -> Tensor:
        """The policy's log-std (act_dim,): log_std, soft-clipped into [log action_std_min,
        log action_std_max] with SDVT's tanh form when a range is set."""
        if self._log_std_range is None:
            return self.log_std
        lo, hi = self._log_std_range
        half, mid = (hi - lo) / 2, (hi + lo) / 2
        return torch.tanh((self.log_std - mid) / half) * half + mid

    def prior(self, batch: int) -> tuple[Tensor, Tensor]:
        """Belief before any transition: (feat (B, F), hidden (B, gru_hidden) zeros)."""
        hidden = self.encoder.initial_hidden(batch)
        return self._features(hidden), hidden

    def encoder_step(self, next_obs: Tensor, action: Tensor, reward: Tensor, hidden: Tensor
                     ) -> tuple[Tensor, Tensor]:
        """Belief after one transition. next_obs (B, obs_dim) raw, action (B, act_dim) as sent to
        the env, reward (B, 1) raw, hidden (B, H) -> (feat (B, F), hidden (B, H)). Never reset
        hidden at a rollout boundary; only at the start of a meta-episode (use prior)."""
        hidden = self.encoder.step(next_obs, action, reward, hidden)
        return self._features(hidden), hidden

    def encode_sequence(self, next_obs: Tensor, actions: Tensor, rewards: Tensor,
                        hidden: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Beliefs along meta-episodes in one nn.GRU call. next_obs (T, B, obs_dim), actions
        (T, B, act_dim), rewards (T, B, 1); hidden (B, H) or None (start of a meta-episode)
        -> (feat (T + 1, B, F), hiddens (T + 1, B, H)); row 0 is the belief before the first
        transition. feat[..., :latent_dim] is the posterior mean of z."""
        hs = self.encoder.sequence(next_obs, actions, rewards, hidden)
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

    def _log_prob(self, action: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
        z = (action - mean) * torch.exp(-log_std)
        return (-0.5 * z.pow(2) - log_std - _HALF_LOG_2PI).sum(-1)

    def act(self, obs: Tensor, feat: Tensor, instr: Tensor | None, deterministic: bool = False,
            noise: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """obs (B, obs_dim) normalised, feat (B, F) raw belief, instr (B, D) -> (action
        (B, act_dim) unclipped, logp (B,), value (B,)). deterministic: the action is the mean.
        noise (B, act_dim): the standard-normal draw to use (default: drawn here from torch's
        RNG), so that envs acted on in groups get the numbers one draw for all would give."""
        feat = self.policy_feat(feat)
        obs_feat = torch.cat([obs, feat], dim=-1)
        mean = self._action_mean(obs, feat, instr, obs_feat)
        # log N(mean + std * eps; mean, std) = -|eps|^2 / 2 - sum(log_std) - A log(2 pi) / 2:
        # fewer ops than _log_prob on the hot path; the value is the same. (Policy gradients
        # come from evaluate_actions, which scores a stored action.)
        log_std = self.action_log_std()
        norm = log_std.sum() + self.act_dim * _HALF_LOG_2PI
        if deterministic:
            action = mean
            logp = (-norm).expand(mean.shape[0])
        else:
            eps = torch.randn_like(mean) if noise is None else noise.to(mean)
            action = torch.addcmul(mean, torch.exp(log_std), eps)
            logp = -0.5 * (eps * eps).sum(-1) - norm
        return action, logp, self.critic(obs_feat).squeeze(-1)

    def evaluate_actions(self, obs: Tensor, feat: Tensor, instr: Tensor | None, action: Tensor
                         ) -> tuple[Tensor, Tensor, Tensor]:
        """obs (N, obs_dim), feat (N, F) raw belief, instr (N, D), action (N, act_dim) unclipped
        -> (logp (N,), entropy (N,) in nats, value (N,))."""
        feat = self.policy_feat(feat)
        obs_feat = torch.cat([obs, feat], dim=-1)
        mean = self._action_mean(obs, feat, instr, obs_feat)
        log_std = self.action_log_std()
        entropy = (0.5 + _HALF_LOG_2PI + log_std).sum().expand(obs.shape[0])
        return self._log_prob(action, mean, log_std), entropy, self.critic(obs_feat).squeeze(-1)

    def value(self, obs: Tensor, feat: Tensor, instr: Tensor | None = None) -> Tensor:
        """V(s, feat): obs (B, obs_dim), feat (B, F) -> (B,). instr is unused (the critic
        conditions on the belief, not the instruction)."""
        return self.critic(torch.cat([obs, self.policy_feat(feat)], dim=-1)).squeeze(-1)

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
