"""One training run around a learner's iterations: its folder, lock, state, saves and resume,
and the loop to the budget, a stop signal or a caller's rule (check, log, save).

`TrainingRun` is what every learner shares; a subclass says what one iteration learns and what
a resume goes on from: cfohlr.train.Trainer (PPO, Algorithm 1), cfohlr.million_train.
MillionTrainer (V-MPO). SIGINT/SIGTERM finish the current iteration, save and return (a second
signal raises KeyboardInterrupt: stopped without saving that iteration). A row or a weight
that is not finite stops the run before anything of that iteration is written
(TrainingDiverged), so the last checkpoint stays as it was.

A run is reproducible: the same config and seed give bit-identical progress.csv (timing columns
aside) and weights on one machine, resumed or not (torch's deterministic algorithms are on while
it trains).
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import math
import os
import signal
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cfohlr import checkpoint as ckpt_io
from cfohlr.config import Config, ConfigError, validate
from cfohlr.run_folder import RunFolder, resume_changes
from cfohlr.tasks import Benchmark, Sampler
from cfohlr.tasks.instructions import ALL_CLASSES


class TrainError(RuntimeError):
    """A run that cannot start or go on (its folder is in use, training diverged); one line."""


class TrainingDiverged(TrainError):
    """A loss or a weight became NaN or inf; nothing of that iteration was written."""


@dataclasses.dataclass
class TrainState:
    """How far a run has come: iterations done, env steps taken, seconds spent in iterations."""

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


class TrainingRun(abc.ABC):
    """One run in its folder: the config, device, state, lock and checkpoints. Subclasses build
    their learner (`_build`: benchmark, sampler, agent, obs_rms, reward_scaler, task_sampler,
    sizes, remote) and step it (`iteration`: one progress row), and name what a resume needs
    beyond the weights (`_learner_meta`, `_learner_state`, `_resume_tensors`, `_load_learner`)."""

    LEARNS_MILLION = False
    """Whether this learner trains variant million (V-MPO) rather than the PPO variants."""

    def __init__(self, cfg: Config, out: str | Path, resume: bool = False, quiet: bool = False,
                 benchmark: Benchmark | None = None, sampler: Sampler | None = None):
        """benchmark and sampler default to the ones cfg.env describes; tests pass small fakes.

        Raises ConfigError (a bad value), RunFolderError (an `out` this run cannot use) or
        run_lock.RunLockedError (another trainer holds `out`) before it builds anything."""
        self.cfg = cfg = validate(cfg, None if benchmark is not None else ALL_CLASSES)
        if (cfg.variant == "million") != self.LEARNS_MILLION:
            raise ConfigError(
                "variant million learns by V-MPO: train it with cfohlr.million_train.MillionTrainer"
                if cfg.variant == "million" else f"variant {cfg.variant} learns by PPO: train it "
                "with cfohlr.train.Trainer (`cfohlr train` picks the trainer)")
        self.quiet = quiet
        self.device = torch.device(cfg.launch.device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError(f"launch.device = {cfg.launch.device!r}: CUDA is not available on "
                              "this machine (--launch.device cpu)")
        self.folder = RunFolder(out, resume)
        self.out = self.folder.path
        self.lock = self.folder.lock
        try:
            self._start(benchmark, sampler)
        except BaseException:
            self.folder.release()
            raise
        if (stale := self.folder.stale_holder) is not None and not quiet:
            print(f"took over the lock of {self.out}: its holder, PID {stale}, is no longer running")

    def _start(self, benchmark: Benchmark | None, sampler: Sampler | None) -> None:
        """With the lock held: settle the folder (a save killed between its renames is finished
        first), then build the learner, and restore it on resume."""
        cfg = self.cfg
        self.folder.settle()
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
        self.stop_signal: int | None = None
        try:
            if self.folder.resume:
                self._restore()
            self.folder.start_progress()
        except BaseException:
            self.sampler.close()
            raise

    # ---------------------------------------------------------------- what a learner says
    @abc.abstractmethod
    def _build(self, benchmark: Benchmark | None, sampler: Sampler | None) -> None:
        """Benchmark, sampler, agent, normalisers, optimisers and RNG streams of a fresh run."""

    @abc.abstractmethod
    def iteration(self) -> dict[str, float]:
        """Collect, learn, advance self.state; the iteration's progress row."""

    def _learner_meta(self) -> dict[str, Any]:
        """meta.json's entries of the learner's own RNG streams (JSON)."""
        return {}

    def _learner_state(self) -> dict[str, Any]:
        """optim.pt: the optimisers' and RNGs' states, and what else a resume goes on from."""
        return {}

    def _resume_tensors(self) -> dict[str, torch.Tensor]:
        """Tensors a resume needs beyond the weights (e.g. the VAE buffer)."""
        return {}

    @abc.abstractmethod
    def _load_learner(self, ck: ckpt_io.Checkpoint) -> None:
        """Restore what _learner_state, _learner_meta and _resume_tensors saved."""

    # ---------------------------------------------------------------- the run
    def run(self, until: Callable[[Any], bool] | None = None) -> Path:
        """Iterate to train.total_env_steps, a stop signal (then stop_signal holds it) or
        `until(self)` true after an iteration; save every launch.checkpoint_every iterations and
        at the end. Returns the checkpoint folder. Raises TrainingDiverged, without saving, when
        a row or a weight is not finite."""
        cfg, folder = self.cfg, self.folder
        total = cfg.train.total_env_steps
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        bar = None
        try:
            folder.open_log()
            if not self.quiet:
                from tqdm import tqdm

                bar = tqdm(total=total, initial=min(self.state.env_steps, total), unit="step",
                           unit_scale=True, dynamic_ncols=True, desc=f"train {cfg.variant}")
            with deterministic_algorithms(self.device):
                while self.state.env_steps < total and self.stop_signal is None:
                    row = self.iteration()
                    check_finite(row, self)
                    folder.log(row)
                    _show(bar, row, cfg.env.n_roll)
                    if self.state.iteration % cfg.launch.checkpoint_every == 0:
                        self.save()
                    if until is not None and until(self):
                        break
                self.save()
        finally:
            if bar is not None:
                bar.close()
            self.close()
            for s, h in previous.items():
                signal.signal(s, h)
            folder.release()
        if self.stop_signal is not None and not self.quiet:
            print(f"stopped by signal after {self.state.env_steps} env steps; resume with --resume")
        return folder.checkpoint

    def _on_signal(self, signum: int, frame: Any) -> None:
        if self.stop_signal is not None:  # a second signal: the user insists
            raise KeyboardInterrupt
        self.stop_signal = signum
        if not self.quiet:
            print(f"\n{signal.Signals(signum).name}: finishing this iteration, then saving ...")

    def weights(self) -> Mapping[str, torch.nn.Module]:
        """What must stay finite, by the prefix the divergence message names it with."""
        return {"agent.": self.agent, "obs_rms.": self.obs_rms, "reward_scaler.": self.reward_scaler}

    def close(self) -> None:
        """Stop the sampler's workers and the ray backend's actors (the folder is released by
        run)."""
        self.sampler.close()
        if self.remote is not None:
            self.remote.close()

    # ---------------------------------------------------------------- saving, resuming
    def save(self) -> Path:
        meta = {**self.sizes, "variant": self.cfg.variant, "benchmark": self.benchmark.name,
                "seed": self.cfg.seed, "iteration": self.state.iteration,
                "env_steps": self.state.env_steps, "wall_time_s": round(self.state.wall_time_s, 2),
                "device": self.cfg.launch.device, "versions": ckpt_io.versions(),
                "git_commit": self.git_commit,
                "task_sampler_rng": self.task_sampler.rng.bit_generator.state}
        path = self.folder.save(self.cfg, meta | self._learner_meta(),
                                (self.agent, self.obs_rms, self.reward_scaler),
                                self._learner_state(), self._resume_tensors())
        self.saved_iteration = self.state.iteration
        return path

    def _restore(self) -> None:
        ck = ckpt_io.load(self.folder.checkpoint, device=self.cfg.launch.device, with_optim=True)
        resume_changes(ck.cfg, self.cfg)
        self.agent.load_state_dict(ck.agent.state_dict())
        self.obs_rms.load_state_dict(ck.obs_rms.state_dict())
        self.reward_scaler.load_state_dict(ck.reward_scaler.state_dict())
        self._load_learner(ck)
        self.task_sampler.rng.bit_generator.state = ck.meta["task_sampler_rng"]
        self.state = TrainState(iteration=int(ck.meta["iteration"]), env_steps=int(ck.meta["env_steps"]),
                                wall_time_s=float(ck.meta["wall_time_s"]))
        self.saved_iteration = self.state.iteration
        if not self.quiet:
            print(f"resumed {self.out} at iteration {self.state.iteration}, "
                  f"{self.state.env_steps} env steps")


