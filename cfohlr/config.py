"""Configuration: frozen dataclasses parsed by tyro, named presets and variants.

Every default records where it comes from: "paper" (the CFOHLR paper), "SDVT" (the ML10 settings
of SDVT, Lee et al. 2023, which CFOHLR builds on), "VariBAD" (Zintgraf et al.), or "ours" (a choice
made here for a 2-core CPU; see docs/method.md).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal, get_type_hints

from cfohlr import experimental
from cfohlr.experimental import ExperimentalConfig

BenchmarkName = Literal["smoke", "ml1", "ml10", "ml45"]
VariantName = Literal["cfohlr", "no_c2f", "no_hlc", "varibad", "gmvae", "sdvt", "ldm", "million"]
VARIANTS: tuple[str, ...] = ("cfohlr", "no_c2f", "no_hlc", "varibad", "gmvae", "sdvt", "ldm",
                             "million")
VIRTUAL_VARIANTS: tuple[str, ...] = ("sdvt", "ldm")
"""The variants that also train the policy on rewards the VAE's decoder gives (cfohlr.algo.virtual)."""


@dataclass(frozen=True)
class EnvConfig:
    """Which Meta-World tasks, and how a meta-episode is laid out."""

    benchmark: BenchmarkName = "ml10"
    """Task set: smoke (a few ML1 reach goals, short horizon), ml1, ml10 or ml45."""
    ml1_class: str = "reach-v3"
    """Meta-World class for the ml1 and smoke benchmarks (e.g. reach-v3, push-v3)."""
    benchmark_seed: int = 0
    """Seed of the Meta-World benchmark object (which 50 parametric goals each class has)."""
    smoke_instances: int = 4
    """How many goals of ml1_class the smoke benchmark keeps (train and test each)."""
    horizon: int = 500
    """H: steps per rollout (paper/Meta-World: 500)."""
    n_roll: int = 2
    """Rollouts per meta-episode on one task; the encoder memory spans all of them (paper: 2)."""
    n_envs: int = 10
    """B: environments stepped in lock-step, each on its own task (SDVT ML10: 10 processes)."""
    instances_per_category: int = 2
    """Tasks of one category in a training batch, so the local contrastive loss has negatives (ours)."""
    instructions_file: str | None = None
    """TOML/JSON file {class_name: instruction} overriding the packaged instructions."""

    @property
    def meta_episode_len(self) -> int:
        """Steps in one meta-episode (n_roll * H)."""
        return self.n_roll * self.horizon


@dataclass(frozen=True)
class ModelConfig:
    """Task encoder, decoders, coarse (experts) and fine (hypernetwork) policy, critic."""

    sentence_encoder: str = "all-MiniLM-L6-v2"
    """Frozen instruction encoder: all-MiniLM-L6-v2 (packaged, offline) or a local Hugging Face
    model path/name (e.g. distilbert-base-uncased, the paper's, if it is in your local cache)."""
    state_embed_dim: int = 32
    """Encoder input embedding of the state (VariBAD/SDVT: 32)."""
    action_embed_dim: int = 16
    """Encoder input embedding of the action (VariBAD/SDVT: 16)."""
    reward_embed_dim: int = 16
    """Encoder input embedding of the reward (VariBAD/SDVT: 16)."""
    gru_hidden: int = 256
    """GRU memory of the task encoder (SDVT ML10: 256)."""
    latent_dim: int = 5
    """Dimension of z (SDVT: 5 for ML10, 10 for ML45)."""
    n_components: int = 0
    """K_y, mixture components of q(y|h). 0 = the number of train categories (paper). varibad forces 1."""
    decoder_hidden: tuple[int, ...] = (64, 32)
    """Hidden sizes of the reward and state decoders (VariBAD: 64, 32)."""
    decode_state: bool = True
    """Also reconstruct s_{t+1} (VariBAD Meta-World setting: reward and state)."""
    n_experts: int = 4
    """K skill experts of the coarse policy (paper is vague; ours: 4, see docs/method.md)."""
    gate_logit_scale: float = 30.0
    """s in the expert gate alpha = softmax(s W e(instruction)): eq. 4 is s = 1; ours: 30, a gate
    temperature, because W e spreads over the experts by ~0.02 at initialisation (docs/method.md,
    "Why the gates stay flat")."""
    expert_hidden: tuple[int, ...] = (128, 128)
    """Hidden sizes of each expert MLP over the state embedding (ours)."""
    moe_dim: int = 64
    """Width of each expert's output O_MoE (ours)."""
    hyper_hidden: int = 64
    """Hidden width of the hypernetwork H(z) (ours)."""
    policy_hidden: tuple[int, ...] = (128, 128)
    """Hidden sizes of the MLP policy of the no_c2f / varibad / gmvae variants (VariBAD: 128, 128)."""
    critic_hidden: tuple[int, ...] = (128, 128)
    """Hidden sizes of the critic V(s, z) (VariBAD: 128, 128)."""
    init_log_std: float = 0.0
    """Initial state-independent log standard deviation of the Gaussian policy (ours; SDVT's
    init std 1.0 is the same)."""
    action_std_min: float = 0.0
    """Lower end of the policy's std, soft-clipped into [action_std_min, action_std_max] in
    log space (SDVT's DiagGaussian: 0.5); 0 with action_std_max 0 = unbounded (ours)."""
    action_std_max: float = 0.0
    """Upper end of the policy's std (SDVT: 1.5); 0 = unbounded (ours)."""
    belief_embed_dim: int = 0
    """Width of the tanh embedding, one per part, of the belief the policy and critic read: the
    posterior mean and log-variance, and the mixture weights q(y) when K_y > 1 (SDVT's
    policy_latent_embedding_dim / policy_prob_embedding_dim: 64). 0 = the raw features (ours)."""


