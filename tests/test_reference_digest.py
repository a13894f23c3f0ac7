"""Refactoring changes no number: the default config's smoke run and three ml1 iterations give the
progress.csv (timing columns aside) and weights recorded in tests/data/reference_digests.json.

Regenerate the file only when the method changes on purpose, and say so in the commit:
    .venv/bin/python tests/test_reference_digest.py --write
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parent.parent
DIGESTS = Path(__file__).with_name("data") / "reference_digests.json"
TIMING = {"wall_time_s", "steps_per_s", "collect_steps_per_s"}


def _progress_digest(file: Path) -> str:
    with open(file, newline="") as fh:
        rows = list(csv.DictReader(fh))
    text = json.dumps([{k: v for k, v in r.items() if k not in TIMING} for r in rows], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _weights_digest(file: Path) -> str:
    h = hashlib.sha256()
    for name, tensor in sorted(load_file(file).items()):
        h.update(name.encode())
        h.update(tensor.contiguous().numpy().tobytes())
    return h.hexdigest()


def run_digest(case: str, out: Path) -> dict[str, str]:
    """Train the reference case into `out`; digests of its progress.csv and model.safetensors."""
    from cfohlr.config import preset
    from cfohlr.train import Trainer

    if case == "smoke":
        cfg = preset("smoke")
    elif case == "ml1-3it":
        cfg = preset("ml1")
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(
            cfg.train, total_env_steps=3 * cfg.steps_per_iter))
    else:
        raise ValueError(case)
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, update_threads=1))
    Trainer(cfg, out, quiet=True).run()
    return {"progress": _progress_digest(out / "progress.csv"),
            "weights": _weights_digest(out / "checkpoint" / "model.safetensors")}


@pytest.mark.parametrize("case", ["smoke", "ml1-3it"])
def test_default_config_reproduces_the_reference_digest(case, tmp_path):
    expected = json.loads(DIGESTS.read_text())[case]
    assert run_digest(case, tmp_path / case) == expected, (
        f"{case}: progress.csv or weights differ from tests/data/reference_digests.json; "
        "if the method changed on purpose, regenerate it (see this file's docstring)")


if __name__ == "__main__":
    import tempfile

    if sys.argv[1:] != ["--write"]:
        raise SystemExit("usage: tests/test_reference_digest.py --write")
    with tempfile.TemporaryDirectory() as tmp:
        digests = {case: run_digest(case, Path(tmp) / case) for case in ("smoke", "ml1-3it")}
    DIGESTS.write_text(json.dumps(digests, indent=2) + "\n")
    print(json.dumps(digests, indent=2))