def _show(bar: Any, row: Mapping[str, float], n_roll: int) -> None:
    if bar is not None:
        bar.update(min(row["env_steps"], bar.total) - bar.n)
        bar.set_postfix(sps=f"{row['steps_per_s']:.0f}",
                        succ=f"{row['success_r1']:.2f}/{row[f'success_r{n_roll}']:.2f}")


def check_finite(row: Mapping[str, float], run: TrainingRun) -> None:
    """Raise TrainingDiverged naming the first quantity that is NaN or inf after this iteration:
    a loss (in update order: VAE, then PPO), another progress value (e.g. action_std, the exp of
    a huge log-std) but the diagnostics, or a weight. Nothing of the iteration is written yet."""
    # Diagnostics (belief/*, gate/*, virtual/*) may be NaN by design, e.g. a read-out with
    # one goal held; so may success and return in an iteration whose every env was virtual.
    exempt: tuple[str, ...] = ("vae/", "ppo/", "belief/", "gate/", "virtual/")
    if row.get("virtual/frac") == 1.0:
        exempt += ("success_", "return_")
    order = ([k for k in row if k.startswith("vae/")] + [k for k in row if k.startswith("ppo/")]
             + [k for k in row if not k.startswith(exempt)])
    bad = next((f"{k} = {row[k]}" for k in order if not math.isfinite(row[k])), None)
    if bad is None:
        for prefix, module in run.weights().items():
            name = ckpt_io.first_non_finite(dict(module.state_dict()))
            if name is not None:
                bad = f"the weight {prefix}{name}"
                break
    if bad is None:
        return
    kept = (f"the checkpoint of iteration {run.saved_iteration} is kept as it was"
            if run.saved_iteration is not None else "no checkpoint was saved")
    raise TrainingDiverged(f"training diverged at iteration {run.state.iteration}: {bad} is not "
                           f"finite; stopped, {kept} (try smaller --ppo.lr / --vae.lr)")
