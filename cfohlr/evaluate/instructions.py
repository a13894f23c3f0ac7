"""The instruction ablation: the same episodes with other instructions for the expert gate (does
the instruction matter?), eval.json's "instructions" block; its texts and paired differences."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cfohlr.evaluate.store import EvaluationError

if TYPE_CHECKING:
    from cfohlr.tasks import Benchmark

INSTRUCTION_ABLATIONS = ("shuffled", "constant")
"""Other instructions for the gate: "shuffled" gives each class the next class's instruction (in
benchmark order, so no class keeps its own), "constant" gives every class CONSTANT_INSTRUCTION."""
CONSTANT_INSTRUCTION = "Complete the task."
INSTRUCTION_DESCRIPTIONS = {
    "shuffled": "each class's gate read the next class's instruction (benchmark order)",
    "constant": f"every class's gate read {CONSTANT_INSTRUCTION!r}",
}


def instruction_texts(benchmark: Benchmark, mode: str = "own") -> dict[str, str]:
    """{category: the instruction its gate reads} for "own", "shuffled" or "constant"
    (INSTRUCTION_ABLATIONS). Raises EvaluationError for "shuffled" on one class."""
    own = benchmark.instructions
    if mode == "own":
        return own
    if mode == "constant":
        return {c: CONSTANT_INSTRUCTION for c in own}
    if mode != "shuffled":
        raise EvaluationError(f"unknown instructions {mode!r}; choose own, "
                              f"{', '.join(INSTRUCTION_ABLATIONS)}")
    names = list(own)
    if len(set(own.values())) < 2:
        raise EvaluationError(f"{benchmark.name} has one instruction, so there is nothing to "
                              "shuffle; use --instructions constant")
    return {c: own[names[(i + 1) % len(names)]] for i, c in enumerate(names)}


def instruction_splits(report: dict[str, Any], split: str) -> dict[str, dict[str, Any]]:
    """{instructions: the split's block ("classes", "mean")} of an eval dict: "own" first, then
    each ablation of its "instructions" that has the split; {} without the split."""
    if split not in report["splits"]:
        return {}
    ablations = report.get("instructions") or {}
    return {"own": report["splits"][split],
            **{m: a["splits"][split] for m, a in ablations.items() if split in a["splits"]}}


def instruction_means(report: dict[str, Any], split: str) -> list[tuple[str, dict[str, Any]]]:
    """[(instructions, the split's mean block)] of an eval dict: "own" first, then each ablation
    of its "instructions" that has the split; [] without ablations or the split."""
    if not report.get("instructions"):
        return []
    return [(m, block["mean"]) for m, block in instruction_splits(report, split).items()]


def paired_differences(report: dict[str, Any], split: str, mode: str, rollout: int = 2
                       ) -> list[np.ndarray] | None:
    """Own minus `mode` success of rollout `rollout` (1-based) per episode, one array per task
    class (file order), from the episodes both kept; None when the ablation kept none (files
    before 2026-12-16) or they are not the own episodes' tasks and seeds."""
    own = (report.get("episodes") or {}).get(split)
    other = (((report.get("instructions") or {}).get(mode) or {}).get("episodes") or {}).get(split)
    if own is None or other is None or (own["task_id"], own["seed"]) != (other["task_id"],
                                                                          other["seed"]):
        return None
    diff = (np.asarray(own["success"], dtype=np.float64)[:, rollout - 1]
            - np.asarray(other["success"], dtype=np.float64)[:, rollout - 1])
    classes = [t.split("/")[0] for t in own["task_id"]]
    return [diff[[i for i, k in enumerate(classes) if k == c]] for c in dict.fromkeys(classes)]


def instruction_lines(reports: Sequence[dict[str, Any]]) -> list[str]:
    """One line per (checkpoint, split, instructions) of the reports that ran instruction
    ablations: mean success over classes per rollout, own instructions first."""
    lines = []
    for report in reports:
        name = Path(report["checkpoint"]["path"]).name
        for split in report["splits"]:
            for mode, mean in instruction_means(report, split):
                succ = " / ".join(f"{100 * v:.1f}" for v in mean["success"])
                lines.append(f"{name} {split} instructions {mode:<8}: success r1..r"
                             f"{len(mean['success'])} {succ} %, max {100 * mean['success_max']:.1f} %")
    return lines
