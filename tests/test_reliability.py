"""Training that never loses work or lies (issue 19): the non-finite guard, the lock on the run
folder, determinism by default, recovery of a save killed between its renames, checksums, and
one-line errors for bad values."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from cfohlr import checkpoint as ckpt_io
from cfohlr import run_lock
from cfohlr.cli import main as cli_main
from cfohlr.config import ConfigError, TrainConfig, config_problems, preset, validate
from cfohlr.models.factory import build_modules
from cfohlr.run_folder import RunFolderError, check_run_folder
from cfohlr.tasks.instructions import ALL_CLASSES
from cfohlr.train import Trainer
from cfohlr.train_loop import TrainingDiverged

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "cfohlr"]
TIMING = {"wall_time_s", "steps_per_s", "collect_steps_per_s"}


def cfohlr(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + list(args), cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def untimed(path: Path) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows(path)]


def smoke(iterations: int, **launch) -> object:
    cfg = preset("smoke")
    return dataclasses.replace(cfg, train=TrainConfig(total_env_steps=iterations * cfg.steps_per_iter),
                               launch=dataclasses.replace(cfg.launch, **launch))


def one_line(text: str) -> str:
    """The single non-empty line of a command's stderr (progress bars of model loading aside)."""
    lines = [ln for ln in text.splitlines() if ln.strip() and "Loading weights" not in ln]
    assert len(lines) == 1 and "Traceback" not in text, text
    return lines[0]


def saved_checkpoint(path: Path, **meta_changes) -> Path:
    """A small random checkpoint (smoke, no_c2f: no sentence encoder needed)."""
    cfg = dataclasses.replace(preset("smoke"), variant="no_c2f")
    torch.manual_seed(0)
    sizes = {"obs_dim": 39, "act_dim": 4, "instr_dim": 0, "n_components": 1}
    agent, obs_rms, scaler = build_modules(cfg, **sizes)
    meta = {**sizes, "variant": "no_c2f", "benchmark": "smoke", "seed": 0, "iteration": 1,
            "env_steps": 320, "wall_time_s": 1.0, **meta_changes}
    return ckpt_io.save(path, cfg, meta, agent, obs_rms, scaler)


def edit_json(file: Path, edit) -> None:
    data = json.loads(file.read_text())
    edit(data)
    file.write_text(json.dumps(data))


# ---------------------------------------------------------------- the non-finite guard
def test_diverging_run_stops_in_one_line_and_keeps_its_checkpoint_finite(tmp_path):
    out = tmp_path / "run"
    proc = cfohlr("train", "--preset", "smoke", "--ppo.lr", "1e6", "--vae.lr", "1e6", "--out", str(out),
                  "--quiet", "--launch.checkpoint-every", "1", "--train.total-env-steps", "3200")
    assert proc.returncode == 1
    line = one_line(proc.stderr)
    assert "diverged at iteration" in line and "not finite" in line, line
    # Nothing non-finite was written: no row (the first iteration's action std overflows
    # already, so there may be none) and no checkpoint holds a NaN or inf.
    logged = rows(out / "progress.csv") if (out / "progress.csv").exists() else []
    assert len(logged) < 10  # stopped long before the budget
    for r in logged:
        assert all(math.isfinite(float(v)) for v in r.values()), r
    if (out / "checkpoint").exists():  # the last good save: finite, loadable, before the NaN
        ck = ckpt_io.load(out)
        assert ck.meta["iteration"] <= len(logged)
        assert ckpt_io.first_non_finite(load_file(out / "checkpoint" / "model.safetensors")) is None


def test_a_non_finite_weight_stops_the_run_and_leaves_the_checkpoint_untouched(tmp_path):
    out = tmp_path / "run"
    Trainer(smoke(1), out, quiet=True).run()
    before = {f.name: f.read_bytes() for f in (out / "checkpoint").iterdir()}
    trainer = Trainer(smoke(3, checkpoint_every=1), out, resume=True, quiet=True)
    real = trainer.iteration

    def poisoned() -> dict[str, float]:
        row = real()
        with torch.no_grad():
            trainer.agent.log_std.fill_(float("nan"))
        return row

    trainer.iteration = poisoned
    with pytest.raises(TrainingDiverged) as info:
        trainer.run()
    msg = str(info.value)
    assert "iteration 2" in msg and "agent.log_std" in msg and "iteration 1 is kept" in msg
    assert "\n" not in msg
    assert {f.name: f.read_bytes() for f in (out / "checkpoint").iterdir()} == before
    assert len(rows(out / "progress.csv")) == 1  # the diverged iteration was not logged
    assert run_lock.lock_holder(out / "checkpoint") is None  # and the lock was released