@dataclass(frozen=True)
class PPOConfig:
    """PPO of experts, gate, hypernetwork and critic (the encoder is trained by the VAE loss only)."""

    lr: float = 7e-4
    """Adam learning rate (SDVT ML10: 7e-4)."""
    anneal_lr: bool = False
    """Decay the learning rate linearly from lr to 0 over train.total_env_steps, set at the start
    of each iteration from the env steps done (CleanRL's default; ours: off, as SDVT keeps it
    constant). The schedule follows train.total_env_steps, so changing that on --resume bends it."""
    clip: float = 0.1
    """Ratio clip epsilon (SDVT: 0.1)."""
    epochs: int = 5
    """Passes over each batch (SDVT: 5)."""
    minibatches: int = 4
    """Minibatches per epoch (ours; VariBAD uses 4 for MuJoCo)."""
    gamma: float = 0.99
    """Discount (SDVT: 0.99)."""
    gae_lambda: float = 0.9
    """GAE lambda (SDVT: 0.9)."""
    value_coef: float = 0.5
    """Weight of the value loss (VariBAD: 0.5)."""
    entropy_coef: float = 0.001
    """Entropy bonus (ours; small since the Gaussian std is learned)."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip (VariBAD: 0.5)."""
    clip_value: bool = True
    """Clip the value update like the ratio (VariBAD: True)."""
    norm_obs: bool = True
    """Running normalisation of observations fed to the policy (VariBAD: True)."""
    norm_belief: bool = False
    """Running normalisation of the belief features (posterior mean, log-variance, mixture
    weights) fed to the policy and critic (VariBAD: norm_latent_for_policy = True; ours: off, the
    setting of the shipped checkpoints; docs/method.md)."""
    norm_reward: bool = True
    """Running normalisation of rewards by the std of discounted returns (VariBAD: True)."""


