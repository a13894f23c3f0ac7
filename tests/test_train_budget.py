"""scripts/train_budget.sh: every run of the set reaches the budget, and a rerun resumes them."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "train_budget.sh"


def _run(tmp_path: Path, budget: int, **extra: str) -> str:
    env = os.environ | {"PRESET": "smoke", "BUDGET": str(budget), "RUNS": "varibad:0 cfohlr:1",
                        "LANES": "2", "RUNS_DIR": str(tmp_path)} | extra
    out = subprocess.run(["bash", str(SCRIPT)], env=env, cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def _steps(run: Path) -> int:
    return json.loads((run / "checkpoint" / "meta.json").read_text())["env_steps"]


@pytest.mark.slow  # ~30 s: two smoke runs twice through the script (make test-all runs it)
def test_budget_script_trains_and_resumes(tmp_path):
    first = _run(tmp_path, 320)  # smoke: 320 env steps per iteration, so one iteration each
    assert first.count(" start ") == 2 and first.count("exited with 0") == 2, first
    runs = [tmp_path / "smoke-varibad-s0", tmp_path / "smoke-cfohlr-s1"]
    assert [_steps(r) for r in runs] == [320, 320]
    again = _run(tmp_path, 640, SHIP_TO=str(tmp_path / "shipped"))
    assert again.count(" resume ") == 2 and " start " not in again, again
    # SHIP_TO: each run that reached the budget is shipped, evaluated on both splits
    assert again.count("shipped to") == 2, again
    report = json.loads((tmp_path / "shipped" / "smoke-cfohlr-s1" / "eval.json").read_text())
    assert set(report["splits"]) == {"train", "test"}
    assert [_steps(r) for r in runs] == [640, 640]
    # each run's own config (variant, seed) is kept
    cfg = json.loads((runs[1] / "checkpoint" / "config.json").read_text())
    assert (cfg["variant"], cfg["seed"]) == ("cfohlr", 1)