def test_checkpoints_with_non_finite_tensors_are_refused_in_one_line(tmp_path):
    ck = saved_checkpoint(tmp_path / "ck")
    from safetensors.torch import save_file

    tensors = load_file(ck / "model.safetensors")
    name = next(k for k, v in tensors.items() if v.is_floating_point() and v.numel() > 1)
    tensors[name][0] = float("nan")
    save_file(tensors, ck / "model.safetensors")
    edit_json(ck / "meta.json", lambda m: m.pop("checksums"))
    with pytest.raises(ckpt_io.CheckpointError, match="non-finite") as info:
        ckpt_io.load(ck)
    assert name in str(info.value) and "\n" not in str(info.value)
    for command in (["info", str(ck)], ["evaluate", str(ck), "--goals", "1", "--no-write", "--quiet"]):
        proc = cfohlr(*command)
        assert proc.returncode == 1 and "non-finite" in one_line(proc.stderr), proc.stderr


# ---------------------------------------------------------------- the lock on the run folder
def test_two_trainers_on_one_folder_the_second_is_refused_with_the_holders_pid(tmp_path):
    out = tmp_path / "run"
    first = subprocess.Popen(CLI + ["train", "--preset", "smoke", "--out", str(out), "--quiet",
                                    "--train.total-env-steps", "10000000"], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end = time.time() + 180
        while run_lock.lock_holder(out / "checkpoint") != first.pid:
            assert first.poll() is None and time.time() < end, first.stderr and first.stderr.read()
            time.sleep(0.1)
        for extra in ([], ["--resume"], ["--seed", "1"]):
            second = cfohlr("train", "--preset", "smoke", "--out", str(out), "--quiet", *extra)
            assert second.returncode == 1, second.stderr
            line = one_line(second.stderr)
            assert f"PID {first.pid}" in line and "in use" in line, line
        # Refused by the Trainer itself too (the CLI's early check aside).
        with pytest.raises(run_lock.RunLockedError, match=f"PID {first.pid}"):
            Trainer(smoke(1), out, resume=True, quiet=True)
        while not (out / "checkpoint" / "meta.json").exists():
            assert first.poll() is None and time.time() < end
            time.sleep(0.1)
        first.send_signal(signal.SIGINT)
        _, err = first.communicate(timeout=180)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 128 + signal.SIGINT, err[-2000:]  # saved, then 130
    ck = ckpt_io.load(out)
    iterations = [int(r["iteration"]) for r in rows(out / "progress.csv")]
    assert iterations == list(range(1, ck.meta["iteration"] + 1))


LOCK_AND_DIE = r"""
import os, sys
from cfohlr import run_lock
lock = run_lock.RunLock(sys.argv[1])
lock.acquire()
print("locked", flush=True)
os.kill(os.getpid(), 9)
"""


def test_a_lock_whose_holder_died_is_taken_over(tmp_path):
    path = tmp_path / "run" / "checkpoint"
    path.parent.mkdir()
    proc = subprocess.run([sys.executable, "-c", LOCK_AND_DIE, str(path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.stdout.strip() == "locked" and proc.returncode == -9
    assert run_lock.lock_holder(path) is None  # the kernel dropped the dead holder's lock
    lock = run_lock.RunLock(path)
    stale = lock.acquire()
    assert isinstance(stale, int) and stale != os.getpid()  # the dead holder, named
    with pytest.raises(run_lock.RunLockedError, match=f"PID {os.getpid()}"):
        run_lock.RunLock(path).acquire(wait_s=0.1)
    assert run_lock.lock_holder(path) == os.getpid()
    lock.release()
    assert run_lock.lock_holder(path) is None
    assert run_lock.RunLock(path).acquire() is None  # released cleanly: nothing stale


# ---------------------------------------------------------------- determinism
@pytest.mark.slow  # 4 ml1 iterations: minutes on 2 cores
def test_two_default_ml1_runs_are_bit_identical(tmp_path):
    """The issue's check: `--preset ml1 --train.total-env-steps 10000` twice, default
    update_threads (all cores): identical progress.csv (timing aside) and weights. Before, the
    decoder's gather backward (index_put_ with accumulate) added in thread order."""
    cfg = preset("ml1")
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, total_env_steps=10_000))
    assert cfg.launch.update_threads == 0
    for name in ("a", "b"):
        Trainer(cfg, tmp_path / name, quiet=True).run()
    assert untimed(tmp_path / "a" / "progress.csv") == untimed(tmp_path / "b" / "progress.csv")
    a = load_file(tmp_path / "a" / "checkpoint" / "model.safetensors")
    b = load_file(tmp_path / "b" / "checkpoint" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_determinism_is_restored_after_a_run(tmp_path):
    torch.use_deterministic_algorithms(False)
    Trainer(smoke(1), tmp_path / "run", quiet=True).run()
    assert not torch.are_deterministic_algorithms_enabled()


# ---------------------------------------------------------------- a save killed between renames
def killed_between_renames(run: Path, previous: Path) -> None:
    """Turn a run folder into what a kill between save's two renames leaves: the previous
    checkpoint (a copy in `previous`) as .checkpoint.old, the new complete one as .checkpoint.tmp."""
    os.rename(run / "checkpoint", run / ".checkpoint.tmp")
    shutil.copytree(previous, run / ".checkpoint.old")


def test_a_kill_between_the_renames_resumes_from_the_newer_complete_copy(tmp_path):
    full = tmp_path / "full"
    Trainer(smoke(3), full, quiet=True).run()
    run = tmp_path / "run"
    Trainer(smoke(1), run, quiet=True).run()
    shutil.copytree(run / "checkpoint", tmp_path / "iteration-1")
    Trainer(smoke(2), run, resume=True, quiet=True).run()
    shutil.copytree(run, tmp_path / "run-copy")
    killed_between_renames(run, tmp_path / "iteration-1")
    assert not (run / "checkpoint").exists()
    info = cfohlr("info", str(run), "--json")
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["meta"]["iteration"] == 2  # the newer copy, put in place
    assert not (run / ".checkpoint.tmp").exists() and not (run / ".checkpoint.old").exists()

    again = tmp_path / "run-copy"
    killed_between_renames(again, tmp_path / "iteration-1")
    resumed = cfohlr("train", "--out", str(again), "--resume", "--quiet",
                     "--train.total-env-steps", str(smoke(3).train.total_env_steps))
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert ckpt_io.read_meta(again)["iteration"] == 3
    # Resumed from iteration 2, bit-identical to the uninterrupted run.
    assert untimed(again / "progress.csv") == untimed(full / "progress.csv")
    a = load_file(full / "checkpoint" / "model.safetensors")
    b = load_file(again / "checkpoint" / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_recover_takes_the_previous_copy_when_the_new_one_is_incomplete(tmp_path):
    path = saved_checkpoint(tmp_path / "ck", iteration=1)
    shutil.copytree(path, tmp_path / "prev")
    saved_checkpoint(tmp_path / "ck", iteration=2)
    os.rename(path, tmp_path / ".ck.tmp")
    os.rename(tmp_path / "prev", tmp_path / ".ck.old")
    data = (tmp_path / ".ck.tmp" / "model.safetensors").read_bytes()
    (tmp_path / ".ck.tmp" / "model.safetensors").write_bytes(data[:-100])  # cut short
    assert ckpt_io.load(path).meta["iteration"] == 1


# ---------------------------------------------------------------- checksums
def test_flipped_bytes_in_a_tensor_file_are_caught_and_old_checkpoints_still_load(tmp_path):
    ck = saved_checkpoint(tmp_path / "ck")
    meta = ckpt_io.read_meta(ck)
    assert set(meta["checksums"]) == {"model.safetensors"}
    data = bytearray((ck / "model.safetensors").read_bytes())
    for i in range(len(data) - 200, len(data)):  # tensor data, past the header
        data[i] ^= 0xFF
    (ck / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(ckpt_io.CheckpointError, match="sha256") as info:
        ckpt_io.load(ck)
    assert "\n" not in str(info.value)
    fresh = saved_checkpoint(tmp_path / "old")
    edit_json(fresh / "meta.json", lambda m: m.pop("checksums"))  # written before checksums
    assert ckpt_io.load(fresh).meta["iteration"] == 1


def test_resume_state_files_are_checksummed_too(tmp_path):
    Trainer(smoke(1), tmp_path / "run", quiet=True).run()
    meta = ckpt_io.read_meta(tmp_path / "run")
    assert set(meta["checksums"]) == {"model.safetensors", "optim.pt", "vae_buffer.safetensors"}
    file = tmp_path / "run" / "checkpoint" / "vae_buffer.safetensors"
    data = bytearray(file.read_bytes())
    data[-1] ^= 0xFF
    file.write_bytes(bytes(data))
    ckpt_io.load(tmp_path / "run")  # the weights alone are fine
    with pytest.raises(ckpt_io.CheckpointError, match="vae_buffer.safetensors"):
        ckpt_io.load(tmp_path / "run", with_optim=True)


# ---------------------------------------------------------------- bad values
BAD_VALUES = [
    (["--launch.checkpoint-every", "0"], "launch.checkpoint_every"),
    (["--env.n-envs", "0"], "env.n_envs"),
    (["--env.horizon", "0"], "env.horizon"),
    (["--env.horizon", "501"], "env.horizon"),
    (["--seed", "-1"], "seed"),
    (["--launch.device", "nonsense"], "launch.device"),
    (["--device", "nonsense"], "launch.device"),  # the old flag, an alias
    (["--ppo.lr", "nan"], "ppo.lr"),
    (["--vae.lr", "inf"], "vae.lr"),
    (["--ppo.lr", "0"], "ppo.lr"),
    (["--train.total-env-steps", "0"], "train.total_env_steps"),
    (["--train.total-env-steps", "-5"], "train.total_env_steps"),
    (["--env.ml1-class", "nope-v3"], "env.ml1_class"),
    (["--ppo.gamma", "1.5"], "ppo.gamma"),
    (["--vae.updates-per-iter", "0"], "vae.updates_per_iter"),
]


@pytest.mark.parametrize("args, key", BAD_VALUES, ids=[" ".join(a) for a, _ in BAD_VALUES])
def test_each_bad_value_is_one_line_exit_2_and_nothing_written(tmp_path, capsys, args, key):
    out = tmp_path / "run"
    status = cli_main(["train", "--preset", "smoke", "--out", str(out), "--quiet", *args])
    err = capsys.readouterr().err
    assert status == 2
    assert one_line(err).startswith(f"cfohlr train: {key} = "), err
    assert not out.exists()


def test_a_bad_value_through_the_real_entry_point(tmp_path):
    proc = cfohlr("train", "--preset", "smoke", "--out", str(tmp_path / "run"), "--env.n-envs", "0")
    assert proc.returncode == 2 and "env.n_envs = 0: must be >= 1" in one_line(proc.stderr)
    assert not (tmp_path / "run").exists()


def test_config_problems_name_every_bad_field():
    for name in ("smoke", "ml1", "ml10", "ml45"):
        assert config_problems(preset(name), ALL_CLASSES) == []
    cfg = preset("smoke")
    bad = dataclasses.replace(cfg, seed=-1, env=dataclasses.replace(cfg.env, n_envs=0),
                              model=dataclasses.replace(cfg.model, gru_hidden="abc",
                                                        expert_hidden=(32, 0)))
    problems = config_problems(bad)
    assert [p.split(" = ")[0] for p in problems] == ["seed", "env.n_envs", "model.gru_hidden",
                                                     "model.expert_hidden"]
    with pytest.raises(ConfigError, match=r"seed = -1: must be >= 0 .*\(and 3 more\)"):
        validate(bad)
    for lo, hi in ((0.5, 0.0), (1.5, 0.5), (0.0, 1.5)):  # a std range needs 0 < min < max
        wrong = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, action_std_min=lo,
                                                                   action_std_max=hi))
        assert [p.split(" = ")[0] for p in config_problems(wrong)] == ["model.action_std_min"]


def test_out_naming_a_file_or_a_foreign_folder_is_refused(tmp_path, capsys):
    file = tmp_path / "notes.txt"
    file.write_text("mine")
    assert cli_main(["train", "--preset", "smoke", "--out", str(file), "--quiet"]) == 2
    assert "is a file" in one_line(capsys.readouterr().err)
    assert file.read_text() == "mine"
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "progress.csv").write_text("precious\n")
    (foreign / "README.md").write_text("mine\n")
    assert cli_main(["train", "--preset", "smoke", "--out", str(foreign), "--quiet"]) == 2
    assert "not a cfohlr run folder" in one_line(capsys.readouterr().err)
    assert cli_main(["train", "--out", str(foreign), "--quiet", "--resume"]) == 2
    assert "nothing to resume" in one_line(capsys.readouterr().err)
    assert (foreign / "progress.csv").read_text() == "precious\n"
    assert sorted(p.name for p in foreign.iterdir()) == ["README.md", "progress.csv"]
    check_run_folder(tmp_path / "new", resume=False)  # a new folder, or an empty one, is fine
    with pytest.raises(RunFolderError, match="nothing to resume"):
        check_run_folder(tmp_path / "new", resume=True)


@pytest.mark.parametrize("case", ["no_env_steps", "gru_hidden_abc", "unknown_class"])
def test_broken_checkpoints_give_one_line_and_a_failure_status(tmp_path, case):
    ck = saved_checkpoint(tmp_path / "ck")
    if case == "no_env_steps":
        edit_json(ck / "meta.json", lambda m: m.pop("env_steps"))
        expected = "lacks env_steps"
    elif case == "gru_hidden_abc":
        edit_json(ck / "config.json", lambda c: c["model"].update(gru_hidden="abc"))
        expected = "model.gru_hidden = 'abc'"
    else:
        edit_json(ck / "config.json", lambda c: c["env"].update(ml1_class="nope-v3"))
        expected = "env.ml1_class = 'nope-v3'"
    with pytest.raises(ckpt_io.CheckpointError, match=expected):
        ckpt_io.load(ck)
    proc = cfohlr("info", str(ck))
    assert proc.returncode == 1 and expected in one_line(proc.stderr), proc.stderr


def test_info_into_a_closed_pipe_is_quiet(tmp_path):
    """`cfohlr info X | head`: the reader is gone before info writes (its end closed at once)."""
    ck = saved_checkpoint(tmp_path / "ck")
    proc = subprocess.Popen(CLI + ["info", str(ck)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    proc.stdout.close()
    err = proc.stderr.read()
    proc.wait(timeout=120)
    assert err == "" and proc.returncode == 128 + signal.SIGPIPE, err


def _vae_update_once(deterministic: bool) -> dict[str, torch.Tensor]:
    """The weights after one ml1-sized VAE update on fixed random meta-episodes, on 2 threads."""
    from cfohlr.algo.vae_update import VAEBuffer, vae_update
    from cfohlr.train_loop import deterministic_algorithms

    cfg = preset("ml1")
    cfg = dataclasses.replace(cfg, vae=dataclasses.replace(cfg.vae, updates_per_iter=1,
                                                           batch_meta_episodes=5))
    torch.manual_seed(0)
    agent, _, _ = build_modules(cfg, 39, 4, 8, 1)
    opt = torch.optim.Adam(agent.vae_parameters(), lr=cfg.vae.lr)
    T, B = 100, 5
    buffer = VAEBuffer(B)
    buffer.add(torch.randn(T, B, 39), torch.rand(T, B, 4) * 2 - 1, torch.rand(T, B),
               torch.randn(T, B, 39), torch.zeros(T, B), torch.zeros(B, dtype=torch.long),
               torch.arange(B))
    with deterministic_algorithms(torch.device("cpu")) if deterministic else contextlib.nullcontext():
        vae_update(agent, opt, buffer, cfg, generator=torch.Generator().manual_seed(1))
    return {k: v.clone() for k, v in agent.state_dict().items()}


def test_the_vae_update_on_several_threads_is_bit_identical():
    """The cause, at unit size: the decoder's gather backward (u[idx] in decode_pairs) is
    index_put_ with accumulate, whose parallel CPU kernel adds atomically in thread order."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # even on a one-core machine, so the parallel kernel runs
    try:
        runs = [_vae_update_once(deterministic=True) for _ in range(3)]
    finally:
        torch.set_num_threads(threads)
    for other in runs[1:]:
        assert all(torch.equal(runs[0][k], other[k]) for k in runs[0])
