"""Does the instruction matter: success with the own instructions beside eval.json's instruction
ablations (shuffled, constant), across the seeds of a gated variant, with the paired difference
own - other resampled over seeds and goals."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cfohlr import stats
from cfohlr.evaluate import INSTRUCTION_ABLATIONS, instruction_splits, paired_differences
from cfohlr.report.collect import Group, Shipped
from cfohlr.report.formatting import fmt_interval, pct

ROLLOUT = 2
"""The rollout the section reads (1-based): rollout 2, after one rollout of the task."""


def modes_of(gs: Sequence[Group], split: str) -> list[str]:
    """The ablations that some checkpoint of `gs` ran on `split`, in INSTRUCTION_ABLATIONS order."""
    return [mode for mode in INSTRUCTION_ABLATIONS
            if any(mode in instruction_splits(m.report, split) for g in gs for m in g.members)]


def _success(m: Shipped, split: str, mode: str, c: str | None = None) -> float | None:
    """Rollout-ROLLOUT success of `mode` on `split`: the mean over classes, or class c's."""
    block = instruction_splits(m.report, split).get(mode)
    entry = None if block is None else block["mean"] if c is None else block["classes"].get(c)
    return None if entry is None else float(entry["success"][ROLLOUT - 1])


def section(gs: Sequence[Group], split: str, h: str) -> list[str]:
    """The report's "Does the instruction matter?" tables for `split`; [] without ablations."""
    modes = modes_of(gs, split)
    if not modes:
        return []
    gated = [g for g in gs if any(_success(m, split, mode) is not None
                                  for m in g.members for mode in modes)]
    md = ["", f"{h} Does the instruction matter? ({split}, rollout {ROLLOUT}, %)", "",
          "The same goals evaluated again with other instructions for the expert gate "
          "(`cfohlr evaluate CHECKPOINT --split train --instructions shuffled constant --merge`): "
          "shuffled gives each task class another class's instruction, constant one text for "
          "all. Success: mean over seeds [95% t-interval]. Own - this: the paired difference in "
          "points (the same goals), mean over seeds of the mean over task classes [95% bootstrap "
          "interval, resampling seeds, then goals within each class]; positive: the own "
          "instructions do better.", "",
          "| variant | seeds | instructions | success | own - this (points) |",
          "| --- | ---: | --- | ---: | ---: |"]
    for g in gated:
        for mode in ("own", *modes):
            members = [m for m in g.members if _success(m, split, mode) is not None]
            if not members:
                continue
            ci = stats.t_interval([_success(m, split, mode) for m in members])
            diff = "-"
            if mode != "own":
                runs = [d for m in members
                        if (d := paired_differences(m.report, split, mode, ROLLOUT)) is not None]
                diff = ("no paired episodes (re-run with --instructions)" if not runs else
                        fmt_interval(stats.nested_bootstrap_interval(runs), signed=True,
                                     bounds=(-1.0, 1.0)))
            md.append(f"| {g.variant} | {len(members)} | {mode} | {fmt_interval(ci)} | {diff} |")
    classes = list(dict.fromkeys(c for g in gated for m in g.members
                                 for c in m.report["splits"].get(split, {}).get("classes", {})))
    columns = [(g, mode) for g in gated for mode in ("own", *modes)]
    md += ["", f"Per task class (mean over seeds, rollout {ROLLOUT}, %):", "",
           "| task class | " + " | ".join(f"{g.variant} {mode}" for g, mode in columns) + " |",
           "| --- | " + " | ".join("---:" for _ in columns) + " |"]
    for c in classes:
        cells = []
        for g, mode in columns:
            vals = [v for m in g.members if (v := _success(m, split, mode, c)) is not None]
            cells.append(pct(float(np.mean(vals))) if vals else "-")
        md.append(f"| {c} | " + " | ".join(cells) + " |")
    return md
