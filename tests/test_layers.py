"""The import contracts of pyproject.toml ([tool.importlinter]: layers, no streamlit / viser in
cfohlr, no cycles between sibling modules), checked with import-linter's `lint-imports`."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"


def lint_imports(*args: str) -> subprocess.CompletedProcess:
    assert LINT_IMPORTS.exists(), f"no {LINT_IMPORTS}: install the dev extra (pip install -e '.[dev]')"
    return subprocess.run([str(LINT_IMPORTS), "--no-cache", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)


def test_the_import_contracts_are_kept():
    proc = lint_imports()
    assert proc.returncode == 0, proc.stdout[-6000:] + proc.stderr[-2000:]
    assert "0 broken" in proc.stdout


def test_a_broken_contract_fails(tmp_path):
    config = tmp_path / "contracts.toml"
    config.write_text('[tool.importlinter]\nroot_packages = ["cfohlr"]\n\n'
                      '[[tool.importlinter.contracts]]\nname = "upside down"\ntype = "layers"\n'
                      'layers = ["cfohlr.config", "cfohlr.cli"]\n')
    proc = lint_imports(str(config))
    assert proc.returncode != 0 and "upside down BROKEN" in proc.stdout
    assert "cfohlr.cli" in proc.stdout and "cfohlr.config" in proc.stdout
