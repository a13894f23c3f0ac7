"""`cfohlr sweep` (cfohlr.sweep): the trial plan, states and commands, bad usage in one line, and
(slow) a 2 x 2 smoke sweep that is stopped by SIGTERM, resumed by a rerun that runs only the
unfinished trials, and whose runs ship and report."""

from __future__ import annotations

import csv
import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cfohlr import checkpoint as ckpt_io
from cfohlr import cli, run_lock
from cfohlr.config import TrainConfig, preset
from cfohlr.distributed.collector import INSTALL_HINT
from cfohlr.run_folder import CHECKPOINT_DIR
from cfohlr.sweep import (
    SweepError,
    Trial,
    plan,
    progress_table,
    trial_command,
    trial_env_steps,
    trial_state,
)
from cfohlr.train import Trainer

H = 10
STEPS_PER_ITER = 4 * 2 * H  # smoke: 4 envs, 2 rollouts of H steps


def test_plan_names_trials_like_cfohlr_train(tmp_path: Path) -> None:
    trials = plan("smoke", ["varibad", "no_c2f"], [0, 1], tmp_path / "runs")
    assert [t.name for t in trials] == ["smoke-varibad-s0", "smoke-varibad-s1", "smoke-no_c2f-s0",
                                        "smoke-no_c2f-s1"]
    assert all(t.out.parent == (tmp_path / "runs").absolute() for t in trials)
    for args, match in ((("smoke", ["nope"], [0]), "unknown variant"),
                        (("smoke", ["varibad"], [1, 1]), "repeats 1"),
                        (("smoke", ["varibad"], [-1]), ">= 0"),
                        (("ml99", ["varibad"], [0]), "unknown preset"),
                        (("smoke", [], [0]), "at least one")):
        with pytest.raises(SweepError, match=match):
            plan(*args, tmp_path)


@pytest.fixture(scope="module")
def one_iteration(tmp_path_factory: pytest.TempPathFactory) -> Trial:
    """A smoke varibad run of one iteration, saved: a trial with a checkpoint."""
    base = preset("smoke")
    cfg = dataclasses.replace(base, variant="varibad", env=dataclasses.replace(base.env, horizon=H),
                              train=TrainConfig(total_env_steps=STEPS_PER_ITER))
    trial = plan("smoke", ["varibad"], [0], tmp_path_factory.mktemp("runs"))[0]
    Trainer(cfg, trial.out, quiet=True).run()
    return trial


def test_trial_state_reads_the_run_folder(one_iteration: Trial, tmp_path: Path) -> None:
    assert trial_env_steps(one_iteration) == STEPS_PER_ITER
    assert trial_state(one_iteration, STEPS_PER_ITER) == "done"
    assert trial_state(one_iteration, 2 * STEPS_PER_ITER) == "resume"  # a larger budget goes on
    fresh = Trial("smoke", "varibad", 1, tmp_path / "smoke-varibad-s1")
    assert trial_state(fresh, 1) == "new"
    fresh.out.mkdir()
    (fresh.out / "train.log").write_text("a killed first attempt\n")  # still a run folder
    assert trial_state(fresh, 1) == "new"
    (fresh.out / "notes.txt").write_text("mine")
    with pytest.raises(SweepError, match="not a cfohlr run folder"):
        trial_state(fresh, 1)
    lock = run_lock.RunLock(one_iteration.out / CHECKPOINT_DIR)
    lock.acquire()
    try:
        with pytest.raises(SweepError, match="in use by another trainer"):
            trial_state(one_iteration, 1)
    finally:
        lock.release()


def test_trial_command_is_cfohlr_train(one_iteration: Trial) -> None:
    cmd = trial_command(one_iteration, "resume", 640, 3, ["--env.horizon", "10"])
    assert cmd[:4] == [sys.executable, "-m", "cfohlr", "train"]
    text = " ".join(cmd)
    assert f"--out {one_iteration.out} --quiet --resume --variant varibad --seed 0" in text
    assert "--train.total-env-steps 640 --launch.update-threads 3 --env.horizon 10" in text
    for spelling in ("--launch.update-threads", "--launch.update_threads", "--train.update-threads",
                     "--train.update_threads"):  # today's flag or an old alias: the trial's own
        own = trial_command(one_iteration, "new", 640, 3, [spelling, "1"])
        assert "--resume" not in own and own[-2:] == [spelling, "1"]
        assert not any("update" in a for a in own[:-2]), own
        own = trial_command(one_iteration, "new", 640, 3, [f"{spelling}=1"])
        assert not any("update" in a for a in own[:-1]), own


