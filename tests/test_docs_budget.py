"""The docs a new user reads first stay short and name all of the code (issue 31).

- Length budgets: README.md at most 200 lines, docs/benchmarks.md at most 400.
- README's "Map of the code" names every top-level module (`cfohlr/X.py`) and package
  (`cfohlr/P/`) of cfohlr, and every module file of each package, of workbench/ and of pages/,
  inside that package's entry (a nested bullet `name.py`, or `name` in the entry's own list);
  and nothing it names is gone.
- docs/architecture.md's layers name every top-level module and package of cfohlr, in the
  order of the import-linter contract that `make test` checks (pyproject.toml).
- The README's lever table lists exactly the levers of cfohlr/experimental/, and a sentence
  that counts them counts right.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
ARCHITECTURE = ROOT / "docs" / "architecture.md"
BUDGETS = {"README.md": 200, "docs/benchmarks.md": 400}
NUMBER_WORDS = ("zero one two three four five six seven eight nine ten eleven twelve").split()


def _section(text: str, heading: str) -> str:
    """The body of the markdown section `heading` (up to the next heading of its level or above)."""
    level = heading.split(" ", 1)[0]
    start = text.index(heading + "\n") + len(heading) + 1
    stops = [m.start() for m in re.finditer(rf"^#{{1,{len(level)}}} ", text[start:], re.M)]
    return text[start:start + stops[0]] if stops else text[start:]


def _map_entries() -> dict[str, str]:
    """README map: each top-level bullet's first name (`cfohlr/report/`) -> its text, nested
    bullets included."""
    entries: dict[str, str] = {}
    current = None
    for line in _section(README.read_text(), "## Map of the code").splitlines():
        top = re.match(r"- `([^`]+)`", line)
        if top:
            current = top.group(1)
            entries[current] = line
        elif current is not None and line.startswith("  "):
            entries[current] += "\n" + line
        else:
            current = None
    return entries


def _package_folders() -> list[str]:
    """Folders the map describes module by module: cfohlr's packages, workbench/, pages/."""
    packages = sorted(f"cfohlr/{p.name}/" for p in (ROOT / "cfohlr").iterdir()
                      if (p / "__init__.py").is_file())
    return [*packages, "workbench/", "pages/"]


def _top_level_modules() -> list[str]:
    # __init__ holds the version only; __main__ is `python -m cfohlr`, the CLI's entry point.
    return sorted(f"cfohlr/{p.name}" for p in (ROOT / "cfohlr").glob("*.py")
                  if p.name not in ("__init__.py", "__main__.py"))


def _named(entry: str, module: str) -> bool:
    return f"`{module}.py`" in entry or f"`{module}`" in entry


def _layer_lines() -> list[list[str]]:
    """docs/architecture.md's layer diagram, top to bottom: the names on each layer's line."""
    block = _section(ARCHITECTURE.read_text(), "## Layers").split("```")[1]
    layers = []
    for line in block.splitlines():
        if not line or line[0].isspace():  # a description continued on its own line
            continue
        names = re.split(r"\s{2,}", line.strip())[0]
        layers.append([n.strip().rstrip("/") for n in names.split("|")])
    return layers


@pytest.mark.parametrize("doc", sorted(BUDGETS))
def test_doc_fits_its_line_budget(doc):
    lines = len((ROOT / doc).read_text().splitlines())
    assert lines <= BUDGETS[doc], (f"{doc} has {lines} lines, over its budget of {BUDGETS[doc]}: "
                                   "move detail into docs/ rather than raising the budget")


def test_readme_keeps_its_two_commands_at_the_top():
    head = "\n".join(README.read_text().splitlines()[:40])
    assert "make workbench" in head and "make test" in head


def test_readme_map_names_every_top_level_module_and_package():
    entries = _map_entries()
    missing = [m for m in [*_top_level_modules(), *_package_folders()] if m not in entries]
    assert not missing, f"README's map has no entry for {missing}"


@pytest.mark.parametrize("folder", _package_folders())
def test_readme_map_names_every_module_of_a_package(folder):
    entry = _map_entries().get(folder, "")
    modules = sorted(p.stem for p in (ROOT / folder).glob("*.py") if p.name != "__init__.py")
    missing = [m for m in modules if not _named(entry, m)]
    assert not missing, f"README's map entry for {folder} does not name {missing}"


def test_readme_map_names_nothing_that_is_gone():
    gone = []
    for name, entry in _map_entries().items():
        if not (ROOT / name).exists():
            gone.append(name)
        elif name.endswith("/"):
            gone += [f"{name}{m}" for m in re.findall(r"^  +- `([\w]+\.py)`", entry, re.M)
                     if not (ROOT / name / m).is_file()]
    assert not gone, f"README's map names files that do not exist: {gone}"


def test_architecture_layers_name_every_module_in_the_import_linter_order():
    layers = _layer_lines()
    named = {n for layer in layers for n in layer}
    code = {m.removesuffix(".py").replace("/", ".") for m in _top_level_modules()}
    code |= {p.rstrip("/").replace("/", ".") for p in _package_folders()}
    assert not code - named, f"docs/architecture.md's layers do not name {sorted(code - named)}"
    assert not named - code, f"docs/architecture.md's layers name what is gone: {sorted(named - code)}"
    contract = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    linted = next(c["layers"] for c in contract["contracts"] if c["type"] == "layers")
    linted = [sorted(n.strip() for n in layer.split("|")) for layer in linted]
    drawn = [sorted(layer) for layer in layers if layer != ["pages"]]  # pages are scripts, not linted
    assert drawn == linted, "docs/architecture.md's layers differ from pyproject.toml's contract"


def test_readme_lever_table_lists_the_levers_of_cfohlr_experimental():
    from cfohlr.experimental import LEVERS

    section = _section(README.read_text(), "### Experiments")
    rows = re.findall(r"^\| `(\w+)` \|", section, re.M)
    assert sorted(rows) == sorted(m.NAME for m in LEVERS), rows
    counted = re.search(r"\b(\w+) research levers\b", section, re.I)
    if counted and counted.group(1).lower() in NUMBER_WORDS:
        assert NUMBER_WORDS.index(counted.group(1).lower()) == len(LEVERS), counted.group(0)
