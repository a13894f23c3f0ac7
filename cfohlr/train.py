"""The trainer: collect meta-episodes -> VAE update -> PPO update -> log -> checkpoint.

`Trainer.iteration` is Algorithm 1 of the paper, one named call per step; the acting itself is
cfohlr.rollout's loop (the one loop every caller shares), with a hook that fills the storage.

The run folder (progress.csv, TensorBoard, checkpoint/, its lock) is cfohlr.run_folder's; the
process around the iterations (budget, signals, divergence check, saves) is
cfohlr.train_loop's, shared with the million variant's V-MPO learner; `resume=True` continues
from the saved checkpoint.

A run is reproducible: the same config and seed give bit-identical progress.csv (timing columns
aside) and weights on one machine, resumed or not (torch's deterministic algorithms are on while
it trains). It refuses to go on when a loss or a weight stops being finite, leaving the last
checkpoint as it was, and holds a lock on its folder so that no second trainer writes it.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cfohlr import checkpoint as ckpt_io
from cfohlr import experimental
from cfohlr.algo import virtual
from cfohlr.algo.belief_diagnostics import GoalReadout
from cfohlr.algo.gae import compute_gae
from cfohlr.algo.ppo import PPOBatch, ppo_update
from cfohlr.algo.storage import MetaEpisodeStorage
from cfohlr.algo.vae_update import VAEBuffer, vae_update
from cfohlr.config import Config
from cfohlr.language import embed_instructions
from cfohlr.models.factory import build_modules
from cfohlr.models.normalization import RunningMeanStd
from cfohlr.rollout import run_batch, storage_hook
from cfohlr.tasks import Benchmark, Sampler, TaskSampler, TaskSpec, load_benchmark
from cfohlr.tasks.goals import task_goals
from cfohlr.train_loop import TrainingRun
from cfohlr.train_metrics import Collected, progress_row


class Trainer(TrainingRun):
    """Algorithm 1 (PPO with the VAE task encoder) as one training run: the agent, its two
    optimisers, the sampler, the VAE buffer; cfohlr.train_loop.TrainingRun owns the folder,
    the loop, the saves and the resume."""

    def _build(self, benchmark: Benchmark | None, sampler: Sampler | None) -> None:
        """Benchmark, sampler, agent, normalisers, optimisers, buffers and RNG streams of a
        fresh run (before a resume restores them)."""
        cfg = self.cfg
        self.benchmark = benchmark or load_benchmark(cfg.env)
        self.instr, instr_dim = embed_instructions(cfg, self.benchmark.instructions)
        # (C, D): the train classes' instructions, for the gate-per-class columns of each row.
        self.class_instr = torch.stack([self.instr[c] for c in self.benchmark.train_classes])
        self.n_components = cfg.n_components_for(len(self.benchmark.train_classes))
        self.sampler = sampler or Sampler.for_run(cfg)
        self.remote = None  # the ray backend's collector, when launch.backend = ray
        self.agent, self.obs_rms, self.reward_scaler = build_modules(
            cfg, self.sampler.obs_dim, self.sampler.act_dim, instr_dim, self.n_components)
        # The hidden goals: targets of the experimental task decoder and, on one-class benchmarks,
        # of the belief diagnostics' goal read-out; never an input of the agent.
        tasks = self.benchmark.train_tasks
        one_class = (len(self.benchmark.train_classes) == 1
                     and all(t.task is not None for t in tasks))
        self.goal_of: dict[str, torch.Tensor] = {}
        self.goals_in_vae = experimental.wants_goals(cfg.experimental)
        if self.goals_in_vae or one_class:
            goals = torch.from_numpy(task_goals(tasks))
            self.goal_of = {t.task_id: g for t, g in zip(tasks, goals, strict=True)}
            if self.goals_in_vae:
                experimental.fit_goals(self.agent, goals)
        self.goal_readout = GoalReadout() if one_class else None
        if cfg.launch.backend == "ray":
            from cfohlr.distributed import open_collector  # the optional extra, imported on use

            try:
                self.remote = open_collector(cfg, self.sampler.obs_dim, self.sampler.act_dim,
                                             instr_dim, self.n_components)
            except BaseException:
                self.sampler.close()
                raise
        self.sizes = {"obs_dim": self.sampler.obs_dim, "act_dim": self.sampler.act_dim,
                      "instr_dim": instr_dim, "n_components": self.n_components}
        self.ppo_opt = torch.optim.Adam(self.agent.policy_parameters(), lr=cfg.ppo.lr, eps=1e-5)
        self.vae_opt = torch.optim.Adam(self.agent.vae_parameters(), lr=cfg.vae.lr)
        self.vae_buffer = VAEBuffer(cfg.vae.buffer_meta_episodes)
        self.task_sampler = TaskSampler(self.benchmark.train_tasks, cfg.env.n_envs,
                                        cfg.env.instances_per_category, cfg.seed)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        # sdvt / ldm: the plan of each iteration's virtual envs (its own stream, so that the
        # task draws are those of the variant they extend) and, for sdvt, the running mean of
        # q(y | h) over real iterations that its Dirichlet draws centre on.
        self.virtual_rng = np.random.default_rng([cfg.seed, 0x5D7]) if cfg.virtual_kind else None
        self.task_probs = (RunningMeanStd((self.n_components,)) if cfg.virtual_kind == "sdvt"
                           else None)

    # ---------------------------------------------------------------- one iteration (Algorithm 1)
    def iteration(self) -> dict[str, float]:
        """Collect n_envs meta-episodes -> VAE update -> policy rewards -> GAE -> PPO update ->
        normaliser statistics -> the progress row."""
        t0 = time.perf_counter()
        tasks = self.task_sampler.sample()
        torch.set_num_threads(self.cfg.launch.torch_threads)
        batch = self.collect(tasks)
        t_collect = time.perf_counter() - t0
        encoder_frozen = experimental.encoder_frozen(self.cfg.experimental,
                                               self.state.env_steps)
        # Updates run while the env workers idle, so they may use every core.
        torch.set_num_threads(self.cfg.launch.update_threads or os.cpu_count() or 1)
        vae_metrics = self.update_vae(batch, encoder_frozen)
        rewards = self.policy_rewards(batch.storage, batch.real)
        advantages, returns = compute_gae(rewards, batch.storage.values, batch.last_value,
                                          self.cfg.ppo.gamma, self.cfg.ppo.gae_lambda)
        lr = self.ppo_lr()
        ppo_metrics = self.update_policy(batch, advantages, returns, lr)
        self.update_statistics(batch.storage, encoder_frozen, batch.real)
        elapsed = time.perf_counter() - t0
        self.state.iteration += 1
        self.state.env_steps += batch.storage.rewards.numel()
        self.state.wall_time_s += elapsed
        return progress_row(
            batch, self.state, self.agent, self.cfg, elapsed=elapsed, t_collect=t_collect, lr=lr,
            losses={f"ppo/{k}": v for k, v in ppo_metrics.items()} | vae_metrics,
            class_instr=self.class_instr,
            goal_readout=self.goal_readout, goal_of=self.goal_of, device=self.device)

    @torch.no_grad()
    def collect(self, tasks: list[TaskSpec]) -> Collected:
        """One meta-episode on each env through the acting loop (cfohlr.rollout), filling the
        storage step by step, and the value of the state after the last step (the meta-episode
        ends in a truncation, so it is bootstrapped)."""
        cfg, dev, agent = self.cfg, self.device, self.agent
        instr = torch.stack([self.instr[t.category] for t in tasks]).to(dev)
        obs_rms = self.obs_rms if cfg.ppo.norm_obs else None
        plan = None
        if self.remote is not None:
            # Ray actors run the same loop on their envs with this iteration's weights.
            storage, final_obs, final_feat = self.remote.collect(agent, obs_rms, tasks, instr, None)
        else:
            storage = MetaEpisodeStorage.empty(cfg.env.meta_episode_len, cfg.env.n_envs,
                                               self.sampler.obs_dim, self.sampler.act_dim,
                                               agent.latent_feat_dim)
            plan = self.plan_virtual()
            reward_fn = (None if plan is None
                         else virtual.reward_hook(agent, plan, cfg.decoder_dropout_rate))
            out = run_batch(agent, self.sampler, tasks, instr, obs_rms,
                            on_step=storage_hook(storage), reward_fn=reward_fn)
            final_obs, final_feat = out.final_obs.to(dev), out.final_feat
        final_obs = obs_rms.normalize(final_obs) if obs_rms is not None else final_obs
        last_value = agent.value(final_obs, final_feat, instr).cpu()
        return Collected(tasks, storage, instr.cpu(), last_value, plan)

    def plan_virtual(self) -> virtual.VirtualPlan | None:
        """sdvt / ldm: draw this iteration's virtual envs (None for the other variants). sdvt's
        first iterations stay real until the VAE buffer holds a meta-episode to train on."""
        cfg = self.cfg
        if self.virtual_rng is None:
            return None
        if cfg.virtual_kind == "sdvt":
            assert self.task_probs is not None
            p = virtual.sdvt_probability(cfg, self.state.env_steps)
            return virtual.sdvt_plan(self.virtual_rng, p, self.task_probs.mean.numpy(),
                                     cfg.env.n_envs, allowed=len(self.vae_buffer) > 0)
        return virtual.ldm_plan(self.virtual_rng, cfg.env.n_envs, virtual.ldm_mixture_count(cfg),
                                cfg.model.latent_dim, cfg.virtual.beta)

    def update_vae(self, batch: Collected, encoder_frozen: bool) -> dict[str, float]:
        """Add the batch to the VAE buffer and take the VAE's gradient steps (frozen: only
        measure the losses on one batch, so the curves go on)."""
        real = batch.real  # virtual meta-episodes never enter the buffer (SDVT, LDM)
        tasks = [t for t, r in zip(batch.tasks, real.tolist(), strict=True) if r]
        if tasks:
            category = torch.tensor([t.category_index for t in tasks])
            task_id = torch.tensor([t.category_index * 1000 + t.instance for t in tasks])
            task_goal = (torch.stack([self.goal_of[t.task_id] for t in tasks])
                         if self.goals_in_vae else None)
            s = batch.storage
            self.vae_buffer.add(s.prev_obs[:, real], s.env_actions[:, real], s.env_rewards[:, real],
                                s.next_obs[:, real], s.rollout_done[:, real], category, task_id,
                                task_goal)
        return vae_update(self.agent, self.vae_opt, self.vae_buffer, self.cfg,
                          generator=self.generator, device=self.device, train=not encoder_frozen)

    def policy_rewards(self, storage: MetaEpisodeStorage, real: torch.Tensor | None = None
                       ) -> torch.Tensor:
        """(T, B) rewards PPO trains on: the agent's (the env's, or the decoder's on virtual
        rows), scaled by the running return std. Only real rows (`real` (B,) bool, default all)
        update that std; virtual ones are scaled by it as it stands (SDVT)."""
        if not self.cfg.ppo.norm_reward:
            return storage.rewards
        if real is None or bool(real.all()):
            return self.reward_scaler.scale_meta_episode(storage.rewards)
        out = torch.empty_like(storage.rewards)
        if bool(real.any()):
            out[:, real] = self.reward_scaler.scale_meta_episode(storage.rewards[:, real])
        out[:, ~real] = self.reward_scaler.scale_meta_episode(storage.rewards[:, ~real],
                                                              update=False)
        return out

    def ppo_lr(self) -> float:
        """The PPO learning rate for the iteration that starts at self.state.env_steps."""
        cfg = self.cfg
        if not cfg.ppo.anneal_lr:
            return cfg.ppo.lr
        frac_left = 1.0 - self.state.env_steps / max(cfg.train.total_env_steps, 1)
        return cfg.ppo.lr * max(frac_left, 0.0)

    def update_policy(self, batch: Collected, advantages: torch.Tensor, returns: torch.Tensor,
                      lr: float) -> dict[str, float]:
        """PPO epochs over the flattened (T * B) batch."""
        for group in self.ppo_opt.param_groups:
            group["lr"] = lr
        s, dev = batch.storage, self.device
        T, B = s.rewards.shape
        flat = PPOBatch(
            obs=s.policy_obs.reshape(T * B, -1).to(dev), feat=s.feats.reshape(T * B, -1).to(dev),
            instr=batch.instr.unsqueeze(0).expand(T, B, -1).reshape(T * B, -1).to(dev),
            actions=s.actions.reshape(T * B, -1).to(dev), old_logp=s.logps.reshape(-1).to(dev),
            old_value=s.values.reshape(-1).to(dev), advantages=advantages.reshape(-1).to(dev),
            returns=returns.reshape(-1).to(dev))
        self.agent.train()
        return ppo_update(self.agent, self.ppo_opt, flat, self.cfg.ppo, generator=self.generator)

    def update_statistics(self, storage: MetaEpisodeStorage, encoder_frozen: bool,
                          real: torch.Tensor | None = None) -> None:
        """Fold this iteration into the normalisers, after the updates: the policy acted on the
        old statistics during it. sdvt: the real rows' q(y | h) into the running mean its
        virtual tasks are drawn around."""
        if self.cfg.ppo.norm_obs:
            self.obs_rms.update(storage.prev_obs)
        self.agent.update_belief_stats(storage.feats)
        if self.task_probs is not None and (real is None or bool(real.any())):
            rows = storage.feats if real is None else storage.feats[:, real]
            L = self.agent.latent_dim
            probs = (rows[..., 2 * L:] if self.agent.n_components > 1
                     else torch.ones(*rows.shape[:-1], 1))
            self.task_probs.update(probs)

    # ---------------------------------------------------------------- what a resume goes on from
    def _learner_meta(self) -> dict[str, Any]:
        """meta.json's entries of this trainer's own RNG streams (JSON)."""
        if self.virtual_rng is None:
            return {}
        return {"virtual_rng": self.virtual_rng.bit_generator.state}

    def _resume_tensors(self) -> dict[str, torch.Tensor]:
        """Tensors a resume needs beyond the weights (the VAE buffer)."""
        return self.vae_buffer.state_tensors()

    def _learner_state(self) -> dict[str, Any]:
        """optim.pt: the optimisers' and RNGs' states, and what else a resume goes on from."""
        optim = {"ppo": self.ppo_opt.state_dict(), "vae": self.vae_opt.state_dict(),
                 "torch_rng": torch.get_rng_state(), "generator": self.generator.get_state()}
        if self.task_probs is not None:
            optim["task_probs"] = dict(self.task_probs.state_dict())
        readout = self.goal_readout
        if readout is not None and readout.pairs:  # the goal read-out's FIFO, so resume goes on alike
            optim["goal_readout"] = {
                "means": torch.from_numpy(np.stack([m for m, _ in readout.pairs])),
                "goals": torch.from_numpy(np.stack([g for _, g in readout.pairs]))}
        return optim

    def _load_learner(self, ck: ckpt_io.Checkpoint) -> None:
        """Restore what _learner_state, _learner_meta and _resume_tensors saved."""
        if ck.optim_state is not None:
            self.ppo_opt.load_state_dict(ck.optim_state["ppo"])
            self.vae_opt.load_state_dict(ck.optim_state["vae"])
            torch.set_rng_state(ck.optim_state["torch_rng"].cpu())
            self.generator.set_state(ck.optim_state["generator"].cpu())
            if self.task_probs is not None and "task_probs" in ck.optim_state:
                self.task_probs.load_state_dict(
                    {k: v.cpu() for k, v in ck.optim_state["task_probs"].items()})
            held = ck.optim_state.get("goal_readout")
            if held is not None and (readout := self.goal_readout) is not None:
                for m, g in zip(held["means"].cpu().numpy(), held["goals"].cpu().numpy(), strict=True):
                    readout.pairs.append((m, g))
        if ck.resume_tensors:
            self.vae_buffer.load_state_tensors(ck.resume_tensors)
        if self.virtual_rng is not None and "virtual_rng" in ck.meta:
            self.virtual_rng.bit_generator.state = ck.meta["virtual_rng"]


def train(cfg: Config, out: str | Path, resume: bool = False, quiet: bool = False) -> Path:
    """Train (or resume) a run in `out`; returns the checkpoint folder."""
    return Trainer(cfg, out, resume=resume, quiet=quiet).run()