@dataclass(frozen=True)
class VAEConfig:
    """Task-encoder objective: ELBO + lambda_HCR * L_HCR + lambda_LCR * L_LCR (paper eq. 9)."""

    lr: float = 3e-3
    """Adam learning rate of encoder and decoders (VariBAD: 1e-3; ours: 3e-3, docs/method.md)."""
    kl_weight: float = 0.1
    """Weight of each ELBO timestep's KL term against its reconstruction, which is summed over
    the decoded transitions (VariBAD's convention and value: kl_weight 0.1)."""
    kl_to: Literal["previous", "prior"] = "previous"
    """What the Gaussian (varibad) posterior's KL is taken against: "previous" = the posterior one
    transition earlier, N(0, I) before the first (VariBAD's default; the paper's "relative to the
    previous posterior"); "prior" = N(0, I) at every step. The mixture variants always take
    KL(q(z | h, y) || p(z | y)) weighted by q(y | h), plus KL(q(y | h) || uniform): SDVT's GMVAE,
    since a mixture has no closed-form KL to the previous mixture posterior (docs/method.md)."""
    reconstruction: Literal["sum", "mean"] = "sum"
    """How each ELBO timestep's reconstruction reduces its decoded transitions: "sum" = summed
    over them, the state error averaged over its dimensions (VariBAD's convention, eq. 3's sum
    over transitions); "mean" = averaged over them, the state error summed over its dimensions
    (our first version, which weighed the KL ~decode_timesteps times heavier)."""
    state_loss_coef: float = 1.0
    """Weight of the state reconstruction: squared error averaged over the observation's
    dimensions, summed over the decoded transitions (VariBAD: 1, mean over dimensions)."""
    reward_loss_coef: float = 1.0
    """Weight of the reward reconstruction: squared error summed over the decoded transitions
    (VariBAD: 1)."""
    lambda_hcr: float = 5.0
    """Weight of the holistic (category-level) contrastive loss against the ELBO averaged over
    ELBO timesteps (paper: not given; ours, docs/method.md)."""
    lambda_lcr: float = 5.0
    """Weight of the local (instance-level) contrastive loss (paper: not given; ours, as lambda_hcr)."""
    tau: float = 0.1
    """InfoNCE temperature (ours, the usual SimCLR value)."""
    infonce_form: Literal["paper", "standard"] = "paper"
    """'paper': denominators sum over negatives only, as eq. 7-8 are written; 'standard': the
    positive is in the denominator too (InfoNCE)."""
    contrastive_mean: Literal["per_category", "pooled"] = "per_category"
    """How the contrastive terms are averaged: "per_category" = as eq. 7-8 are printed (HCR: mean
    over each category's queries, then over categories; LCR: mean over each task's (query,
    positive) pairs, then over the category's tasks, then over categories); "pooled" = one mean
    over all queries / all pairs (our first version)."""
    similarity: Literal["cosine", "dot"] = "cosine"
    """Similarity of the contrastive losses, divided by tau: "cosine" (ours, the SimCLR form) or
    "dot", the dot product eq. 7-8 print. With the negatives-only denominator the dot form is
    unbounded below (scaling the latents up lowers it without limit), so cosine is the default
    (docs/method.md)."""
    buffer_meta_episodes: int = 100
    """How many recent meta-episodes the VAE buffer holds."""
    batch_meta_episodes: int = 20
    """Meta-episodes per VAE update."""
    updates_per_iter: int = 8
    """VAE gradient steps per training iteration of n_envs meta-episodes (ours: 8 per 10k env
    steps, VariBAD's ratio of ~5-9; docs/method.md)."""
    elbo_timesteps: int = 64
    """Latent time steps sampled per meta-episode for the ELBO and the contrastive losses (ours:
    decoding every step from every latent is quadratic in T)."""
    decode_timesteps: int = 64
    """Transitions decoded per sampled latent (ours)."""
    reduction: Literal["ours", "varibad", "sdvt"] = "ours"
    """How the ELBO's terms reduce over the M sampled ELBO timesteps, the D decoded transitions
    and the B meta-episodes of a batch (the state error is averaged over its dimensions in
    "varibad" and "sdvt"):
    "ours" = each ELBO timestep's reconstruction reduced over D as `reconstruction` says, plus
    kl_weight x its KL, then the mean over M and B (the shipped checkpoints' objective);
    "varibad" = lmzintgraf/varibad's `compute_loss` with vae_avg_elbo_terms and
    vae_avg_reconstruction_terms off: reconstruction summed over M and D, averaged over B; KL
    summed over M and over B (so the KL weighs B times its kl_weight against one meta-episode's
    reconstruction);
    "sdvt" = the same code with both averaging flags on, as SDVT's ML10 configs set them:
    reconstruction and KL averaged over M, D and B. SDVT's GMVAE averages its KL over the batch
    (gauss and cat coefficients 1, so kl_weight 1); SDVT's VariBAD config (args_ml10_VariBAD.py)
    sums it over its 10 trajectories with kl_weight 0.1, which is kl_weight 1 here at a batch of 10.
    `reconstruction` applies to "ours" only."""
    grad_clip: float = 0.0
    """Clip the gradient norm of each VAE part (encoder, prior, reward decoder, state decoder,
    task decoder) to this value before each VAE step, each part on its own as VariBAD and SDVT
    do (their encoder_max_grad_norm / decoder_max_grad_norm: 1.0); 0 = no clipping (ours, the
    shipped checkpoints)."""
    tbptt: int = 0
    """Truncated backpropagation through time in the VAE update: the GRU's hidden state is
    detached every this many transitions of a meta-episode, so no gradient reaches further back
    than the last cut (VariBAD and SDVT: tbptt_stepsize 50); 0 = backpropagate through the whole
    meta-episode (ours, the shipped checkpoints). The forward pass, hence the beliefs, is the same."""
    decoder_next_state: bool = False
    """The reward decoder also reads s_{t+1}: input [z, e_s(s_t), e_a(a_t), e_s(s_{t+1})] with
    one state embedding shared by s_t and s_{t+1} (VariBAD and SDVT: [z, s_{t+1}, a_t, s_t]);
    False = [z, e_s(s_t), e_a(a_t)] (ours, the shipped checkpoints). It changes the reward
    decoder's first layer, so it must be known when the agent is built
    (cfohlr.models.decoder.build_reward_decoder)."""
    decoder_dropout: float | None = 0.0
    """Dropout probability on the decoders' non-latent inputs (the embeddings of s_t, a_t and,
    with decoder_next_state, s_{t+1}), drawn independently for every decoded (latent,
    transition) pair while training; off in eval mode (SDVT: dropout_rate 0.7; VariBAD and
    SDVT's VariBAD config: 0; the shipped checkpoints: 0). None = the reference config of the
    variant (`Config.decoder_dropout_rate`): 0.7 for the mixture variants (SDVT's
    args_ml10_SDVT.py) and ldm (args_ml10_LDM.py), 0 for varibad (SDVT's
    args_ml10_VariBAD.py); the ml1 / ml10 / ml45 presets. sdvt and ldm read 0 as None too."""


