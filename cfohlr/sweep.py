"""Seed x variant sweeps on Ray: one trial per (variant, seed), each a normal `cfohlr train` run.

A trial is a Ray task holding its CPUs (and GPUs) for as long as it runs; the task starts
`python -m cfohlr train` in a subprocess on whichever node Ray placed it, writing the run folder
`OUT/PRESET-VARIANT-sSEED/` exactly as `cfohlr train --out` does (its output goes to the folder's
train.log), so `cfohlr ship`, `cfohlr report` and the workbench read it unchanged. Ray Core
tasks, not Tune: the trainer already checkpoints, resumes and logs, and a Tune trial would wrap
those in a second checkpoint and result format for no gain.

The run folders are the sweep's whole state: a rerun keeps every trial whose checkpoint reached
the budget, resumes (`--resume`) every trial with an earlier checkpoint and starts the others.
A stop (SIGTERM or Ctrl-C to the sweep) is passed to every running trainer, which finishes its
iteration, saves and exits; trials not yet started are not started. A second signal stops at
once (the trainers then save on their own SIGTERM when Ray goes away).

On a cluster the output folder must be on a filesystem every node mounts at the same path
(docs/distributed.md).
"""

from __future__ import annotations

import csv
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from cfohlr import checkpoint as ckpt_io
from cfohlr import run_lock
from cfohlr.config import PRESETS, VARIANTS, preset
from cfohlr.config_migration import launch_field_of
from cfohlr.distributed import import_ray, init_ray
from cfohlr.run_folder import CHECKPOINT_DIR, RunFolderError, check_run_folder

LOG_FILE = "train.log"
"""A trial's trainer output, in its run folder (a name run folders may hold)."""


class SweepError(ValueError):
    """A sweep that cannot start: bad variants, seeds, budget or resources, or a run folder that
    is not a run or is held by another trainer; one line."""


@dataclasses.dataclass(frozen=True)
class Trial:
    """One (variant, seed) of a sweep and its run folder."""

    preset: str
    variant: str
    seed: int
    out: Path

    @property
    def name(self) -> str:
        """PRESET-VARIANT-sSEED: the folder name `cfohlr train` gives by default."""
        return self.out.name


def plan(preset_name: str, variants: Sequence[str], seeds: Sequence[int], out: str | Path
         ) -> list[Trial]:
    """The trials of a sweep, variant-major (every seed of the first variant first); raises
    SweepError for an unknown preset or variant, a repeated or negative seed, or none given."""
    if preset_name not in PRESETS:
        raise SweepError(f"unknown preset {preset_name!r}; choose one of {', '.join(PRESETS)}")
    if not variants or not seeds:
        raise SweepError("a sweep needs at least one variant and one seed")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SweepError(f"unknown variant(s) {', '.join(unknown)}; choose from {', '.join(VARIANTS)}")
    for name, values in (("variant", list(variants)), ("seed", list(seeds))):
        repeated = sorted({str(v) for v in values if values.count(v) > 1})
        if repeated:
            raise SweepError(f"--{name}s repeats {', '.join(repeated)}")
    if any(s < 0 for s in seeds):
        raise SweepError(f"seeds must be >= 0, got {list(seeds)}")
    root = Path(out).absolute()  # trial tasks may run in another working directory
    return [Trial(preset_name, v, s, root / f"{preset_name}-{v}-s{s}") for v in variants for s in seeds]


def trial_env_steps(trial: Trial) -> int | None:
    """Env steps of the trial's last checkpoint, None when it has none yet (a save killed
    between its renames is finished first, as the trainer would)."""
    folder = ckpt_io.resolve(trial.out / CHECKPOINT_DIR)
    if not folder.is_dir():
        return None
    return int(ckpt_io.read_meta(folder)["env_steps"])


def trial_state(trial: Trial, budget: int) -> str:
    """'done' (its checkpoint reached the budget), 'resume' (an earlier checkpoint) or 'new'.
    Raises SweepError when the folder cannot hold the run or a live trainer holds it."""
    pid = run_lock.lock_holder(trial.out / CHECKPOINT_DIR)
    if pid is not None:
        raise SweepError(run_lock.in_use_message(trial.out, pid))
    try:
        check_run_folder(trial.out, resume=False)  # a run folder holds only run files, resumed or not
    except RunFolderError as e:
        raise SweepError(str(e)) from None
    try:
        steps = trial_env_steps(trial)
    except ckpt_io.CheckpointError as e:
        raise SweepError(f"{trial.name}: {e}") from None
    if steps is None:
        return "new"
    return "done" if steps >= budget else "resume"


def default_cpus(preset_name: str) -> int:
    """CPUs a trial of the preset holds: its env worker processes (the learner waits while
    they step), at least one."""
    return max(1, preset(preset_name).launch.n_workers)


