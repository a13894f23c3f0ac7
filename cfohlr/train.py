"""The trainer: collect meta-episodes -> VAE update -> PPO update -> log -> checkpoint.

`Trainer.iteration` is Algorithm 1 of the paper, one named call per step; the acting itself is
cfohlr.rollout's loop (the one loop every caller shares), with a hook that fills the storage.

A run folder `runs/NAME/` holds the live `progress.csv`, TensorBoard events (`tb/`, when
tensorboard is installed) and `checkpoint/`, the checkpoint folder that is replaced atomically at
every save. SIGINT/SIGTERM finish the current iteration, save and exit cleanly; `resume=True`
continues from the saved checkpoint.

A run is reproducible: the same config and seed give bit-identical progress.csv (timing columns
aside) and weights on one machine, resumed or not (torch's deterministic algorithms are on while
it trains). It refuses to go on when a loss or a weight stops being finite, leaving the last
checkpoint as it was, and holds a lock on its folder so that no second trainer writes it.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import math
import os
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cfohlr import checkpoint as ckpt_io
from cfohlr import run_lock
from cfohlr.algo import virtual
from cfohlr.algo.belief_diagnostics import GoalReadout, belief_metrics, gate_metrics
from cfohlr.algo.gae import compute_gae
from cfohlr.algo.ppo import PPOBatch, ppo_update
from cfohlr.algo.storage import MetaEpisodeStorage
from cfohlr.algo.vae_update import VAEBuffer, vae_update
from cfohlr.config import LAUNCH_FIELDS, Config, ConfigError, to_dict, validate
from cfohlr.experimental import LEVERS, encoder_freeze, oracle
from cfohlr.language import embed_instructions
from cfohlr.models.factory import build_modules
from cfohlr.models.normalization import RunningMeanStd
from cfohlr.rollout import run_batch, storage_hook
from cfohlr.tasks import Benchmark, Sampler, TaskSampler, TaskSpec, load_benchmark
from cfohlr.tasks.goals import task_goals
from cfohlr.tasks.instructions import ALL_CLASSES

CHECKPOINT_DIR = "checkpoint"
RUN_FILES = frozenset({"progress.csv", "tb", "train.log", CHECKPOINT_DIR, f".{CHECKPOINT_DIR}.tmp",
                       f".{CHECKPOINT_DIR}.old", f".{CHECKPOINT_DIR}.lock"})
"""What a run folder may hold (train.log is the workbench's); a folder with anything else is not
a run, and a new run refuses it."""


class TrainError(RuntimeError):
    """A run that cannot start or go on (its folder is in use, training diverged); one line."""


class TrainingDiverged(TrainError):
    """A loss or a weight became NaN or inf; nothing of that iteration was written."""


class RunFolderError(ValueError):
    """--out cannot hold this run: a file, a folder that is not a run, a run that needs --resume
    or has nothing to resume, a config --resume may not change; one line."""


def check_run_folder(out: str | Path, resume: bool) -> None:
    """Raise RunFolderError when `out` cannot take a run: it names a file; a new run's `out`
    exists and holds anything a run folder does not (RUN_FILES); a resumed run's does not exist
    (whether it holds a checkpoint is the trainer's check, under the lock). Writes nothing."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out} is a file; name a folder for the run")
    if not out.exists() or resume:
        if resume and not out.exists():
            raise RunFolderError(f"nothing to resume in {out}: the folder does not exist; "
                                 "drop --resume to start a new run")
        return
    foreign = sorted(p.name for p in out.iterdir() if p.name not in RUN_FILES)
    if foreign:
        shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        raise RunFolderError(f"--out {out} exists and is not a cfohlr run folder (it holds {shown}); "
                             "choose a new or empty folder")


@dataclasses.dataclass
class Collected:
    """One iteration's meta-episodes: the tasks (B), the filled storage (T, B, ...), the
    instruction embeddings (B, D) and the critic's value of the final state (B,)."""

    tasks: list[TaskSpec]
    storage: MetaEpisodeStorage
    instr: torch.Tensor
    last_value: torch.Tensor
    plan: virtual.VirtualPlan | None = None
    """sdvt / ldm: which envs got virtual rewards this iteration (None: every env was real)."""

    @property
    def real(self) -> torch.Tensor:
        """(B,) bool: the envs whose rewards were the env's."""
        B = self.storage.rewards.shape[1]
        if self.plan is None:
            return torch.ones(B, dtype=torch.bool)
        return torch.from_numpy(~self.plan.mask)


@dataclasses.dataclass
class TrainState:
    iteration: int = 0
    env_steps: int = 0
    wall_time_s: float = 0.0


@contextlib.contextmanager
def deterministic_algorithms(device: torch.device) -> Iterator[None]:
    """Torch's deterministic algorithms on, for a run (restored after). Some CPU kernels add in
    the order their threads finish when several threads run them: index_put_ with accumulate,
    the backward of the VAE decoder's gather (`u[idx]` in decode_pairs), reduces with atomic adds
    above 32k elements, so two runs of one seed parted at the first VAE update. Deterministic,
    it adds serially, as one thread always did; on CPU that costs nothing measurable. On CUDA an
    op without a deterministic kernel warns instead of failing."""
    before = (torch.are_deterministic_algorithms_enabled(),
              torch.is_deterministic_algorithms_warn_only_enabled())
    torch.use_deterministic_algorithms(True, warn_only=device.type == "cuda")
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before[0], warn_only=before[1])


class Trainer:
    """Owns the agent, optimisers, sampler and run folder of one training run."""

    def __init__(self, cfg: Config, out: str | Path, resume: bool = False, quiet: bool = False,
                 benchmark: Benchmark | None = None, sampler: Sampler | None = None):
        """benchmark and sampler default to the ones cfg.env describes; tests pass small fakes.

        Raises ConfigError (a bad value), RunFolderError (an `out` this run cannot use) or
        run_lock.RunLockedError (another trainer holds `out`) before it builds anything."""
        self.cfg = cfg = validate(cfg, None if benchmark is not None else ALL_CLASSES)
        if cfg.variant == "million" and type(self) is Trainer:
            raise ConfigError("variant million learns by V-MPO, not PPO: train it with "
                              "cfohlr.million_train.MillionTrainer (`cfohlr train` picks it)")
        self.out = Path(out)
        self.quiet = quiet
        self.device = torch.device(cfg.device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError(f"device = {cfg.device!r}: CUDA is not available on this machine "
                              "(--device cpu)")
        check_run_folder(self.out, resume)
        self.out.mkdir(parents=True, exist_ok=True)
        self.lock = run_lock.RunLock(self.out / CHECKPOINT_DIR)
        stale = self.lock.acquire()
        try:
            self._start(resume, benchmark, sampler)
        except BaseException:
            self.lock.release()
            raise
        if stale is not None and not quiet:
            print(f"took over the lock of {self.out}: its holder, PID {stale}, is no longer running")

    def _start(self, resume: bool, benchmark: Benchmark | None, sampler: Sampler | None) -> None:
        """With the lock held: settle the folder (a save killed between its renames is finished
        first), then build benchmark, sampler, agent and optimisers, and restore on resume."""
        cfg = self.cfg
        checkpoint = ckpt_io.recover(self.out / CHECKPOINT_DIR, owner=True)
        if resume and not checkpoint.exists():
            raise RunFolderError(f"nothing to resume in {self.out}: it has no checkpoint yet; drop "
                                 "--resume to start a new run")
        if not resume and checkpoint.exists():
            raise RunFolderError(f"{self.out} already holds a checkpoint: pass --resume to continue "
                                 "it, or choose another --out")
        if self.device.type == "cuda":
            # cuBLAS reduces in a fixed order only with a fixed workspace (read at its first call).
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
            torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = True, False
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        self._build(benchmark, sampler)
        self.state = TrainState()
        # The commit of the code this process runs, read once: HEAD may move while a run goes
        # on (the modules are those loaded at the start).
        self.git_commit = ckpt_io.git_commit()
        self.saved_iteration: int | None = None
        self.stop_requested = False
        self.stop_signal: int | None = None
        self.tb = None
        try:
            if resume:
                self._restore()
            else:
                (self.out / "progress.csv").unlink(missing_ok=True)
        except BaseException:
            self.sampler.close()
            raise

    def _build(self, benchmark: Benchmark | None, sampler: Sampler | None) -> None:
        """Benchmark, sampler, agent, normalisers, optimisers, buffers and RNG streams of a
        fresh run (before a resume restores them)."""
        cfg = self.cfg
        self.benchmark = benchmark or load_benchmark(cfg.env)
        self.instr, instr_dim = embed_instructions(cfg, self.benchmark.instructions)
        self.n_components = cfg.n_components_for(len(self.benchmark.train_classes))
        self.sampler = sampler or Sampler.from_config(
            cfg.env, cfg.seed, goal_observable=oracle.goal_observable(cfg.experimental.oracle))
        self.remote = None  # the ray backend's collector, when env.backend = ray
        self.agent, self.obs_rms, self.reward_scaler = build_modules(
            cfg, self.sampler.obs_dim, self.sampler.act_dim, instr_dim, self.n_components)
        # The hidden goals: targets of the experimental task decoder and, on one-class benchmarks,
        # of the belief diagnostics' goal read-out; never an input of the agent.
        tasks = self.benchmark.train_tasks
        one_class = (len(self.benchmark.train_classes) == 1
                     and all(t.task is not None for t in tasks))
        self.goal_of: dict[str, torch.Tensor] = {}
        if self.agent.task_decoder is not None or one_class:
            goals = torch.from_numpy(task_goals(tasks))
            self.goal_of = {t.task_id: g for t, g in zip(tasks, goals, strict=True)}
            if self.agent.task_decoder is not None:
                self.agent.task_decoder.set_goal_stats(goals)
        self.goal_readout = GoalReadout() if one_class else None
        if cfg.env.backend == "ray":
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
        torch.set_num_threads(self.cfg.train.torch_threads)
        batch = self.collect(tasks)
        t_collect = time.perf_counter() - t0
        encoder_frozen = encoder_freeze.frozen(self.cfg.experimental.encoder_freeze,
                                               self.state.env_steps)
        # Updates run while the env workers idle, so they may use every core.
        torch.set_num_threads(self.cfg.train.update_threads or os.cpu_count() or 1)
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
        return self.progress_row(batch, elapsed, t_collect, lr, ppo_metrics, vae_metrics)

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
                         if self.agent.task_decoder is not None else None)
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

    def progress_row(self, batch: Collected, elapsed: float, t_collect: float, lr: float,
                     ppo_metrics: dict[str, float], vae_metrics: dict[str, float]
                     ) -> dict[str, float]:
        """One progress.csv row: budget, speed, success and return per rollout, losses."""
        s, n_roll, H = batch.storage, self.cfg.env.n_roll, self.cfg.env.horizon
        T, B = s.rewards.shape
        # Success and return of the real envs only (NaN when every env was virtual).
        real = batch.real
        succ = s.successes[:, real].reshape(n_roll, H, -1).amax(1)  # (n_roll, B'): any step succeeded
        ret = s.env_rewards[:, real].reshape(n_roll, H, -1).sum(1)
        row: dict[str, float] = {"iteration": self.state.iteration, "env_steps": self.state.env_steps,
                                 "wall_time_s": round(self.state.wall_time_s, 2),
                                 "steps_per_s": T * B / elapsed, "collect_steps_per_s": T * B / t_collect}
        for r in range(n_roll):
            row[f"return_r{r + 1}"] = float(ret[r].mean())
            row[f"success_r{r + 1}"] = float(succ[r].mean())
        row["success_max"] = float(succ.amax(0).mean())
        row |= {f"ppo/{k}": v for k, v in ppo_metrics.items()} | vae_metrics
        row["ppo/lr"] = lr
        row["action_std"] = float(self.agent.action_log_std().detach().exp().mean())
        with torch.no_grad():
            gates = self.agent.gate_weights(batch.instr.to(self.device))
        if gates is not None:
            row["gate_entropy"] = float(-(gates * gates.clamp_min(1e-12).log()).sum(-1).mean())
            classes = self.benchmark.train_classes
            with torch.no_grad():
                by_class = self.agent.gate_weights(
                    torch.stack([self.instr[c] for c in classes]).to(self.device)).cpu()
            row |= gate_metrics(by_class)
        row |= belief_metrics(s.feats, self.agent.latent_dim, H)
        if self.goal_readout is not None:
            if bool(real.any()):  # a virtual env's belief is of the imagined task, not its goal
                rows = [t for t, r in zip(batch.tasks, real.tolist(), strict=True) if r]
                self.goal_readout.add(s.feats[min(H, T - 1), real, :self.agent.latent_dim],
                                      torch.stack([self.goal_of[t.task_id] for t in rows]))
            row["belief/goal_readout_m"] = self.goal_readout.error_m()
        if self.cfg.virtual_kind is not None:
            row |= virtual_metrics(batch)
        return row

    # ---------------------------------------------------------------- loop, logging, saving
    def run(self, until: Callable[[Trainer], bool] | None = None) -> Path:
        """Train to train.total_env_steps (or until SIGINT / SIGTERM: then stop_signal holds it, or
        until `until(self)` is true, asked after each iteration: a caller's own stopping rule),
        saving every train.checkpoint_every iterations and at the end; returns the checkpoint
        folder. Raises TrainingDiverged, without saving, when a loss or weight is not finite."""
        cfg = self.cfg
        total = cfg.train.total_env_steps
        prev_handlers = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            with deterministic_algorithms(self.device):
                self._loop(total, until)
        finally:
            self.sampler.close()
            if self.remote is not None:
                self.remote.close()
            for s, h in prev_handlers.items():
                signal.signal(s, h)
            self.lock.release()
        if self.stop_requested and not self.quiet:
            print(f"stopped by signal after {self.state.env_steps} env steps; resume with --resume")
        return self.out / CHECKPOINT_DIR

    def _loop(self, total: int, until: Callable[[Trainer], bool] | None) -> None:
        """Iterations to `total` env steps, a stop signal or `until`: check, log, save."""
        cfg = self.cfg
        self._open_tensorboard()
        bar = None
        if not self.quiet:
            from tqdm import tqdm

            bar = tqdm(total=total, initial=min(self.state.env_steps, total), unit="step",
                       unit_scale=True, dynamic_ncols=True, desc=f"train {cfg.variant}")
        try:
            while self.state.env_steps < total and not self.stop_requested:
                self._record(self.iteration(), bar)
                if self.state.iteration % cfg.train.checkpoint_every == 0:
                    self.save()
                if until is not None and until(self):
                    break
            self.save()
        finally:
            if bar is not None:
                bar.close()
            if self.tb is not None:
                self.tb.close()

    def _record(self, row: dict[str, float], bar: Any) -> None:
        """Check a finished iteration's row, append it to progress.csv and TensorBoard, show it."""
        self._check_finite(row)
        self._log(row)
        if bar is not None:
            n_roll = self.cfg.env.n_roll
            bar.update(min(row["env_steps"], bar.total) - bar.n)
            bar.set_postfix(sps=f"{row['steps_per_s']:.0f}",
                            succ=f"{row['success_r1']:.2f}/{row[f'success_r{n_roll}']:.2f}")

    def _check_finite(self, row: dict[str, float]) -> None:
        """Raise TrainingDiverged naming the first quantity that is NaN or inf after this iteration:
        a loss (in update order: VAE, then PPO), another progress value (e.g. action_std, the exp of
        a huge log-std) but the diagnostics, or a weight. Nothing of the iteration is written yet."""
        # Diagnostics (belief/*, gate/*, virtual/*) may be NaN by design, e.g. a read-out with
        # one goal held; so may success and return in an iteration whose every env was virtual.
        exempt = ("vae/", "ppo/", "belief/", "gate/", "virtual/")
        if row.get("virtual/frac") == 1.0:
            exempt += ("success_", "return_")
        order = ([k for k in row if k.startswith("vae/")] + [k for k in row if k.startswith("ppo/")]
                 + [k for k in row if not k.startswith(exempt)])
        bad = next((f"{k} = {row[k]}" for k in order if not math.isfinite(row[k])), None)
        if bad is None:
            for prefix, module in (("agent.", self.agent), ("obs_rms.", self.obs_rms),
                                   ("reward_scaler.", self.reward_scaler)):
                name = ckpt_io.first_non_finite(dict(module.state_dict()))
                if name is not None:
                    bad = f"the weight {prefix}{name}"
                    break
        if bad is None:
            return
        kept = (f"the checkpoint of iteration {self.saved_iteration} is kept as it was"
                if self.saved_iteration is not None else "no checkpoint was saved")
        raise TrainingDiverged(f"training diverged at iteration {self.state.iteration}: {bad} is not "
                               f"finite; stopped, {kept} (try smaller --ppo.lr / --vae.lr)")

    def _on_signal(self, signum: int, frame: Any) -> None:
        if self.stop_requested:  # a second signal: the user insists
            raise KeyboardInterrupt
        self.stop_requested = True
        self.stop_signal = signum
        if not self.quiet:
            print(f"\n{signal.Signals(signum).name}: finishing this iteration, then saving ...")

    def _log(self, row: dict[str, float]) -> None:
        file = self.out / "progress.csv"
        new = not file.exists()
        with open(file, "a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)
        if self.tb is not None:
            for k, v in row.items():
                if k not in ("iteration", "env_steps"):
                    self.tb.add_scalar(k, v, row["env_steps"])

    def _open_tensorboard(self) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            return
        self.tb = SummaryWriter(str(self.out / "tb"))

    def save(self) -> Path:
        meta = {**self.sizes, "variant": self.cfg.variant, "benchmark": self.benchmark.name,
                "seed": self.cfg.seed, "iteration": self.state.iteration,
                "env_steps": self.state.env_steps, "wall_time_s": round(self.state.wall_time_s, 2),
                "device": self.cfg.device, "versions": ckpt_io.versions(),
                "git_commit": self.git_commit,
                "task_sampler_rng": self.task_sampler.rng.bit_generator.state}
        path = ckpt_io.save(self.out / CHECKPOINT_DIR, self.cfg, meta | self._learner_meta(),
                            self.agent, self.obs_rms, self.reward_scaler, self._learner_state(),
                            copy_in={"progress.csv": self.out / "progress.csv"},
                            resume_tensors=self._resume_tensors())
        self.saved_iteration = self.state.iteration
        return path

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

    def _restore(self) -> None:
        ck = ckpt_io.load(self.out / CHECKPOINT_DIR, device=self.cfg.device, with_optim=True)
        if to_dict(ck.cfg) != to_dict(self.cfg):
            changed = _config_diff(ck.cfg, self.cfg)
            # How the run is launched (LAUNCH_FIELDS) and the order the envs step in change no
            # part of the method; train.* holds the schedules, which may be extended.
            free = ("train.", *LAUNCH_FIELDS, "env.double_buffer",
                    *(f"experimental.{m.NAME}" for m in LEVERS
                      if getattr(m, "CHANGEABLE_ON_RESUME", False)))
            if any(not k.startswith(free) for k in changed):
                raise RunFolderError(f"--resume: the config differs from the checkpoint's in {changed}; "
                                     "only train.*, device and schedules may change on resume")
        self.agent.load_state_dict(ck.agent.state_dict())
        self.obs_rms.load_state_dict(ck.obs_rms.state_dict())
        self.reward_scaler.load_state_dict(ck.reward_scaler.state_dict())
        self._load_learner(ck)
        self.task_sampler.rng.bit_generator.state = ck.meta["task_sampler_rng"]
        self.state = TrainState(iteration=int(ck.meta["iteration"]), env_steps=int(ck.meta["env_steps"]),
                                wall_time_s=float(ck.meta["wall_time_s"]))
        self.saved_iteration = self.state.iteration
        # Rows logged after the last save belong to iterations that will be run again.
        ckpt_progress = self.out / CHECKPOINT_DIR / "progress.csv"
        if ckpt_progress.exists():
            (self.out / "progress.csv").write_bytes(ckpt_progress.read_bytes())
        else:
            (self.out / "progress.csv").unlink(missing_ok=True)
        if not self.quiet:
            print(f"resumed {self.out} at iteration {self.state.iteration}, "
                  f"{self.state.env_steps} env steps")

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


def virtual_metrics(batch: Collected) -> dict[str, float]:
    """The progress columns of the sdvt / ldm variants: virtual/frac (share of the iteration's
    envs that were virtual), virtual/p (sdvt: the schedule's probability; ldm: the share of
    mixture envs), virtual/reward_mean (the mean decoder reward a virtual env got, NaN when
    none) and virtual/env_reward_mean (the env's own reward on those rows, NaN when none)."""
    plan, s = batch.plan, batch.storage
    mask = ~batch.real
    nan = float("nan")
    return {"virtual/frac": float(mask.float().mean()),
            "virtual/p": nan if plan is None else float(plan.probability),
            "virtual/reward_mean": float(s.rewards[:, mask].mean()) if mask.any() else nan,
            "virtual/env_reward_mean": float(s.env_rewards[:, mask].mean()) if mask.any() else nan}


def _config_diff(a: Config, b: Config) -> list[str]:
    da, db = to_dict(a), to_dict(b)
    out = []
    for key in da:
        if isinstance(da[key], dict):
            out += [f"{key}.{k}" for k in da[key] if da[key][k] != db[key].get(k)]
        elif da[key] != db[key]:
            out.append(key)
    return out


def train(cfg: Config, out: str | Path, resume: bool = False, quiet: bool = False) -> Path:
    """Train (or resume) a run in `out`; returns the checkpoint folder."""
    return Trainer(cfg, out, resume=resume, quiet=quiet).run()