def test_progress_table_shows_steps_success_and_host(one_iteration: Trial) -> None:
    other = Trial("smoke", "no_c2f", 0, one_iteration.out.parent / "smoke-no_c2f-s0")
    rows = {other.name: {"status": "running", "host": "node-2", "env_steps": "40",
                         "success_r1": "0.25", "success_r2": "0.5", "steps_per_s": "812.4"}}
    table = progress_table([one_iteration, other], {one_iteration.name: "done",
                                                    other.name: "running"}, rows, 80)
    head, done, running = table.splitlines()
    assert head.split()[:3] == ["trial", "status", "env"]
    assert done.split() == ["smoke-varibad-s0", "done", "80", "100"]
    assert running.split() == ["smoke-no_c2f-s0", "running", "40", "50", "0.25/0.50", "812", "node-2"]


def test_sweep_bad_usage_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    base = ["sweep", "--variants", "varibad", "--seeds", "0", "--preset", "smoke", "--budget", "80",
            "--out", str(tmp_path)]

    def fails(*argv: str, status: int = 2) -> str:
        assert cli.main([*base, *argv]) == status
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("cfohlr sweep: "), err
        return err

    assert "the sweep sets it" in fails("--", "--seed", "3")
    assert "env.horizon" in fails("--", "--env.horizon", "0")
    monkeypatch.setitem(sys.modules, "ray", None)  # not installed
    assert INSTALL_HINT in fails("--", "--env.horizon", "10")
    assert not (tmp_path / "smoke-varibad-s0").exists()  # nothing was started


# ------------------------------------------------------------------------------ end to end


def _sweep(out: Path) -> list[str]:
    return [sys.executable, "-m", "cfohlr", "sweep", "--variants", "varibad", "no_c2f", "--seeds",
            "0", "1", "--preset", "smoke", "--budget", str(BUDGET), "--out", str(out),
            "--cpus-per-trial", "1", "--poll", "0.5", "--", "--env.horizon", str(H),
            "--launch.checkpoint-every", "1"]


BUDGET = 6 * STEPS_PER_ITER


def _steps(trials: list[Trial]) -> dict[str, int | None]:
    out = {}
    for t in trials:
        try:
            out[t.name] = trial_env_steps(t)
        except ckpt_io.CheckpointError:  # a save in flight
            out[t.name] = None
    return out


@pytest.mark.slow
def test_sweep_survives_sigterm_resumes_only_unfinished_and_ships(tmp_path: Path) -> None:
    from cfohlr import ship
    from cfohlr.report import write_report

    runs = tmp_path / "runs"
    trials = plan("smoke", ["varibad", "no_c2f"], [0, 1], runs)
    env = dict(os.environ)
    env.pop("RAY_ADDRESS", None)
    proc = subprocess.Popen(_sweep(runs), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        # Stop once one trial is done and another has a checkpoint short of the budget.
        deadline = time.monotonic() + 400
        while time.monotonic() < deadline and proc.poll() is None:
            steps = _steps(trials)
            if (any(s == BUDGET for s in steps.values())
                    and any(s is not None and s < BUDGET for s in steps.values())):
                break
            time.sleep(0.3)
        assert proc.poll() is None, proc.stdout.read()
        proc.send_signal(signal.SIGTERM)
        output, _ = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, output
    assert "stopped by SIGTERM" in output
    stopped = _steps(trials)
    done = {n for n, s in stopped.items() if s == BUDGET}
    assert done and len(done) < len(trials), stopped
    assert any(s is not None and 0 < s < BUDGET for s in stopped.values()), stopped  # saved on stop
    kept = {n: (runs / n / CHECKPOINT_DIR / "model.safetensors").stat().st_mtime_ns for n in done}

    rerun = subprocess.run(_sweep(runs), env=env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert all(s == BUDGET for s in _steps(trials).values())
    for n, mtime in kept.items():  # finished trials were not run again
        assert (runs / n / CHECKPOINT_DIR / "model.safetensors").stat().st_mtime_ns == mtime
    for n, s in stopped.items():
        # Two attempts (stopped, then --resume: a new run would have been refused, the folder
        # holds a checkpoint); one progress row per iteration, none repeated or lost.
        attempts = (runs / n / "train.log").read_text().count("checkpoint: ")
        if s is not None:
            assert attempts == (1 if s == BUDGET else 2), (n, s)
        with open(runs / n / "progress.csv", newline="") as fh:
            iterations = [int(r["iteration"]) for r in csv.DictReader(fh)]
        assert iterations == list(range(1, BUDGET // STEPS_PER_ITER + 1)), (n, iterations)

    # The runs feed ship and report as any `cfohlr train` run does.
    shipped = tmp_path / "checkpoints"
    for t in trials:
        ship.ship(t.out, shipped / t.name, goals=1, latents=False, machine="a test machine",
                  progress=False)
    written = write_report(shipped, tmp_path / "results.md")
    text = (tmp_path / "results.md").read_text()
    assert written and "varibad" in text and "no_c2f" in text
