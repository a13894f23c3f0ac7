"""Configuration: frozen dataclasses parsed by tyro, named presets and variants.

Every default records where it comes from: "paper" (the CFOHLR paper), "SDVT" (the ML10 settings
of SDVT, Lee et al. 2023, which CFOHLR builds on), "VariBAD" (Zintgraf et al.), or "ours" (a choice
made here for a 2-core CPU; see docs/method.md).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

BenchmarkName = Literal["smoke", "ml1", "ml10", "ml45"]
VariantName = Literal["cfohlr", "no_c2f", "no_hlc", "varibad", "gmvae"]
VARIANTS: tuple[str, ...] = ("cfohlr", "no_c2f", "no_hlc", "varibad", "gmvae")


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
    n_workers: int = 2
    """Worker processes of the sampler (0 = step every env in the main process). 2 = the cores here."""
    instances_per_category: int = 2
    """Tasks of one category in a training batch, so the local contrastive loss has negatives (ours)."""
    instructions_file: str | None = None
    """TOML/JSON file {class_name: instruction} overriding the packaged instructions."""
    hide_objects: bool = False
    """Zero the object slots of every observation (positions and quaternions of the objects, now
    and one frame before). For classes whose reward ignores the objects (reach): Meta-World draws
    the puck's position per task, so in the observation it names the train task and lets policy
    and decoder memorise goals instead of inferring them from rewards (ours; off = Meta-World's
    observation, the paper's)."""
    goal_observable: bool = False
    """Oracle setting for calibration, not meta-RL: put the goal into the observation (Meta-World's
    non-partially-observable envs), so nothing is left to infer. Off = the benchmarks' goal-hidden
    envs (the paper's)."""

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
    reward_decoder_input: Literal["transition", "next_state"] = "transition"
    """What the reward decoder reads besides z: "transition" = (s_t, a_t) (ours, the first
    version), "next_state" = s_{t+1} only (VariBAD's default: input_prev_state and input_action
    off), which leaves it the reward's function of where the hand ended up, not the dynamics."""
    policy_belief: Literal["posterior", "posterior+gru", "posterior+goal"] = "posterior"
    """What the policy and critic read of the belief: "posterior" = the posterior's moments
    (VariBAD, the paper's z_t), "posterior+gru" = those and the encoder's GRU state (H values,
    detached, so still no policy gradient into the encoder). On ML1 reach the varibad GRU state
    reads out the hidden goal about twice as well as its 5-d posterior (benchmarks/belief_probe.py,
    docs/benchmarks.md): the KL term squeezes the posterior toward the prior.
    "posterior+goal" = the moments and the task decoder's read-out of the posterior mean (the
    belief's goal estimate, 3 values in train-goal standard units; after VariBAD's
    `pass_belief_to_policy`). Needs vae.task_loss_coef > 0; the true goal is never an input (on
    ML1 reach it did not raise mean-action success, docs/benchmarks.md)."""
    decode_state: bool = True
    """Also reconstruct s_{t+1} (VariBAD Meta-World setting: reward and state)."""
    n_experts: int = 4
    """K skill experts of the coarse policy (paper is vague; ours: 4, see docs/method.md)."""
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
    """Initial state-independent log standard deviation of the Gaussian policy (ours)."""


@dataclass(frozen=True)
class PPOConfig:
    """PPO of experts, gate, hypernetwork and critic (the encoder is trained by the VAE loss only)."""

    lr: float = 7e-4
    """Adam learning rate (SDVT ML10: 7e-4)."""
    anneal_lr: bool = False
    """Decay the learning rate linearly from lr to 0 over train.total_env_steps, set at the start
    of each iteration from the env steps done (CleanRL's default; ours: off, SDVT keeps it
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
    info_gain_coef: float = 0.0
    """Reward bonus per nat of belief change, KL(b_{t+1} || b_t), added to the raw reward the
    policy is trained on (not to what the VAE reconstructs). Rewards transitions that teach the
    encoder about the task, i.e. probing (ours; 0 = off, the paper's objective)."""
    success_bonus: float = 0.0
    """Reward bonus per step at which the env reports success, added to the raw reward the policy
    is trained on (not to what the VAE reconstructs, nor to logged returns). Meta-World's reach
    reward is still ~92-100% of its maximum 5-7 cm from the goal, where success (<= 5 cm) is not
    reached, so the reward alone barely tells a policy parked there to go on; the bonus makes the
    success region pay (ours; 0 = off, the paper's and Meta-World's reward; on ML1 reach it did
    not raise mean-action success, docs/benchmarks.md)."""
    target_distance_coef: float = 0.0
    """Reward penalty per metre of Meta-World's info["obj_to_target"] (the distance of what the
    task moves to the goal: the gripper for reach, the object otherwise), per step, on the raw
    reward the policy is trained on (not what the VAE reconstructs, nor logged returns). Reach's
    reward is flat inside the 5 cm success ball, and so is the success bonus: nothing in either
    pulls a hand that sits at the ball's edge to its centre, and a mean action parked at the
    edge misses half the time. The penalty has a slope everywhere, so the policy's resting point
    should move to where it believes the goal is. It uses the hidden goal in training only
    (ours; 0 = off, the paper's and Meta-World's reward; on ML1 reach K = 20 lifted cfohlr's
    mean-action train success to 83% over three seeds, docs/benchmarks.md)."""
    norm_obs: bool = True
    """Running normalisation of observations fed to the policy (VariBAD: True)."""
    norm_belief: bool = False
    """Running normalisation of the belief features (posterior mean, log-variance, mixture
    weights) fed to the policy and critic (VariBAD: norm_latent_for_policy = True; ours: off,
    since it did not change ML1-reach success at 1.5M steps, docs/benchmarks.md, and the
    shipped ML10 runs were trained without it)."""
    norm_reward: bool = True
    """Running normalisation of rewards by the std of discounted returns (VariBAD: True)."""


@dataclass(frozen=True)
class VAEConfig:
    """Task-encoder objective: ELBO + lambda_HCR * L_HCR + lambda_LCR * L_LCR (paper eq. 9)."""

    lr: float = 3e-3
    """Adam learning rate of encoder and decoders (VariBAD: 1e-3; ours: 3e-3, which fits the
    reward 4x better after 400 updates on logged ML1-reach meta-episodes, docs/benchmarks.md)."""
    kl_weight: float = 0.1
    """Weight of the KL terms of the ELBO (SDVT: 0.1)."""
    state_loss_coef: float = 1.0
    """Weight of the state reconstruction (VariBAD: 1)."""
    reward_loss_coef: float = 1.0
    """Weight of the reward reconstruction (VariBAD: 1)."""
    task_loss_coef: float = 0.0
    """Weight of a task decoder p(goal | z): an MLP from the sampled z_t to the task's hidden goal
    position (standardised over the train goals; squared error summed over x, y, z), VariBAD's
    `decode_task` option. It supervises the encoder with the goal during training only; the
    policy never sees the goal (with model.policy_belief = "posterior+goal" it sees the decoder's
    estimate from the belief) and evaluation runs without it (ours; 0 = off, the paper's
    objective, which infers the goal from reward and state reconstruction alone)."""
    lambda_hcr: float = 0.1
    """Weight of the holistic (category-level) contrastive loss (paper: not given; ours)."""
    lambda_lcr: float = 0.1
    """Weight of the local (instance-level) contrastive loss (paper: not given; ours)."""
    tau: float = 0.1
    """InfoNCE temperature (ours, the usual SimCLR value)."""
    infonce_form: Literal["paper", "standard"] = "paper"
    """'paper': denominators sum over negatives only, as eq. 7-8 are written; 'standard': the
    positive is in the denominator too (InfoNCE)."""
    buffer_meta_episodes: int = 100
    """How many recent meta-episodes the VAE buffer holds."""
    batch_meta_episodes: int = 20
    """Meta-episodes per VAE update."""
    updates_per_iter: int = 8
    """VAE gradient steps per training iteration of n_envs meta-episodes (ours: 8 per 10k env
    steps, VariBAD's ratio of ~5-9; 2 left the encoder under-trained, docs/benchmarks.md)."""
    elbo_timesteps: int = 64
    """Latent time steps sampled per meta-episode for the ELBO and the contrastive losses (ours:
    decoding every step from every latent is quadratic in T)."""
    decode_timesteps: int = 64
    """Transitions decoded per sampled latent (ours)."""
    norm_obs: bool = False
    """Standardise the states the encoder and decoders read, (s - mean) / max(std, 1 cm), with
    running statistics kept in the agent and updated after each iteration (ours; off = raw
    states, as VariBAD). Raw, the hand moves a few cm in inputs of scale ~1, so the first layers
    need large weights before the reward fit can resolve the goal; standardised, the offline fit
    of benchmarks/vae_fit.py reaches a given reward error in fewer updates, but online on ML1
    reach it did not raise success (docs/benchmarks.md). The reconstruction targets stay raw."""


@dataclass(frozen=True)
class TrainConfig:
    """How long to train and how to save."""

    total_env_steps: int = 20_000_000
    """Environment steps to train for."""
    checkpoint_every: int = 10
    """Save a checkpoint every N iterations (and always at the end or on SIGINT/SIGTERM)."""
    freeze_encoder_at: int | None = None
    """Env steps after which the task encoder and its decoders stop training (their VAE input
    statistics too) while PPO goes on; None: they train throughout (VariBAD). A policy reads the
    belief through the encoder's current code, which moves with every VAE update; freezing it
    late lets the policy learn against a fixed code (ours; a schedule, so it may change on
    --resume; docs/benchmarks.md has what it did on ML1 reach)."""
    anneal_action_std_from: int | None = None
    """Env steps after which a ceiling on the policy's action std (each action dimension) falls,
    linearly in log space, from exp(model.init_log_std) to train.final_action_std at
    train.total_env_steps; before each iteration's rollouts the learned log std is clipped to it.
    None: no ceiling, the std is learned throughout. PPO trains the policy it samples from, so
    with the usual std (~0.8 of an action range of 2 on ML1 reach) the sampled policy finds the
    goal partly by noise while the mean action, which evaluation runs, is never itself what was
    trained; shrinking the noise late makes the two one policy (ours; a schedule, so it may
    change on --resume; docs/benchmarks.md has what it did on ML1 reach)."""
    final_action_std: float = 0.1
    """Action std the ceiling of train.anneal_action_std_from reaches at train.total_env_steps (ours)."""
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
    losses, MLP policy)."""
    seed: int = 0
    """Seed of torch, numpy and the task sampling."""
    device: str = "cpu"
    """cpu or cuda."""
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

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
        return self.variant != "varibad"

    @property
    def use_language(self) -> bool:
        """The instruction embedding feeds the expert gate."""
        return self.use_c2f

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


def _presets() -> dict[str, Config]:
    base = Config()
    smoke = Config(
        env=EnvConfig(benchmark="smoke", horizon=40, n_envs=4, n_workers=0, instances_per_category=2),
        model=_replace(base.model, gru_hidden=32, expert_hidden=(32,), moe_dim=16, policy_hidden=(32,),
                       critic_hidden=(32,), hyper_hidden=16, n_experts=2),
        vae=_replace(base.vae, buffer_meta_episodes=8, batch_meta_episodes=4, elbo_timesteps=8,
                     decode_timesteps=8, updates_per_iter=1),
        ppo=_replace(base.ppo, minibatches=2, epochs=2),
        train=TrainConfig(total_env_steps=4 * 80 * 4, checkpoint_every=2),
    )
    ml1 = Config(
        # One class in 1.5M steps (ours): 5 envs make 300 PPO iterations instead of 150, clip 0.2
        # lets each move further, and 4 VAE updates per 5k steps keep the VAE schedule's ratio.
        # On ML1 reach this lifted mean-action success (docs/benchmarks.md); ML10 keeps SDVT's.
        env=EnvConfig(benchmark="ml1", ml1_class="reach-v3", n_envs=5, instances_per_category=5),
        ppo=_replace(base.ppo, minibatches=8, clip=0.2),
        vae=_replace(base.vae, updates_per_iter=4),
        train=TrainConfig(total_env_steps=1_500_000),
    )
    ml10 = Config(train=TrainConfig(total_env_steps=20_000_000))
    ml45 = Config(
        env=EnvConfig(benchmark="ml45", n_envs=15, instances_per_category=1),
        model=_replace(base.model, latent_dim=10),  # SDVT ML45: latent 10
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


def from_dict(d: dict) -> Config:
    """Inverse of to_dict; unknown keys raise ValueError (a config of a newer format)."""

    def build(cls, data):
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(data) - set(names)
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields {sorted(unknown)}")
        kwargs = {}
        for key, value in data.items():
            sub = _NESTED.get((cls, key))
            if sub is not None:
                kwargs[key] = build(sub, value)
            elif isinstance(value, list):
                kwargs[key] = tuple(value)
            else:
                kwargs[key] = value
        return cls(**kwargs)

    return build(Config, d)


_NESTED = {
    (Config, "env"): EnvConfig,
    (Config, "model"): ModelConfig,
    (Config, "ppo"): PPOConfig,
    (Config, "vae"): VAEConfig,
    (Config, "train"): TrainConfig,
}