def trial_command(trial: Trial, state: str, budget: int, cpus: int, extra: Sequence[str]) -> list[str]:
    """The `cfohlr train` command of a trial in state 'new' or 'resume'. extra: Config fields
    (tyro syntax) for every trial; the update threads default to the trial's CPUs, so trials
    sharing a node do not oversubscribe it."""
    cmd = [sys.executable, "-m", "cfohlr", "train", "--preset", trial.preset, "--out", str(trial.out),
           "--quiet"]
    if state == "resume":
        cmd.append("--resume")
    cmd += ["--variant", trial.variant, "--seed", str(trial.seed),
            "--train.total-env-steps", str(budget)]
    if not any(launch_field_of(a) == "update_threads" for a in extra):
        cmd += ["--launch.update-threads", str(cpus)]
    return cmd + list(extra)


def last_progress(out: Path) -> dict[str, str]:
    """The last row of a run folder's progress.csv ({} when there is none yet)."""
    try:
        with open(out / "progress.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, csv.Error):
        return {}
    return rows[-1] if rows else {}


# --------------------------------------------------------------------------------------------
# What runs on Ray


class Coordinator:
    """A Ray actor (no CPU): the stop flag every trial polls and the progress they report."""

    def __init__(self) -> None:
        self.stop_requested = False
        self.rows: dict[str, dict[str, Any]] = {}

    def stop(self) -> None:
        self.stop_requested = True

    def stopping(self) -> bool:
        return self.stop_requested

    def report(self, name: str, row: dict[str, Any]) -> None:
        self.rows[name] = row

    def snapshot(self) -> dict[str, dict[str, Any]]:
        return dict(self.rows)


def _die_with_parent() -> None:
    # Runs in the trainer's process before exec: SIGTERM when its Ray worker dies (the sweep
    # killed, Ray shut down), so it saves instead of training on as an orphan holding its lock.
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def run_trial(coordinator: Any, name: str, cmd: list[str], out: str, poll_s: float) -> dict[str, Any]:
    """The body of a trial's Ray task: run the trainer, report its progress every poll_s
    seconds, pass the sweep's stop on as SIGTERM. Returns {"name", "returncode" (None: not
    started, the sweep was stopping), "host"}."""
    import ray

    host = socket.gethostname()
    if ray.get(coordinator.stopping.remote()):
        return {"name": name, "returncode": None, "host": host}
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / LOG_FILE, "ab") as log:
        # A session of its own: a signal to the sweep's process group reaches the trainer once,
        # through this task, not twice (a second signal makes it stop without saving).
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, preexec_fn=_die_with_parent)
        coordinator.report.remote(name, {"status": "running", "host": host})
        signalled = False
        while proc.poll() is None:
            time.sleep(poll_s)
            if not signalled and ray.get(coordinator.stopping.remote()):
                proc.send_signal(signal.SIGTERM)
                signalled = True
            coordinator.report.remote(name, {"status": "stopping" if signalled else "running",
                                             "host": host, **last_progress(folder)})
    return {"name": name, "returncode": proc.returncode, "host": host}


# --------------------------------------------------------------------------------------------
# The driver


@dataclasses.dataclass
class SweepResult:
    """How each trial ended: 'done', 'stopped', 'not started' or 'failed (...)'."""

    status: dict[str, str]
    stop_signal: int | None = None

    @property
    def ok(self) -> bool:
        return all(s == "done" for s in self.status.values())


def _outcome(trial: Trial, returncode: int | None, budget: int) -> str:
    if returncode is None:
        return "not started"
    try:
        steps = trial_env_steps(trial)
    except ckpt_io.CheckpointError:
        steps = None
    if returncode == 0 and steps is not None and steps >= budget:
        return "done"
    if returncode in (128 + signal.SIGTERM, 128 + signal.SIGINT):
        return "stopped"
    return f"failed (exit {returncode}; see {trial.out / LOG_FILE})"


def progress_table(trials: Sequence[Trial], status: dict[str, str], rows: dict[str, dict[str, Any]],
                   budget: int) -> str:
    """The live table: per trial its status, env steps of the budget, last success (rollout 1 /
    last rollout), speed and host."""
    head = ("trial", "status", "env steps", "%", "success r1/rN", "steps/s", "host")
    lines = [head]
    for t in trials:
        row = rows.get(t.name, {})
        steps = row.get("env_steps")
        if steps is None and status[t.name] == "done":
            steps = trial_env_steps(t)
        r_last = max((k for k in row if k.startswith("success_r") and k[9:].isdigit()),
                     key=lambda k: int(k[9:]), default=None)
        succ = (f"{float(row['success_r1']):.2f}/{float(row[r_last]):.2f}"
                if "success_r1" in row and r_last else "")
        sps = f"{float(row['steps_per_s']):.0f}" if "steps_per_s" in row else ""
        pct = f"{100 * int(float(steps)) / budget:.0f}" if steps is not None else ""
        lines.append((t.name, status[t.name], "" if steps is None else str(int(float(steps))), pct,
                      succ, sps, str(row.get("host", ""))))
    widths = [max(len(r[i]) for r in lines) for i in range(len(head))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in lines)


