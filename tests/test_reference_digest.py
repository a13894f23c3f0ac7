"""Refactoring changes no number: the reference cases, trained here, against what they gave before.

- Same machine: the default config's smoke run trained twice in one test gives bit-identical
  progress.csv (timing columns aside) and weights; so do three ml1 iterations (slow).
- Any x86 machine: the smoke run's progress.csv values and per-tensor weight summaries (L2 norm,
  mean |w|, four fixed entries) match tests/data/reference_summaries.json within RTOL.

Why a tolerance and not a digest: the same code gives other bits on another CPU (torch and MKL pick
their kernels per CPU, so sums are rounded in another order), and training carries the last bit
into every later sample. RTOL sits between what other kernels do and what a method change does,
both measured by benchmarks/reference_tolerance.sh (docs/benchmarks.md, "Reference tolerance").
The ml1 case has no stored reference: there other kernels move progress.csv by as much as a
method change (the same script), so only its same-machine bits are checked.

Regenerate the summaries only when the method changes on purpose, and say so in the commit:
    .venv/bin/python tests/test_reference_digest.py write
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
from pathlib import Path

import pytest
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = Path(__file__).with_name("data") / "reference_summaries.json"
TIMING = {"wall_time_s", "steps_per_s", "collect_steps_per_s"}
CASES = ("smoke", "ml1-3it")
STORED = ("smoke",)
"""The cases with a stored summary (see test_ml1_three_iterations_repeat_their_bits)."""
RTOL = 2e-3
"""Largest relative deviation allowed (see `deviation` for the scale of each value). Measured on the
smoke case against a plain run here: torch's scalar kernels (ATEN_CPU_CAPABILITY=default) or MKL
held to SSE4.2 move progress.csv by at most 9e-5, weight norms by 1.4e-6 and weight entries by
2.9e-4; ppo.value_coef 0.5 -> 0.55 moves them by 2.3e-2, 3.4e-3 and 1.0e-2."""


def train_case(case: str, out: Path, changes: tuple[str, ...] = ()) -> Path:
    """Train reference case `case` into `out` (one update thread, so bits repeat on one machine),
    with `changes` ("section.field=value") applied: how a method change is measured."""
    from cfohlr.config import preset, with_fields
    from cfohlr.train import Trainer

    if case == "smoke":
        cfg = preset("smoke")
    elif case == "ml1-3it":
        cfg = preset("ml1")
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(
            cfg.train, total_env_steps=3 * cfg.steps_per_iter))
    else:
        raise ValueError(f"unknown reference case {case!r} (one of {', '.join(CASES)})")
    cfg = dataclasses.replace(cfg, launch=dataclasses.replace(cfg.launch, update_threads=1))
    cfg = with_fields(cfg, dict(change.split("=", 1) for change in changes))
    Trainer(cfg, out, quiet=True).run()
    return out


def progress_rows(run: Path) -> list[dict[str, str]]:
    """progress.csv's rows without the timing columns, as written (strings)."""
    with open(run / "progress.csv", newline="") as fh:
        return [{k: v for k, v in row.items() if k not in TIMING} for row in csv.DictReader(fh)]