@dataclass(frozen=True)
class VirtualConfig:
    """Rewards the VAE imagines (the sdvt and ldm variants only; cfohlr.algo.virtual).

    sdvt (SDVT's virtual training): an iteration is virtual with a probability that grows with
    the env steps; each env of it then gets one mixture weight w ~ Dir(running mean of q(y | h))
    and its rewards from the reward decoder under z ~ q(z | h_t, y = w). ldm (LDM's latent
    dynamics mixture): a share of the envs of every iteration gets rewards from the decoder under
    a per-step mixture of the other envs' latents. Either way the env is stepped for real and
    only real meta-episodes enter the VAE buffer."""

    ratio: float | None = None
    """sdvt: the probability that an iteration is virtual at step 0 (SDVT: 0); ldm: the share
    of each iteration's envs that are mixture envs, rounded, at least 1 (SDVT's Meta-World LDM
    config: 0.1). None = the variant's reference value."""
    ratio_per_1e8: float | None = None
    """sdvt: growth of that probability per 1e8 env steps (SDVT: 0.05 on ML10, 0.025 on ML45;
    None = the benchmark's, ML10's on ml1 and smoke). Read by schedule "sdvt" only."""
    schedule: Literal["sdvt", "budget"] = "sdvt"
    """sdvt: "sdvt" = min(1, ratio + ratio_per_1e8 * env_steps / 1e8), SDVT's schedule (at this
    project's budgets at most ~1% of iterations are virtual); "budget" = the same line stretched
    to reach, at train.total_env_steps, the probability SDVT's reaches at the end of its own
    budget (ML10: 0.125 at 2.5e8 steps; ML45: 0.1 at 4e8)."""
    beta: float = 1.0
    """ldm: extrapolation of the mixing weights, beta * Dir(1) - (beta - 1) / n over the n normal
    envs (LDM: 1 on cheetah-vel and ant-dir, 2 on ant-goal)."""


@dataclass(frozen=True)
class MillionConfig:
    """Million's setting (the million variant only; cfohlr.million_train). Its transformer and
    V-MPO constants are the reference's (cfohlr.models.gated_transformer, cfohlr.algo.vmpo)."""

    goal_in_instruction: bool = True
    """Million's setting: the word `goal_pos` of its instructions reads the task's hidden goal,
    so nothing is left to infer (runs labelled "goal given", never ranked with goal-hidden
    ones). Off (`--million.no-goal-in-instruction`): `goal_pos` is left out, the run is
    goal-hidden and comparable to cfohlr, and no longer exactly Million (docs/method.md)."""
    action_repeat: int = 2
    """Env steps per agent step, the action sent again each time; rewards summed, success if
    any step succeeds; the budget counts env steps (Million: 2)."""


@dataclass(frozen=True)
class TrainConfig:
    """How long to train."""

    total_env_steps: int = 20_000_000
    """Environment steps to train for."""


@dataclass(frozen=True)
class LaunchConfig:
    """How a run is launched: where it runs, the processes and threads that step and update, how
    often it saves. Not what it learns from, so outside a run's identity: free on --resume, never
    a setting in the report or card. The one definition of a launch field (issue 33)."""

    device: str = "cpu"
    """cpu or cuda."""
    n_workers: int = 2
    """Worker processes of the sampler (0 = step every env in the main process). 2 = the cores here.
    The ray backend shares them among its actors (an actor with fewer than 2 steps in-process)."""
    backend: Literal["local", "ray"] = "local"
    """Who collects the meta-episodes: local = this machine's shared-memory sampler (n_workers
    processes); ray = Ray actors, each running whole meta-episodes on its envs with a copy of the
    acting agent (needs the distributed extra; RAY_ADDRESS or `ray start` for a cluster)."""
    ray_actors: int = 0
    """Rollout actors of the ray backend (each owns a group of the env.n_envs envs and steps them
    in its share of n_workers sampler processes); 0 = one per node of the Ray cluster, at most
    env.n_envs."""
    checkpoint_every: int = 10
    """Save a checkpoint every N iterations (and always at the end or on SIGINT/SIGTERM)."""
    torch_threads: int = 1
    """Torch threads in the main process while stepping; 1 keeps the cores for the env workers."""
    update_threads: int = 0
    """Torch threads for the PPO and VAE updates, when the env workers idle; 0 = all cores. Use 1
    when several runs share the machine (oversubscribed torch threads spin and slow everyone)."""


