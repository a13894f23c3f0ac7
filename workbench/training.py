"""Training runs started from the workbench: `python -m cfohlr train` as a child process.

The child writes runs/NAME/ (progress.csv, checkpoint/, tb/) and its output to runs/NAME/train.log.
Stopping sends SIGTERM: the trainer finishes its iteration, saves and exits 143 (128 + SIGTERM;
0 in older versions). A SIGTERM that
arrives before the trainer has installed its handler (while it still imports) ends it at once,
with nothing saved.
"""

from __future__ import annotations

import csv
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from workbench.checkpoints import REPO, runs_dir

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
STOPPED_BY_SIGTERM = 128 + signal.SIGTERM
"""`cfohlr train`'s exit status after SIGTERM once it has saved (older versions exit 0)."""


def command(preset: str, variant: str, seed: int, total_env_steps: int | None, out: Path,
            resume: bool = False) -> list[str]:
    """The command line of one run (sys.executable, so the child uses this environment)."""
    cmd = [sys.executable, "-m", "cfohlr", "train", "--preset", preset, "--out", str(out),
           "--quiet", "--variant", variant, "--seed", str(int(seed))]
    if total_env_steps:
        cmd += ["--train.total-env-steps", str(int(total_env_steps))]
    if resume:
        cmd.append("--resume")
    return cmd


def read_rows(run: Path) -> list[dict[str, str]]:
    """progress.csv of a run folder (empty while the first iteration runs)."""
    file = run / "progress.csv"
    try:
        with open(file, newline="") as fh:
            return list(csv.DictReader(fh))
    except FileNotFoundError:
        return []


@dataclass
class TrainingJob:
    """One child process and its run folder."""

    name: str
    out: Path
    cmd: list[str]
    process: subprocess.Popen
    total_env_steps: int
    started_at: float = field(default_factory=time.time)
    stop_requested: bool = False

    @property
    def log(self) -> Path:
        return self.out / "train.log"

    @property
    def running(self) -> bool:
        return self.process.poll() is None

    @property
    def returncode(self) -> int | None:
        return self.process.poll()

    def stop(self) -> None:
        """Ask the trainer to save and exit (SIGTERM)."""
        if self.running:
            self.stop_requested = True
            self.process.send_signal(signal.SIGTERM)

    def wait(self, timeout: float | None = None) -> int:
        return self.process.wait(timeout)

    def status(self) -> str:
        """running, stopping, finished, stopped or failed (exit code N)."""
        rc = self.returncode
        if rc is None:
            return "stopping" if self.stop_requested else "running"
        if rc == 0:
            return "stopped (saved)" if self.stop_requested else "finished"
        if rc == STOPPED_BY_SIGTERM and self.stop_requested:
            return "stopped (saved)"
        if rc == -signal.SIGTERM and self.stop_requested:
            return "stopped before its first iteration (nothing saved)"
        return f"failed (exit code {rc})"

    def last_row(self) -> dict[str, Any] | None:
        rows = read_rows(self.out)
        return rows[-1] if rows else None

    def eta_s(self) -> float | None:
        """Seconds left to total_env_steps at the last iteration's speed (None before the first
        row, or without a speed or a target)."""
        row = self.last_row()
        try:
            done, speed = float(row["env_steps"]), float(row["steps_per_s"])  # type: ignore[index]
        except (TypeError, KeyError, ValueError):
            return None
        if self.total_env_steps <= 0 or speed <= 0:
            return None
        return max(0.0, (self.total_env_steps - done) / speed)

    def log_tail(self, lines: int = 15) -> str:
        try:
            text = self.log.read_text(errors="replace")
        except OSError:
            return ""
        # The trainer's progress bar redraws with carriage returns: keep the last state.
        return "\n".join(line.rsplit("\r", 1)[-1] for line in text.splitlines()[-lines:])

    @property
    def checkpoint(self) -> Path:
        return self.out / "checkpoint"


def start(preset: str, variant: str, seed: int, total_env_steps: int | None, name: str,
          runs: Path | None = None, resume: bool = False) -> TrainingJob:
    """Start a run in RUNS/NAME; ValueError for a bad name or a folder that already holds a
    checkpoint (unless resume)."""
    name = name.strip()
    if not _NAME.match(name):
        raise ValueError(f"run name {name!r}: use letters, digits, '-', '_' and '.', "
                         "starting with a letter or digit")
    out = (runs or runs_dir()) / name
    if (out / "checkpoint").exists() and not resume:
        raise ValueError(f"{out} already holds a checkpoint: choose another name, or tick "
                         "'resume' to continue it")
    if resume and not (out / "checkpoint").exists():
        raise ValueError(f"nothing to resume in {out}: it has no checkpoint yet")
    out.mkdir(parents=True, exist_ok=True)
    cmd = command(preset, variant, seed, total_env_steps, out, resume)
    with open(out / "train.log", "ab") as log:
        log.write(f"$ {' '.join(cmd)}\n".encode())
        log.flush()
        process = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO,
                                   env={**os.environ, "PYTHONUNBUFFERED": "1"})
    return TrainingJob(name, out, cmd, process, int(total_env_steps or 0))


def fmt_duration(seconds: float) -> str:
    """12 s, 4 min 05 s, 3 h 20 min."""
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def tensorboard_command(runs: Path | None = None) -> str:
    """The command that shows every run's TensorBoard events (RUN/tb/), from the repository."""
    root = runs or runs_dir()
    try:
        shown = root.resolve().relative_to(REPO.resolve())
    except ValueError:
        shown = root
    return f"tensorboard --logdir {shown} --host 127.0.0.1"


def tensorboard_note() -> str:
    """Whether tensorboard is installed here."""
    import importlib.util

    if importlib.util.find_spec("tensorboard") is None:
        return "after `pip install tensorboard`; then http://127.0.0.1:6006"
    return "then http://127.0.0.1:6006"


def list_runs(runs: Path | None = None) -> list[Path]:
    """Run folders (holding progress.csv or a checkpoint), newest first."""
    root = runs or runs_dir()
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")
             and ((p / "progress.csv").exists() or (p / "checkpoint").exists())]
    return sorted(found, key=lambda p: p.stat().st_mtime, reverse=True)