def summarise(run: Path) -> dict:
    """What the reference keeps of a run: progress.csv's columns as floats (timing aside), and per
    weight tensor its shape, L2 norm, mean |w| and the entries at flat indices 0, n/3, 2n/3, n-1."""
    rows = progress_rows(run)
    progress = {k: [float(r[k]) if r[k] != "" else math.nan for r in rows] for k in rows[0]}
    weights = {}
    for name, t in sorted(load_file(run / "checkpoint" / "model.safetensors").items()):
        flat = t.detach().double().flatten()
        n = flat.numel()
        idx = sorted({0, n // 3, 2 * n // 3, n - 1}) if n else []
        weights[name] = {"shape": list(t.shape), "norm": float(flat.norm()) if n else 0.0,
                         "mean_abs": float(flat.abs().mean()) if n else 0.0,
                         "entries": [float(flat[i]) for i in idx]}
    return {"progress": progress, "weights": weights}


def _rel(a: float, b: float, scale: float) -> float:
    if math.isnan(a) and math.isnan(b):
        return 0.0
    if math.isnan(a) or math.isnan(b):
        return math.inf
    return abs(a - b) / max(scale, 1e-12)


def deviation(got: dict, ref: dict) -> dict[str, tuple[float, str]]:
    """The largest relative deviation of `got` from `ref`, per part: (value, where). A progress
    value is measured against its column's largest |value|, a norm and mean |w| against themselves,
    an entry against its tensor's root mean square (so a weight near 0 is not judged by its own
    tiny size). A column or tensor present in one and not the other deviates by inf."""
    out: dict[str, tuple[float, str]] = {}
    worst, where = 0.0, ""
    for col in sorted(set(ref["progress"]) | set(got["progress"])):
        a, b = got["progress"].get(col), ref["progress"].get(col)
        if a is None or b is None or len(a) != len(b):
            worst, where = math.inf, f"progress.csv column {col} (missing or another length)"
            break
        scale = max((abs(v) for v in b if not math.isnan(v)), default=0.0)
        for i, (x, y) in enumerate(zip(a, b)):
            d = _rel(x, y, scale)
            if d > worst:
                worst, where = d, f"progress.csv {col} row {i}: {x!r} vs {y!r}"
    out["progress"] = (worst, where)
    worst, where = 0.0, ""
    for name in sorted(set(ref["weights"]) | set(got["weights"])):
        a, b = got["weights"].get(name), ref["weights"].get(name)
        if a is None or b is None or a["shape"] != b["shape"]:
            worst, where = math.inf, f"weight {name} (missing or another shape)"
            break
        rms = b["norm"] / math.sqrt(max(math.prod(b["shape"]), 1))
        for key in ("norm", "mean_abs"):
            d = _rel(a[key], b[key], abs(b[key]))
            if d > worst:
                worst, where = d, f"weight {name} {key}: {a[key]!r} vs {b[key]!r}"
        for j, (x, y) in enumerate(zip(a["entries"], b["entries"])):
            d = _rel(x, y, rms)
            if d > worst:
                worst, where = d, f"weight {name} entry {j}: {x!r} vs {y!r}"
    out["weights"] = (worst, where)
    return out


def _same_bits(a: Path, b: Path) -> None:
    assert progress_rows(a) == progress_rows(b), "progress.csv differs between two runs"
    wa, wb = (load_file(run / "checkpoint" / "model.safetensors") for run in (a, b))
    assert wa.keys() == wb.keys()
    for name in wa:
        assert wa[name].numpy().tobytes() == wb[name].numpy().tobytes(), f"weight {name} differs"


def test_smoke_case_repeats_its_bits_and_matches_the_stored_summary(tmp_path):
    """Trained twice: bit-identical progress.csv (timing aside) and weights; and within RTOL of the
    stored summary, which was written on another machine."""
    a, b = (train_case("smoke", tmp_path / name) for name in ("a", "b"))
    _same_bits(a, b)
    ref = json.loads(REFERENCE.read_text())["smoke"]
    for part, (value, where) in deviation(summarise(a), ref).items():
        assert value <= RTOL, (
            f"smoke: {part} deviates by {value:.3g} (relative; tolerance {RTOL}) at {where}. "
            "If the method changed on purpose, regenerate tests/data/reference_summaries.json "
            "(see this file's docstring)")


@pytest.mark.slow
def test_ml1_three_iterations_repeat_their_bits(tmp_path):
    """The ml1 preset (5 envs, 1,000-step meta-episodes) trained twice for three iterations gives
    the same bits. No stored reference: its physics carries a kernel's last bit into progress.csv
    values 30% apart within three iterations, as far as a method change moves them (measured)."""
    _same_bits(*(train_case("ml1-3it", tmp_path / name) for name in ("a", "b")))


def main() -> None:
    parser = argparse.ArgumentParser(description="The reference cases' stored summaries.")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("write", help="train the stored cases, write tests/data/reference_summaries.json")
    one = sub.add_parser("summarise", help="train one case, write its summary to FILE")
    one.add_argument("case", choices=CASES)
    one.add_argument("file", type=Path)
    one.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                     help="change one config field first (measures a method change)")
    diff = sub.add_parser("diff", help="largest relative deviation of summary A from summary B")
    diff.add_argument("a", type=Path)
    diff.add_argument("b", type=Path)
    args = parser.parse_args()
    import tempfile

    if args.command == "diff":
        a, b = (json.loads(p.read_text()) for p in (args.a, args.b))
        for part, (value, where) in deviation(a, b).items():
            print(f"{part}: {value:.3g}  ({where})")
        return
    with tempfile.TemporaryDirectory() as tmp:
        if args.command == "summarise":
            args.file.write_text(json.dumps(summarise(train_case(args.case, Path(tmp) / "run",
                                                                  tuple(args.set)))))
            return
        summaries = {case: summarise(train_case(case, Path(tmp) / case)) for case in STORED}
    REFERENCE.write_text(json.dumps(summaries, indent=1) + "\n")
    print(f"wrote {REFERENCE}")


if __name__ == "__main__":
    main()