@dataclass(frozen=True)
class Config:
    """Everything one training run needs; written to config.json in each checkpoint."""

    variant: VariantName = "cfohlr"
    """cfohlr (all parts), no_c2f (MLP policy on [s, z]), no_hlc (no contrastive losses), varibad
    (Gaussian latent, no contrastive losses, MLP policy), gmvae (mixture latent, no contrastive
    losses, MLP policy), sdvt (gmvae + SDVT's occupancy loss, dispersion layer and virtual
    training), ldm (varibad + LDM's latent dynamics mixture), million (Million's gated
    transformer over GloVe instruction words and observations, trained by V-MPO; no VAE)."""
    seed: int = 0
    """Seed of torch, numpy and the task sampling."""
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    virtual: VirtualConfig = field(default_factory=VirtualConfig)
    """Virtual rewards of the sdvt and ldm variants (any other variant refuses a change here)."""
    million: MillionConfig = field(default_factory=MillionConfig)
    """Million's setting (the million variant only; any other variant refuses a change here)."""
    experimental: ExperimentalConfig = field(default_factory=ExperimentalConfig)
    """Research levers, all off by default; none is the paper's method (cfohlr/experimental/)."""
    launch: LaunchConfig = field(default_factory=LaunchConfig)
    """How the run is launched (device, processes, threads, saves), not what it learns from."""

    # Derived switches of the variant (design.md: the ablations are the same code with parts off).
    @property
    def use_c2f(self) -> bool:
        """Coarse experts + hypernetwork fine head (else one MLP policy on [s, z])."""
        return self.variant in ("cfohlr", "no_hlc")

    @property
    def use_hlc(self) -> bool:
        """Holistic and local contrastive losses on the task representation."""
        return self.variant in ("cfohlr", "no_c2f")

    @property
    def use_mixture(self) -> bool:
        """Gaussian-mixture latent (else the single-Gaussian VariBAD latent)."""
        return self.variant not in ("varibad", "ldm", "million")

    @property
    def goal_given(self) -> bool:
        """The agent is given the hidden goal: the experimental oracle, or million with the goal
        in its instruction (Million's setting). Such runs are labelled and never ranked with
        goal-hidden ones."""
        return (experimental.goal_observable(self.experimental)
                or (self.variant == "million" and self.million.goal_in_instruction))

    @property
    def virtual_kind(self) -> str | None:
        """"sdvt" or "ldm" for the variants trained on decoder rewards too, else None."""
        return self.variant if self.variant in VIRTUAL_VARIANTS else None

    @property
    def reward_decoder_next_state(self) -> bool:
        """The reward decoder reads s_{t+1}: vae.decoder_next_state, always for sdvt and ldm (their
        references decode r from (z, s_{t+1}, a_t, s_t), virtual rewards included)."""
        return self.vae.decoder_next_state or self.virtual_kind is not None

    @property
    def use_language(self) -> bool:
        """The instruction embedding feeds the expert gate."""
        return self.use_c2f

    @property
    def decoder_dropout_rate(self) -> float:
        """vae.decoder_dropout, with None resolved to the variant's reference config: SDVT's 0.7
        for the mixture variants and ldm (args_ml10_LDM.py), 0 for varibad (SDVT's VariBAD config
        has no dropout)."""
        rate = self.vae.decoder_dropout
        if rate == 0.0 and self.virtual_kind is not None:
            # The dropout is one of SDVT's and LDM's parts (their configs tie 0.7 to the
            # method), so the field's default 0 counts as unset for them.
            rate = None
        if rate is not None:
            return rate
        return SDVT_DECODER_DROPOUT if self.variant != "varibad" else 0.0

    @property
    def steps_per_iter(self) -> int:
        """Env steps collected per training iteration (n_envs meta-episodes)."""
        return self.env.n_envs * self.env.meta_episode_len

    def n_components_for(self, n_train_categories: int) -> int:
        """K_y for a benchmark with this many train categories."""
        if not self.use_mixture:
            return 1
        return self.model.n_components or n_train_categories


def _replace(cfg, **changes):
    return dataclasses.replace(cfg, **changes)


SDVT_DECODER_DROPOUT = 0.7
"""SDVT's dropout_rate on the decoders' state and action embeddings (args_ml10_SDVT.py)."""


def _reference_vae(vae: VAEConfig, env_steps_per_iter: int) -> VAEConfig:
    """The VAE settings of the configs the paper's comparison ran (issue 32; docs/method.md,
    "The references' VAE settings"): SDVT's args_ml10_SDVT.py for the mixture variants and its
    args_ml10_VariBAD.py for varibad, which differ only in the decoders' dropout
    (decoder_dropout None: the variant's). Means over ELBO timesteps, decodes and trajectories;
    reward x10, state x1000, KL x1; lr 1e-3; gradient clip 1.0; TBPTT 50; 1,000 trajectories in
    the buffer, batches of 10; 100 x 100 ELBO terms x decodes; s_{t+1} in the reward decoder;
    10 VAE updates per 50,000 env steps (at least one per iteration)."""
    return _replace(vae, reduction="sdvt", reward_loss_coef=10.0, state_loss_coef=1000.0,
                    kl_weight=1.0, lr=1e-3, grad_clip=1.0, tbptt=50, buffer_meta_episodes=1000,
                    batch_meta_episodes=10, elbo_timesteps=100, decode_timesteps=100,
                    decoder_next_state=True, decoder_dropout=None,
                    updates_per_iter=max(1, round(10 * env_steps_per_iter / 50_000)))


