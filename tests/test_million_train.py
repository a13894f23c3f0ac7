"""The million variant end to end on the smoke preset (issue 35): the CLI in both instruction
settings, the checkpoint as evaluation and the card read it, resume equal to an uninterrupted
run, and the config refusing what million cannot run."""

import csv
import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from cfohlr import checkpoint as ckpt_io
from cfohlr.config import ConfigError, MillionConfig, TrainConfig, preset, validate
from cfohlr.million_train import MillionTrainer
from cfohlr.models.million_policy import MillionPolicy

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "cfohlr"]
TIMING = {"wall_time_s", "steps_per_s", "collect_steps_per_s"}


def rows(path: Path) -> list[dict[str, str]]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def smoke(iterations: int, goal: bool = False, **launch) -> object:
    cfg = preset("smoke")
    return dataclasses.replace(
        cfg, variant="million", million=MillionConfig(goal_in_instruction=goal),
        train=TrainConfig(total_env_steps=iterations * cfg.steps_per_iter),
        launch=dataclasses.replace(cfg.launch, **launch))


# goal-given is slow-marked: the same CLI path as goal-hidden with one config field changed.
@pytest.mark.parametrize("goal", [pytest.param(True, marks=pytest.mark.slow), False],
                         ids=["goal-given", "goal-hidden"])
def test_cli_trains_million_in_both_settings_and_the_checkpoint_loads(tmp_path, goal) -> None:
    out = tmp_path / "run"
    flag = "--million.goal-in-instruction" if goal else "--million.no-goal-in-instruction"
    proc = subprocess.run(CLI + ["train", "--preset", "smoke", "--variant", "million", flag,
                                 "--out", str(out), "--quiet"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    ck = ckpt_io.load(out)
    assert isinstance(ck.agent, MillionPolicy) and ck.cfg.goal_given is goal
    assert ck.agent.goal_in_instruction is goal
    progress = rows(ck.path / "progress.csv")
    assert len(progress) == ck.meta["iteration"] >= 1
    for row in progress:
        for key in ("success_r1", "success_r2", "vmpo/policy", "vmpo/temperature", "vmpo/value",
                    "vmpo/eta", "action_std"):
            assert math.isfinite(float(row[key])), key
    # The learner moved the weights (V-MPO took gradient steps).
    fresh = MillionTrainer(smoke(1, goal), tmp_path / "fresh", quiet=True).agent.state_dict()
    trained = ck.agent.state_dict()
    assert any(not torch.equal(fresh[k], trained[k]) for k in fresh if "transformer" in k)
    info = subprocess.run(CLI + ["info", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert info.returncode == 0 and "million" in info.stdout


def test_resume_goes_on_as_an_uninterrupted_run(tmp_path) -> None:
    """Weights, Adam, the multipliers, the RNGs and the instruction draws are restored."""
    MillionTrainer(smoke(3, checkpoint_every=1), tmp_path / "full", quiet=True).run()
    MillionTrainer(smoke(2, checkpoint_every=1), tmp_path / "cut", quiet=True).run()
    MillionTrainer(smoke(3, checkpoint_every=1), tmp_path / "cut", resume=True, quiet=True).run()
    a, b = rows(tmp_path / "full" / "progress.csv"), rows(tmp_path / "cut" / "progress.csv")
    assert len(a) == len(b) == 3
    for x, y in zip(a, b, strict=True):
        assert {k: v for k, v in x.items() if k not in TIMING} == \
            {k: v for k, v in y.items() if k not in TIMING}
    wa = load_file(tmp_path / "full" / "checkpoint" / "model.safetensors")
    wb = load_file(tmp_path / "cut" / "checkpoint" / "model.safetensors")
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def test_a_million_checkpoint_is_evaluated_labelled_and_has_no_gate(tmp_path) -> None:
    from cfohlr.evaluate import evaluate_checkpoint
    from cfohlr.ship import benchmark_label, objective_text

    MillionTrainer(smoke(1, goal=True), tmp_path / "run", quiet=True).run()
    ck = ckpt_io.load(tmp_path / "run")
    report = evaluate_checkpoint(ck, split="test", goals=2)
    success = report["splits"]["test"]["mean"]["success"]
    assert len(success) == 2 and all(0.0 <= s <= 1.0 for s in success)
    config, meta = json.loads((ck.path / "config.json").read_text()), ck.meta
    assert "goal given" in benchmark_label(config, meta)
    assert "goal given" not in benchmark_label(config | {"million": {"goal_in_instruction": False}},
                                               meta)
    assert "V-MPO" in objective_text(ck.cfg) and ck.agent.gate_weights(torch.zeros(1, 0)) is None


def test_the_config_refuses_what_million_cannot_run() -> None:
    base = smoke(1)
    with pytest.raises(ConfigError, match="million.goal_in_instruction is set for variant cfohlr"):
        validate(dataclasses.replace(base, variant="cfohlr"))
    with pytest.raises(ConfigError, match="multiple of million.action_repeat"):
        validate(dataclasses.replace(base, env=dataclasses.replace(base.env, horizon=41)))
    with pytest.raises(ConfigError, match="ray"):
        validate(dataclasses.replace(base, launch=dataclasses.replace(base.launch, backend="ray")))
    assert validate(base).goal_given is False
