"""The million variant's trainer (issue 35): collect meta-episodes with Million's actor, cut
each env's token stream into the transformer's windows, V-MPO on them -> log -> checkpoint.

It is a TrainingRun (cfohlr.train_loop) like the PPO Trainer: the run folder, lock, signals,
progress.csv, checkpoints and --resume are the same; there is no VAE, no PPO and no normaliser
(Million reads raw observations and never the reward). One iteration:

1. `collect`: one meta-episode on each of the n_envs envs through the one acting loop
   (cfohlr.rollout.run_batch) with a MillionActor that records every token it reads, every
   action and every reward (summed over the action repeats) into a TokenRecorder;
2. `vmpo_update` (cfohlr.algo.vmpo): `EPOCHS` passes over the windows in minibatches, each
   window recomputed from its memory snapshot under the current weights.

The instruction variants are drawn from the trainer's own stream, the observation tokens'
noise from `generator`, the policy noise from torch's global RNG; all are in the checkpoint,
so a resumed run goes on as this one does.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np
import torch

from cfohlr import checkpoint as ckpt_io
from cfohlr.algo import vmpo
from cfohlr.algo.token_windows import TokenRecorder, Windows
from cfohlr.models.factory import build_modules
from cfohlr.rollout import run_batch
from cfohlr.tasks import Benchmark, Sampler, TaskSampler, TaskSpec, load_benchmark
from cfohlr.tasks.meta_episode import MetaEpisodeStats
from cfohlr.train_loop import TrainingRun


class MillionTrainer(TrainingRun):
    """Million's agent trained by V-MPO on the benchmark's train tasks (cfg.variant million)."""

    LEARNS_MILLION = True

    def _build(self, benchmark: Benchmark | None, sampler: Sampler | None) -> None:
        cfg = self.cfg
        self.benchmark = benchmark or load_benchmark(cfg.env)
        self.sampler = sampler or Sampler.for_run(cfg)
        # One PopArt head per task class; test classes' heads are never trained (their values
        # are not used).
        self.n_components = len(self.benchmark.categories)
        self.agent, self.obs_rms, self.reward_scaler = build_modules(
            cfg, self.sampler.obs_dim, self.sampler.act_dim, 0, self.n_components)
        self.sizes = {"obs_dim": self.sampler.obs_dim, "act_dim": self.sampler.act_dim,
                      "instr_dim": 0, "n_components": self.n_components}
        self.multipliers = vmpo.Multipliers().to(self.device)
        self.optimizer = torch.optim.Adam([*self.agent.parameters(), *self.multipliers.parameters()],
                                          lr=vmpo.LEARNING_RATE)
        self.task_sampler = TaskSampler(self.benchmark.train_tasks, cfg.env.n_envs,
                                        cfg.env.instances_per_category, cfg.seed)
        self.generator = torch.Generator().manual_seed(cfg.seed)  # observation tokens' noise
        self.instruction_rng = np.random.default_rng([cfg.seed, 0x1A1])
        self.remote = None  # Million acts on every env in this process (no ray backend)

    # ---------------------------------------------------------------- one iteration
    def iteration(self) -> dict[str, float]:
        """Collect n_envs meta-episodes, V-MPO on their windows, the progress row."""
        cfg = self.cfg
        t0 = time.perf_counter()
        tasks = self.task_sampler.sample()
        torch.set_num_threads(cfg.launch.torch_threads)
        windows, stats = self.collect(tasks)
        t_collect = time.perf_counter() - t0
        torch.set_num_threads(cfg.launch.update_threads or os.cpu_count() or 1)
        metrics = self.update_policy(windows)
        elapsed = time.perf_counter() - t0
        env_steps = cfg.env.n_envs * cfg.env.meta_episode_len
        self.state.iteration += 1
        self.state.env_steps += env_steps
        self.state.wall_time_s += elapsed
        row: dict[str, float] = {"iteration": self.state.iteration,
                                 "env_steps": self.state.env_steps,
                                 "wall_time_s": round(self.state.wall_time_s, 2),
                                 "steps_per_s": env_steps / elapsed,
                                 "collect_steps_per_s": env_steps / t_collect}
        for r in range(cfg.env.n_roll):
            row[f"return_r{r + 1}"] = float(stats.returns[:, r].mean())
            row[f"success_r{r + 1}"] = float(stats.success[:, r].mean())
        row["success_max"] = float(stats.success.max(1).mean())
        row |= {f"vmpo/{k}": v for k, v in metrics.items()}
        acted = windows.acted & windows.real
        row["action_std"] = float(windows.std[acted].mean())
        # PopArt's return scale of the train classes' heads (it moves 1e-4 a minibatch).
        heads = torch.unique(windows.task)
        row["vmpo/popart_sigma"] = float(self.agent.agent.value_head.sigma[heads].mean())
        row["tokens_per_env"] = float(windows.real.sum()) / cfg.env.n_envs
        return row

    @torch.no_grad()
    def collect(self, tasks: list[TaskSpec]) -> tuple[Windows, MetaEpisodeStats]:
        """One meta-episode per env (tasks: n_envs TaskSpecs): the recorded windows and the
        loop's per-rollout returns and success."""
        policy = self.agent
        recorder = TokenRecorder(len(tasks), policy.act_dim, policy.agent.shape.window,
                                 torch.tensor([t.category_index for t in tasks]))
        actor = policy.bind(tasks, self.cfg.env.horizon, self.cfg.env.n_roll,
                            rng=self.instruction_rng, recorder=recorder, generator=self.generator)
        out = run_batch(actor, self.sampler, tasks, None)
        return recorder.windows(), out.stats

    def update_policy(self, windows: Windows) -> dict[str, float]:
        """V-MPO on the iteration's windows: the mean of each loss term over its steps."""
        self.agent.train()
        try:
            return vmpo.vmpo_update(self.agent.agent, windows.to(self.device), self.multipliers,
                                    self.optimizer)
        finally:
            self.agent.eval()

    # ---------------------------------------------------------------- saving
    def _learner_meta(self) -> dict[str, Any]:
        return {"instruction_rng": self.instruction_rng.bit_generator.state}

    def _resume_tensors(self) -> dict[str, torch.Tensor]:
        return {}

    def _learner_state(self) -> dict[str, Any]:
        return {"vmpo": self.optimizer.state_dict(),
                "multipliers": dict(self.multipliers.state_dict()),
                "torch_rng": torch.get_rng_state(), "generator": self.generator.get_state()}

    def _load_learner(self, ck: ckpt_io.Checkpoint) -> None:
        if ck.optim_state is not None:
            self.optimizer.load_state_dict(ck.optim_state["vmpo"])
            self.multipliers.load_state_dict(ck.optim_state["multipliers"])
            torch.set_rng_state(ck.optim_state["torch_rng"].cpu())
            self.generator.set_state(ck.optim_state["generator"].cpu())
        if "instruction_rng" in ck.meta:
            self.instruction_rng.bit_generator.state = ck.meta["instruction_rng"]