def _presets() -> dict[str, Config]:
    base = Config()
    smoke = Config(
        env=EnvConfig(benchmark="smoke", horizon=40, n_envs=4, instances_per_category=2),
        model=_replace(base.model, gru_hidden=32, expert_hidden=(32,), moe_dim=16, policy_hidden=(32,),
                       critic_hidden=(32,), hyper_hidden=16, n_experts=2),
        vae=_replace(base.vae, buffer_meta_episodes=8, batch_meta_episodes=4, elbo_timesteps=8,
                     decode_timesteps=8, updates_per_iter=1),
        ppo=_replace(base.ppo, minibatches=2, epochs=2),
        train=TrainConfig(total_env_steps=4 * 80 * 4),
        launch=LaunchConfig(n_workers=0, checkpoint_every=2),
    )
    # The benchmark presets take the VAE of the references' configs (_reference_vae, decoders
    # 64-64-32); the shipped checkpoints were trained before, with VAEConfig's defaults (their
    # config.json says so).
    ref_model = _replace(base.model, decoder_hidden=(64, 64, 32))
    ml1 = Config(
        # One class in 1.5M steps (ours): 5 envs make 300 PPO iterations instead of 150, and clip
        # 0.2 lets each move further (docs/method.md). One class has one instruction, so the gate
        # is a constant mix with no classes to tell apart: eq. 4 as printed (s = 1), as the ML1
        # results were measured.
        env=EnvConfig(benchmark="ml1", ml1_class="reach-v3", n_envs=5, instances_per_category=5),
        model=_replace(ref_model, gate_logit_scale=1.0),
        ppo=_replace(base.ppo, minibatches=8, clip=0.2),
        vae=_reference_vae(base.vae, 5 * 1000),
        train=TrainConfig(total_env_steps=1_500_000),
    )
    ml10 = Config(model=ref_model, vae=_reference_vae(base.vae, base.env.n_envs * 1000),
                  train=TrainConfig(total_env_steps=20_000_000))
    ml45 = Config(
        env=EnvConfig(benchmark="ml45", n_envs=15, instances_per_category=1),
        model=_replace(ref_model, latent_dim=10),  # SDVT ML45: latent 10
        vae=_reference_vae(base.vae, 15 * 1000),
        train=TrainConfig(total_env_steps=50_000_000),
    )
    return {"smoke": smoke, "ml1": ml1, "ml10": ml10, "ml45": ml45}


PRESETS: dict[str, Config] = _presets()