def run_sweep(trials: Sequence[Trial], budget: int, *, cpus_per_trial: int, gpus_per_trial: float = 0,
              extra: Sequence[str] = (), poll_s: float = 2.0,
              show: Callable[[str, dict[str, str]], None] | None = None) -> SweepResult:
    """Run every trial not yet done to `budget` env steps on Ray (started or joined by
    cfohlr.distributed.init_ray), at most as many at once as the cluster's resources allow.
    show(table, status) is called whenever the table changes (status: trial name -> status).
    SIGTERM / SIGINT: stop (module docstring); the result's stop_signal names it. Raises
    SweepError before starting anything when a trial's folder cannot be used or no node can hold
    a trial's resources."""
    if budget < 1:
        raise SweepError(f"--budget must be >= 1 env step, got {budget}")
    if cpus_per_trial < 1 or gpus_per_trial < 0:
        raise SweepError(f"resources per trial must be >= 1 CPU and >= 0 GPUs, got "
                         f"{cpus_per_trial} and {gpus_per_trial}")
    states = {t.name: trial_state(t, budget) for t in trials}
    status = {t.name: ("done" if states[t.name] == "done" else "queued") for t in trials}
    todo = [t for t in trials if states[t.name] != "done"]
    result = SweepResult(status)
    if not todo:
        if show is not None:
            show(progress_table(trials, status, {}, budget), dict(status))
        return result
    ray = import_ray()
    owns = init_ray()
    try:
        _check_resources(ray, cpus_per_trial, gpus_per_trial)
        coordinator = ray.remote(num_cpus=0)(Coordinator).remote()
        task = ray.remote(run_trial).options(num_cpus=cpus_per_trial, num_gpus=gpus_per_trial,
                                             max_retries=0)
        pending = {task.remote(coordinator, t.name, trial_command(t, states[t.name], budget,
                                                                   cpus_per_trial, extra),
                               str(t.out), poll_s): t for t in todo}
        _drive(ray, coordinator, pending, trials, budget, result, poll_s, show)
    finally:
        if owns:
            ray.shutdown()
    return result


def _check_resources(ray: Any, cpus: int, gpus: float) -> None:
    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    if not any(r.get("CPU", 0) >= cpus and r.get("GPU", 0) >= gpus for r in nodes):
        biggest = max((r.get("CPU", 0) for r in nodes), default=0)
        raise SweepError(f"no Ray node has {cpus} CPUs and {gpus} GPUs for a trial (the largest has "
                         f"{biggest:.0f} CPUs); lower --cpus-per-trial / --gpus-per-trial")


def _drive(ray: Any, coordinator: Any, pending: dict[Any, Trial], trials: Sequence[Trial],
           budget: int, result: SweepResult, poll_s: float,
           show: Callable[[str, dict[str, str]], None] | None) -> None:
    """Wait for the trials, redrawing the table; the signal handlers turn a stop into the
    coordinator's flag (first signal) or an immediate cancel (second)."""
    status = result.status

    def on_signal(signum: int, frame: Any) -> None:
        if result.stop_signal is not None:
            raise KeyboardInterrupt
        result.stop_signal = signum
        coordinator.stop.remote()
        for t in pending.values():
            if status[t.name] == "queued":
                status[t.name] = "not started"

    handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    shown = None
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=poll_s)
            for ref in ready:
                trial = pending.pop(ref)
                try:
                    out = ray.get(ref)
                    status[trial.name] = _outcome(trial, out["returncode"], budget)
                except ray.exceptions.RayError as e:
                    lines = str(e).strip().splitlines()
                    status[trial.name] = f"failed ({lines[-1] if lines else type(e).__name__})"
            rows = ray.get(coordinator.snapshot.remote())
            for t in pending.values():
                if status[t.name] in ("queued", "running", "stopping") and t.name in rows:
                    status[t.name] = rows[t.name]["status"]
            table = progress_table(trials, status, rows, budget)
            if show is not None and table != shown:
                show(table, dict(status))
                shown = table
    except KeyboardInterrupt:
        for ref, t in pending.items():
            ray.cancel(ref, force=True)
            status[t.name] = "stopped"
        raise
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)


def environment_note() -> str:
    """Where the trials run: the RAY_ADDRESS cluster, or this machine."""
    address = os.environ.get("RAY_ADDRESS")
    return f"on the Ray cluster at {address}" if address else "on a Ray started on this machine"
