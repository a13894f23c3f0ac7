"""A training run's folder: what it may hold, its lock, its progress log and its checkpoint.

`runs/NAME/` holds the live `progress.csv` (one row per iteration), TensorBoard events (`tb/`,
when tensorboard is installed) and `checkpoint/`, the checkpoint folder that is replaced
atomically at every save (cfohlr.checkpoint), with a copy of progress.csv as it was at that
save. A trainer holds the folder's lock (cfohlr.run_lock) from before it builds anything until
it ends, so no second trainer writes it. On resume, progress.csv is put back to the
checkpoint's copy: rows logged after the last save belong to iterations that will run again.

Every refusal is a RunFolderError with one line that says what is wrong and what to do.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from cfohlr import checkpoint as ckpt_io
from cfohlr import experimental, run_lock
from cfohlr.config import Config, to_dict

CHECKPOINT_DIR = "checkpoint"
RUN_FILES = frozenset({"progress.csv", "tb", "train.log", CHECKPOINT_DIR, f".{CHECKPOINT_DIR}.tmp",
                       f".{CHECKPOINT_DIR}.old", f".{CHECKPOINT_DIR}.lock"})
"""What a run folder may hold (train.log is the workbench's); a folder with anything else is not
a run, and a new run refuses it."""


class RunFolderError(ValueError):
    """--out cannot hold this run: a file, a folder that is not a run, a run that needs --resume
    or has nothing to resume, a config --resume may not change; one line."""


def check_run_folder(out: str | Path, resume: bool) -> None:
    """Raise RunFolderError when `out` cannot take a run: it names a file; a new run's `out`
    exists and holds anything a run folder does not (RUN_FILES); a resumed run's does not exist
    (whether it holds a checkpoint is RunFolder.settle's check, under the lock). Writes nothing."""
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


def resume_changes(saved: Config, cfg: Config) -> list[str]:
    """The fields ("section.name") where `cfg` differs from the checkpoint's `saved` config.
    Raises RunFolderError when one of them is part of the method: only train.* (the schedules,
    which may be extended), how the run is launched (launch.*, cfohlr.config.LaunchConfig) and
    the levers that say so (CHANGEABLE_ON_RESUME) may change on resume."""
    da, db = to_dict(saved), to_dict(cfg)
    changed: list[str] = []
    for key in da:
        if isinstance(da[key], dict):
            changed += [f"{key}.{k}" for k in da[key] if da[key][k] != db[key].get(k)]
        elif da[key] != db[key]:
            changed.append(key)
    free = ("train.", "launch.", *experimental.changeable_on_resume())
    if any(not k.startswith(free) for k in changed):
        raise RunFolderError(f"--resume: the config differs from the checkpoint's in {changed}; "
                             "only train.*, launch.* and schedules may change on resume")
    return changed


class RunFolder:
    """The folder `out` of one run, locked by this process from construction to release().

    Raises RunFolderError (an `out` this run cannot use) or run_lock.RunLockedError (another
    trainer holds it) and then holds nothing."""

    def __init__(self, out: str | Path, resume: bool) -> None:
        self.path = Path(out)
        check_run_folder(self.path, resume)
        self.path.mkdir(parents=True, exist_ok=True)
        self.lock = run_lock.RunLock(self.path / CHECKPOINT_DIR)
        self.stale_holder: int | None = self.lock.acquire()
        """The PID of a dead trainer whose lock this one took over (None: it was free)."""
        self.resume = resume
        self._tb: Any = None

    @property
    def checkpoint(self) -> Path:
        """The checkpoint folder (replaced atomically at every save)."""
        return self.path / CHECKPOINT_DIR

    @property
    def progress_csv(self) -> Path:
        return self.path / "progress.csv"

    def settle(self) -> None:
        """With the lock held: finish a save killed between its renames, then check that a resumed
        run has a checkpoint and a new one has none (RunFolderError otherwise)."""
        checkpoint = ckpt_io.recover(self.checkpoint, owner=True)
        if self.resume and not checkpoint.exists():
            raise RunFolderError(f"nothing to resume in {self.path}: it has no checkpoint yet; drop "
                                 "--resume to start a new run")
        if not self.resume and checkpoint.exists():
            raise RunFolderError(f"{self.path} already holds a checkpoint: pass --resume to continue "
                                 "it, or choose another --out")

    def start_progress(self) -> None:
        """progress.csv as the run goes on from: empty for a new run, the last save's copy on
        resume (rows logged after it belong to iterations that will run again)."""
        saved = self.checkpoint / "progress.csv"
        if self.resume and saved.exists():
            self.progress_csv.write_bytes(saved.read_bytes())
        else:
            self.progress_csv.unlink(missing_ok=True)

    def open_log(self) -> None:
        """Open the TensorBoard writer (tb/), when tensorboard is installed."""
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            return
        self._tb = SummaryWriter(str(self.path / "tb"))

    def log(self, row: Mapping[str, float]) -> None:
        """Append one iteration's row to progress.csv (a header first in a new file) and, keyed
        by its env_steps, to TensorBoard."""
        new = not self.progress_csv.exists()
        with open(self.progress_csv, "a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)
        if self._tb is not None:
            for k, v in row.items():
                if k not in ("iteration", "env_steps"):
                    self._tb.add_scalar(k, v, row["env_steps"])

    def close_log(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def save(self, cfg: Config, meta: dict[str, Any], modules: tuple[Any, Any, Any],
             optim: dict[str, Any], resume_tensors: dict[str, Any]) -> Path:
        """Write the checkpoint (cfohlr.checkpoint.save: agent, obs_rms, reward_scaler = modules),
        with this run's progress.csv copied in."""
        agent, obs_rms, reward_scaler = modules
        return ckpt_io.save(self.checkpoint, cfg, meta, agent, obs_rms, reward_scaler, optim,
                            copy_in={"progress.csv": self.progress_csv},
                            resume_tensors=resume_tensors)

    def release(self) -> None:
        """Close the log and give up the lock (idempotent)."""
        self.close_log()
        self.lock.release()
