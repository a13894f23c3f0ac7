"""tests/needs.py: a missing dependency skips with its install step, and fails the run under CI."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

MODULE = '''
from needs import missing
missing("frobnicator", "apt-get install frobnicator")
def test_never_runs():
    pass
'''


@pytest.mark.parametrize("ci", ["true", ""])
def test_missing_dependency_skips_outside_ci_and_fails_under_ci(tmp_path: Path, ci: str) -> None:
    (tmp_path / "test_mod.py").write_text(MODULE)
    env = {**os.environ, "CI": ci,
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])}
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                          str(tmp_path / "test_mod.py")], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120)
    out = run.stdout + run.stderr
    assert "frobnicator is missing; install it with: apt-get install frobnicator" in out, out
    if ci:
        assert run.returncode != 0 and "CI=true" in out, out
    else:
        assert run.returncode in (0, 5) and "1 skipped" in out, out  # 5: nothing left to run
