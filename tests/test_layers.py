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


def lever_mentions(source: str, names: set[str]) -> list[str]:
    """Where code names a lever module: `from cfohlr.experimental import NAME`,
    `import cfohlr.experimental.NAME`, or an attribute `.NAME` (cfg.experimental.NAME,
    agent.NAME, experimental.NAME); docstrings and comments do not count."""
    import ast

    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("cfohlr.experimental"):
            found += [f"line {node.lineno}: import {a.name}" for a in node.names if a.name in names]
            if node.module.split(".")[-1] in names:
                found.append(f"line {node.lineno}: from {node.module}")
        elif isinstance(node, ast.Import):
            found += [f"line {node.lineno}: import {a.name}" for a in node.names
                      if a.name.startswith("cfohlr.experimental.")]
        elif isinstance(node, ast.Attribute) and node.attr in names:
            found.append(f"line {node.lineno}: .{node.attr}")
    return found


def test_levers_are_reached_through_the_registry_only():
    """Issue 33: adding or graduating a lever touches its own module and the registry line
    (cfohlr.experimental.LEVERS), so no code of cfohlr, workbench or pages outside
    cfohlr/experimental/ names a lever module."""
    from cfohlr.experimental import LEVERS

    names = {m.NAME for m in LEVERS}
    offenders = {}
    for path in sorted([*(ROOT / "cfohlr").rglob("*.py"), *(ROOT / "workbench").rglob("*.py"),
                        *(ROOT / "pages").rglob("*.py")]):
        if (ROOT / "cfohlr" / "experimental") in path.parents:
            continue
        if found := lever_mentions(path.read_text(), names):
            offenders[str(path.relative_to(ROOT))] = found
    assert not offenders, offenders


def test_the_lever_check_sees_a_lever_named():
    names = {"task_decoder", "oracle"}
    assert lever_mentions("from cfohlr.experimental import task_decoder\n", names)
    assert lever_mentions("x = cfg.experimental.oracle.goal_observable\n", names)
    assert lever_mentions("agent.task_decoder.loss(z)\n", names)
    assert not lever_mentions('"""the task_decoder lever"""\nfrom cfohlr import experimental\n'
                              "experimental.vae_loss(a, b, c, d)\n", names)


PAGE_CFOHLR_API = ("cfohlr.analysis", "cfohlr.config", "cfohlr.evaluate", "cfohlr.tasks")
"""What a page may import of cfohlr: the data and figures it shows (analysis, evaluate), the
task names and their errors (tasks), the presets and variants (config). Everything else of
cfohlr reaches a page through workbench/."""


def page_imports_beyond_the_api(source: str) -> list[str]:
    """The cfohlr modules a page script imports outside PAGE_CFOHLR_API (function-level
    imports included)."""
    import ast

    found = []
    for node in ast.walk(ast.parse(source)):
        names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                 else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level
                 else [])
        for name in names:
            if name.split(".")[0] == "cfohlr" and not any(
                    name == api or name.startswith(api + ".") for api in PAGE_CFOHLR_API):
                found.append(f"line {node.lineno}: {name}")
    return found


def test_pages_import_only_workbench_and_the_public_cfohlr_api():
    """Issue 33: pages/ (not a package, so import-linter does not see it) imports cfohlr's
    analysis, evaluate, tasks and config only; models, the trainer, checkpoints and the acting
    loop reach a page through workbench/ (session, cached, recordings)."""
    offenders = {p.name: found for p in sorted((ROOT / "pages").glob("*.py"))
                 if (found := page_imports_beyond_the_api(p.read_text()))}
    assert not offenders, offenders


def test_the_page_check_sees_an_internal_import():
    assert page_imports_beyond_the_api("from cfohlr.models.agent import Agent\n")
    assert page_imports_beyond_the_api("def f():\n    import cfohlr.checkpoint\n")
    assert not page_imports_beyond_the_api("from cfohlr.analysis import figures\n"
                                           "from cfohlr.tasks import TaskSelectionError\n"
                                           "from workbench import session\nimport streamlit\n")
