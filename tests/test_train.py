"""The trainer end to end on the smoke preset: CLI run, determinism, SIGTERM, kill -9 + resume."""

import csv
import dataclasses
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from cfohlr import checkpoint as ckpt_io
from cfohlr.config import TrainConfig, preset
from cfohlr.run_folder import RunFolderError
from cfohlr.train import Trainer

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "cfohlr"]


def rows(path: Path) -> list[dict[str, str]]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def smoke(iterations: int, **launch):
    cfg = preset("smoke")
    steps = iterations * cfg.steps_per_iter
    return dataclasses.replace(cfg, train=TrainConfig(total_env_steps=steps),
                               launch=dataclasses.replace(cfg.launch, **launch))


def test_cli_smoke_run_writes_a_loadable_checkpoint(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(CLI + ["train", "--preset", "smoke", "--out", str(out), "--quiet"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    ck = ckpt_io.load(out)
    assert ck.meta["env_steps"] == preset("smoke").train.total_env_steps
    progress = rows(ck.path / "progress.csv")
    assert len(progress) == ck.meta["iteration"]
    for key in ("success_r1", "success_r2", "ppo/policy_loss", "vae/total", "gate_entropy", "steps_per_s"):
        assert key in progress[0]
    info = subprocess.run(CLI + ["info", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert info.returncode == 0 and "cfohlr" in info.stdout


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("variant", ["cfohlr", "varibad"])
def test_smoke_trains_on_cuda_with_the_envs_on_cpu(tmp_path, variant):
    """--launch.device cuda: acting and both updates on the GPU, the sampler's envs on CPU workers,
    storage on the CPU; the checkpoint loads on the CPU and acts there."""
    cfg = dataclasses.replace(smoke(2, device="cuda"), variant=variant)
    Trainer(cfg, tmp_path / "run", quiet=True).run()
    for row in rows(tmp_path / "run" / "progress.csv"):
        assert all(math.isfinite(float(v)) for k, v in row.items() if k.startswith(("vae/", "ppo/")))
    ck = ckpt_io.load(tmp_path / "run", device="cpu")
    assert ck.meta["device"] == "cuda" and ck.meta["env_steps"] == cfg.train.total_env_steps
    assert all(p.device.type == "cpu" for p in ck.agent.parameters())


def test_the_checkpoint_names_the_commit_the_run_started_from(tmp_path, monkeypatch):
    """HEAD may move while a run goes on; the modules running are those of the start."""
    monkeypatch.setattr(ckpt_io, "git_commit", lambda: "start")
    trainer = Trainer(smoke(1), tmp_path / "run", quiet=True)
    monkeypatch.setattr(ckpt_io, "git_commit", lambda: "later")
    trainer.run()
    assert ckpt_io.read_meta(tmp_path / "run" / "checkpoint")["git_commit"] == "start"


def test_refuses_to_overwrite_a_run_without_resume(tmp_path):
    Trainer(smoke(1), tmp_path / "r", quiet=True).run()
    with pytest.raises(RunFolderError, match="--resume"):
        Trainer(smoke(1), tmp_path / "r", quiet=True)


def test_same_seed_gives_same_first_iterations(tmp_path):
    a = Trainer(smoke(2), tmp_path / "a", quiet=True)
    a.run()
    b = Trainer(smoke(2), tmp_path / "b", quiet=True)
    b.run()
    ra, rb = rows(tmp_path / "a" / "progress.csv"), rows(tmp_path / "b" / "progress.csv")
    skip = {"wall_time_s", "steps_per_s", "collect_steps_per_s"}
    for x, y in zip(ra, rb):
        assert {k: v for k, v in x.items() if k not in skip} == {k: v for k, v in y.items() if k not in skip}


def wait_for(path: Path, timeout: float = 120) -> None:
    end = time.time() + timeout
    while not path.exists():
        assert time.time() < end, f"{path} did not appear"
        time.sleep(0.1)


def test_sigterm_saves_and_exits_with_143(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen(CLI + ["train", "--preset", "smoke", "--out", str(out), "--quiet",
                                   "--train.total-env-steps", "1000000"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(out / "progress.csv")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]  # stopped (saved), not finished
    ck = ckpt_io.load(out)
    assert ck.meta["env_steps"] == ck.meta["iteration"] * preset("smoke").steps_per_iter
    assert len(rows(out / "progress.csv")) == ck.meta["iteration"]


def test_resume_after_kill_matches_an_uninterrupted_run(tmp_path):
    n_iter = 6
    full = tmp_path / "full"
    Trainer(smoke(n_iter, checkpoint_every=2), full, quiet=True).run()

    out = tmp_path / "killed"
    steps = str(n_iter * preset("smoke").steps_per_iter)
    proc = subprocess.Popen(CLI + ["train", "--preset", "smoke", "--out", str(out), "--quiet",
                                   "--train.total-env-steps", steps, "--launch.checkpoint-every", "2"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_for(out / "checkpoint" / "meta.json")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    saved = ckpt_io.read_meta(out)
    assert saved["iteration"] >= 2
    resumed = subprocess.run(CLI + ["train", "--out", str(out), "--resume", "--quiet"], cwd=ROOT,
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    ck = ckpt_io.load(out)
    assert ck.meta["env_steps"] == int(steps)
    a, b = rows(full / "progress.csv"), rows(out / "progress.csv")
    assert [r["iteration"] for r in b] == [str(i) for i in range(1, n_iter + 1)]
    # Weights, optimisers, RNGs and the VAE buffer are restored: the resumed run is bit-identical.
    skip = {"wall_time_s", "steps_per_s", "collect_steps_per_s"}
    for x, y in zip(a, b, strict=True):
        assert {k: v for k, v in x.items() if k not in skip} == {k: v for k, v in y.items() if k not in skip}
    wa = load_file(full / "checkpoint" / "model.safetensors")
    wb = load_file(out / "checkpoint" / "model.safetensors")
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def test_frozen_encoder_stops_training_but_the_policy_goes_on(tmp_path):
    """experimental.encoder_freeze: after it, encoder and decoders keep their values while the
    policy still changes; the VAE losses are still logged (measured on a batch, no step). On
    --resume the schedule may be set, like every train.* field."""
    import torch

    from cfohlr.experimental import encoder_freeze

    base = preset("smoke")
    cfg = dataclasses.replace(base, train=TrainConfig(total_env_steps=base.steps_per_iter))
    Trainer(cfg, tmp_path / "run", quiet=True).run()
    before = ckpt_io.load(tmp_path / "run")
    resumed = dataclasses.replace(
        cfg, train=TrainConfig(total_env_steps=3 * base.steps_per_iter),
        experimental=dataclasses.replace(
            cfg.experimental, encoder_freeze=encoder_freeze.Settings(base.steps_per_iter)))
    Trainer(resumed, tmp_path / "run", resume=True, quiet=True).run()
    after = ckpt_io.load(tmp_path / "run")
    assert after.meta["env_steps"] == 3 * base.steps_per_iter
    sa, sb = before.agent.state_dict(), after.agent.state_dict()
    vae_names = {n for n, p in before.agent.named_parameters()
                 if any(p is q for q in before.agent.vae_parameters())}
    assert vae_names
    for name in vae_names:
        assert torch.equal(sa[name], sb[name]), name
    policy_names = {n for n, p in before.agent.named_parameters()
                    if any(p is q for q in before.agent.policy_parameters())}
    assert any(not torch.equal(sa[n], sb[n]) for n in policy_names)
    progress = rows(tmp_path / "run" / "progress.csv")
    assert len(progress) == 3 and all(float(r["vae/total"]) > 0 for r in progress)


def test_annealed_learning_rate_falls_linearly_with_env_steps(tmp_path):
    """ppo.anneal_lr: each iteration's rate is lr * (1 - env steps done / total), logged as
    ppo/lr, and the optimiser uses it; without the option the rate stays lr."""
    base = preset("smoke")
    n_iter = 3
    total = n_iter * base.steps_per_iter
    cfg = dataclasses.replace(base, ppo=dataclasses.replace(base.ppo, anneal_lr=True),
                              train=TrainConfig(total_env_steps=total),
                              launch=dataclasses.replace(base.launch, checkpoint_every=1))
    trainer = Trainer(cfg, tmp_path / "run", quiet=True)
    trainer.run()
    progress = rows(tmp_path / "run" / "progress.csv")
    expected = [base.ppo.lr * (1 - i * base.steps_per_iter / total) for i in range(n_iter)]
    assert [float(r["ppo/lr"]) for r in progress] == pytest.approx(expected)
    assert trainer.ppo_opt.param_groups[0]["lr"] == pytest.approx(expected[-1])
    flat = Trainer(dataclasses.replace(cfg, ppo=base.ppo), tmp_path / "flat", quiet=True)
    flat.run()
    assert {float(r["ppo/lr"]) for r in rows(tmp_path / "flat" / "progress.csv")} == {base.ppo.lr}


def test_task_decoder_trains_on_the_hidden_goals_and_round_trips(tmp_path):
    """experimental.task_decoder: the trainer standardises by the train goals, hands each
    meta-episode's goal to the VAE buffer, logs the task loss and the decoded-goal error in
    metres, and the checkpoint keeps the goal statistics; --resume goes on from them."""
    import torch

    from cfohlr.experimental import task_decoder
    from cfohlr.tasks.goals import task_goals

    base = preset("smoke")
    cfg = dataclasses.replace(base, train=TrainConfig(total_env_steps=base.steps_per_iter),
                              experimental=dataclasses.replace(
                                  base.experimental, task_decoder=task_decoder.Settings(1.0)))
    trainer = Trainer(cfg, tmp_path / "run", quiet=True)
    goals = torch.from_numpy(task_goals(trainer.benchmark.train_tasks))
    trainer.run()
    ep = trainer.vae_buffer.episodes[0]
    assert any(torch.equal(ep["task_goal"], g) for g in goals)
    ck = ckpt_io.load(tmp_path / "run")
    torch.testing.assert_close(ck.agent.task_decoder.goal_mean, goals.mean(0))
    torch.testing.assert_close(ck.agent.task_decoder.goal_std,
                               goals.std(0, correction=0).clamp_min(0.01))
    longer = dataclasses.replace(cfg, train=TrainConfig(total_env_steps=2 * base.steps_per_iter))
    Trainer(longer, tmp_path / "run", resume=True, quiet=True).run()
    progress = rows(tmp_path / "run" / "progress.csv")
    assert len(progress) == 2
    for r in progress:
        assert float(r["vae/task_loss"]) > 0 and 0 < float(r["vae/task_error_m"]) < 1.0