def preset(name: str) -> Config:
    """The named preset; raises ValueError naming the valid ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None


def to_dict(cfg: Config) -> dict:
    """Plain dict (JSON-ready) of a config."""
    return dataclasses.asdict(cfg)


def from_dict(d: dict[str, Any]) -> Config:
    """Inverse of to_dict; unknown keys raise ValueError (a config of a newer format)."""

    def build(cls: type, data: dict[str, Any]) -> Any:
        if not isinstance(data, dict):
            raise ValueError(f"{cls.__name__} must be a JSON object, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields {sorted(unknown)}")
        hints = get_type_hints(cls)
        kwargs = {}
        for key, value in data.items():
            sub = hints[key]
            if dataclasses.is_dataclass(sub):
                kwargs[key] = build(sub, value)
            elif isinstance(value, list):
                kwargs[key] = tuple(value)
            else:
                kwargs[key] = value
        return cls(**kwargs)

    return build(Config, d)


# ---------------------------------------------------------------- validation
class ConfigError(ValueError):
    """A config value out of its range or of the wrong type; the message is one line."""


# Ranges of the numeric fields: (low, high, low_exclusive). Fields not named here get the
# generic checks only (the annotated type; floats finite).
_RANGES: dict[str, tuple[float | None, float | None, bool]] = {
    "seed": (0, 2**32 - 1, False),  # numpy's seed range
    "env.benchmark_seed": (0, 2**32 - 1, False),
    "env.smoke_instances": (1, 50, False),  # Meta-World has 50 goals per class
    "env.horizon": (1, 500, False),  # Meta-World's max_path_length
    "env.n_roll": (1, None, False),
    "env.n_envs": (1, None, False),
    "env.instances_per_category": (1, None, False),
    "model.state_embed_dim": (1, None, False),
    "model.action_embed_dim": (1, None, False),
    "model.reward_embed_dim": (1, None, False),
    "model.gru_hidden": (1, None, False),
    "model.latent_dim": (1, None, False),
    "model.n_components": (0, None, False),
    "model.n_experts": (1, None, False),
    "model.gate_logit_scale": (0, None, True),
    "model.moe_dim": (1, None, False),
    "model.hyper_hidden": (1, None, False),
    "model.action_std_min": (0, None, False),
    "model.action_std_max": (0, None, False),
    "model.belief_embed_dim": (0, None, False),
    "ppo.lr": (0, None, True),
    "ppo.clip": (0, None, True),
    "ppo.epochs": (1, None, False),
    "ppo.minibatches": (1, None, False),
    "ppo.gamma": (0, 1, False),
    "ppo.gae_lambda": (0, 1, False),
    "ppo.value_coef": (0, None, False),
    "ppo.entropy_coef": (0, None, False),
    "ppo.max_grad_norm": (0, None, True),
    "vae.lr": (0, None, True),
    "vae.kl_weight": (0, None, False),
    "vae.state_loss_coef": (0, None, False),
    "vae.reward_loss_coef": (0, None, False),
    "vae.lambda_hcr": (0, None, False),
    "vae.lambda_lcr": (0, None, False),
    "vae.tau": (0, None, True),
    "vae.buffer_meta_episodes": (1, None, False),
    "vae.batch_meta_episodes": (1, None, False),
    "vae.updates_per_iter": (1, None, False),
    "vae.elbo_timesteps": (1, None, False),
    "vae.decode_timesteps": (1, None, False),
    "vae.grad_clip": (0, None, False),
    "vae.tbptt": (0, None, False),
    "vae.decoder_dropout": (0, 1, False),
    "train.total_env_steps": (1, None, False),
    "virtual.ratio": (0, 1, False),
    "virtual.ratio_per_1e8": (0, None, False),
    "virtual.beta": (0, None, True),
    "million.action_repeat": (1, None, False),
    "launch.n_workers": (0, None, False),
    "launch.ray_actors": (0, None, False),
    "launch.checkpoint_every": (1, None, False),
    "launch.torch_threads": (1, None, False),
    "launch.update_threads": (0, None, False),
    **experimental.ranges(),
}


def _parse_value(text: str, hint: Any) -> Any:
    """A command-line value for a config field of annotation `hint` (bool, int, float, str,
    Literal, tuple of ints written "64,64,32")."""
    import types
    import typing

    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType) and type(None) in typing.get_args(hint):
        if text.lower() == "none":
            return None
        (inner,) = [a for a in typing.get_args(hint) if a is not type(None)]
        return _parse_value(text, inner)
    if hint is bool:
        if text.lower() not in ("true", "false", "1", "0"):
            raise SystemExit(f"expected true or false, got {text!r}")
        return text.lower() in ("true", "1")
    if hint is int:
        return int(text)
    if hint is float:
        return float(text)
    if origin is tuple:
        return tuple(int(v) for v in text.split(",") if v)
    if origin is typing.Literal or hint is str:
        return text
    raise SystemExit(f"cannot parse a value for a field of type {hint}")


def with_fields(cfg: Config, overrides: dict[str, Any]) -> Config:
    """cfg with "section.field" (or "field") -> value replaced, validated; string values are
    parsed by the field's annotation (benchmarks' and tests' `key=value` overrides; the CLI
    parses with tyro). Unknown names raise SystemExit."""
    data = to_dict(cfg)
    for key, value in overrides.items():
        *path, name = key.split(".")
        node, cls = data, Config
        for part in path:
            if part not in node or not isinstance(node[part], dict):
                raise SystemExit(f"unknown config section {part!r} in {key!r}")
            cls = get_type_hints(cls)[part]
            node = node[part]
        if name not in node:
            raise SystemExit(f"unknown config field {key!r}")
        node[name] = _parse_value(value, get_type_hints(cls)[name]) if isinstance(value, str) \
            else value
    return validate(from_dict(data))


def _type_problem(value: Any, hint: Any) -> str | None:
    """Why `value` does not fit the annotation `hint` (None when it fits or hint is exotic)."""
    import types
    import typing

    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        return None if value in args else f"must be one of {', '.join(map(repr, args))}"
    if origin in (typing.Union, types.UnionType):
        fits = [a for a in args if _type_problem(value, a) is None]
        return None if fits else f"must be {' or '.join(getattr(a, '__name__', str(a)) for a in args)}"
    if origin is tuple:
        if not isinstance(value, tuple | list):
            return "must be a list of sizes"
        inner = args[0] if args else Any
        bad = [v for v in value if _type_problem(v, inner) is not None]
        return f"must be a list of {getattr(inner, '__name__', inner)}" if bad else None
    if hint is type(None):
        return None if value is None else "must be null"
    if hint is bool:
        return None if isinstance(value, bool) else "must be true or false"
    if hint is int:
        return None if isinstance(value, int) and not isinstance(value, bool) else "must be an integer"
    if hint is float:
        return (None if isinstance(value, int | float) and not isinstance(value, bool)
                else "must be a number")
    if hint is str:
        return None if isinstance(value, str) else "must be a string"
    return None


def _range_problem(value: float, rule: tuple[float | None, float | None, bool]) -> str | None:
    low, high, low_exclusive = rule
    if low is not None and (value <= low if low_exclusive else value < low):
        return f"must be {'>' if low_exclusive else '>='} {low:g}"
    if high is not None and value > high:
        return f"must be <= {high:g}" if low is None else f"must be in [{low:g}, {high:g}]"
    return None


def config_problems(cfg: Config, classes: tuple[str, ...] | None = None) -> list[str]:
    """Every out-of-range or mistyped value of `cfg`, one line each ("env.n_envs = 0: must be
    >= 1 (--env.n-envs)"); empty when the config is valid. `classes`, when given, are the known
    Meta-World class names that env.ml1_class must be one of. Builds nothing."""
    import math
    import re

    problems: list[str] = []

    def report(key: str, value: Any, why: str) -> None:
        flag = "--" + key.replace("_", "-")
        problems.append(f"{key} = {value!r}: {why} ({flag})")

    def walk(obj: Any, prefix: str) -> None:
        hints = get_type_hints(type(obj))
        for f in dataclasses.fields(obj):
            key, value = prefix + f.name, getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                walk(value, key + ".")
                continue
            why = _type_problem(value, hints.get(f.name, Any))
            if why is None and isinstance(value, float) and not math.isfinite(value):
                why = "must be finite"
            if why is None and key in _RANGES and isinstance(value, int | float) \
                    and not isinstance(value, bool):
                why = _range_problem(value, _RANGES[key])
            if why is None and f.name.endswith("_hidden") and isinstance(value, tuple | list):
                if any(v < 1 for v in value):
                    why = "every layer size must be >= 1"
            if why is not None:
                report(key, value, why)

    walk(cfg, "")
    if not problems:
        if not re.fullmatch(r"cpu|cuda(:\d+)?", str(cfg.launch.device)):
            report("launch.device", cfg.launch.device, "must be cpu, cuda or cuda:N")
        lo, hi = cfg.model.action_std_min, cfg.model.action_std_max
        if (lo, hi) != (0.0, 0.0) and not 0 < lo < hi:
            report("model.action_std_min", lo,
                   f"with action_std_max = {hi:g} needs 0 < min < max (both 0: unbounded)")
        problems += _virtual_problems(cfg) + _million_problems(cfg)
        if not cfg.model.decoder_hidden:
            report("model.decoder_hidden", cfg.model.decoder_hidden, "needs at least one layer")
        if (classes is not None and cfg.env.benchmark in ("ml1", "smoke")
                and cfg.env.ml1_class not in classes):
            report("env.ml1_class", cfg.env.ml1_class,
                   "not a Meta-World class (e.g. reach-v3, push-v3; all 50 are in "
                   "cfohlr/tasks/instructions.toml)")
    return problems


def _virtual_problems(cfg: Config) -> list[str]:
    """The virtual.* section set on a variant without virtual rewards, or a variant with them on
    a collector that cannot give them (the ray backend)."""
    if cfg.virtual_kind is None:
        changed = [k for k, v in dataclasses.asdict(cfg.virtual).items()
                   if v != getattr(VirtualConfig(), k)]
        return [f"virtual.{changed[0]} is set for variant {cfg.variant}: only sdvt and ldm train "
                f"on virtual rewards (--variant sdvt or ldm, or drop --virtual.*)"] if changed else []
    defaults = VirtualConfig()
    foreign = (["beta"] if cfg.virtual_kind == "sdvt" else ["ratio_per_1e8", "schedule"])
    for name in foreign:
        if getattr(cfg.virtual, name) != getattr(defaults, name):
            other = "ldm" if cfg.virtual_kind == "sdvt" else "sdvt"
            return [f"virtual.{name} is {other}'s setting, not {cfg.virtual_kind}'s "
                    f"(drop --virtual.{name.replace('_', '-')})"]
    if cfg.virtual_kind == "ldm" and cfg.virtual.ratio == 0:
        return ["virtual.ratio = 0 for ldm: it mixes at least one env per iteration (the share "
                "is rounded, at least 1); --variant varibad is ldm with none"]
    if cfg.virtual_kind == "ldm" and cfg.env.n_envs < 2:
        return ["env.n_envs = 1: ldm mixes the latents of the other envs of an iteration, so it "
                "needs at least 2 (--env.n-envs)"]
    if cfg.launch.backend == "ray":
        return [f"launch.backend = 'ray': variant {cfg.variant}'s virtual rewards need the local "
                "collector, which steps every env in this process (--launch.backend local)"]
    return []


def _million_problems(cfg: Config) -> list[str]:
    """The million.* section set on another variant, or million on a setting it cannot run."""
    if cfg.variant != "million":
        changed = [k for k, v in dataclasses.asdict(cfg.million).items()
                   if v != getattr(MillionConfig(), k)]
        return [f"million.{changed[0]} is set for variant {cfg.variant}: only million reads it "
                "(--variant million, or drop --million.*)"] if changed else []
    repeat = cfg.million.action_repeat
    if cfg.env.horizon % repeat:
        return [f"env.horizon = {cfg.env.horizon}: million's rollouts end on an agent step, so "
                f"the horizon must be a multiple of million.action_repeat = {repeat} "
                "(--env.horizon or --million.action-repeat)"]
    if cfg.launch.backend == "ray":
        return ["launch.backend = 'ray': million's transformer acts on every env in this process "
                "(--launch.backend local)"]
    return []


def validate(cfg: Config, classes: tuple[str, ...] | None = None) -> Config:
    """`cfg` itself when config_problems finds nothing; else raises ConfigError naming the first
    problem (and how many more)."""
    problems = config_problems(cfg, classes)
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise ConfigError(problems[0] + more)
    return cfg
