"""Evaluations of several checkpoints side by side, and evaluation runs with a progress callback.

cfohlr.evaluate aggregates the runs of one variant (training seeds: mean and 95% t-interval) and
cfohlr.analysis.figures draws one summary; comparing variants (cfohlr vs no_c2f vs no_hlc vs
varibad, the paper's Figure 4) needs a table and a grouped bar chart across summaries, built here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import plotly.graph_objects as go

from cfohlr import checkpoint as ckpt_io
from cfohlr import stats
from cfohlr.analysis.figures import palette
from cfohlr.evaluate import (
    EVAL_FILE,
    EvaluationError,
    aggregate,
    evaluate_checkpoint,
    group_reports,
    instruction_means,
    instruction_splits,
    is_stale,
    paired_differences,
    read_eval,
    run_folder,
    store_evaluation,
)
from cfohlr.progress import Progress
from cfohlr.report.formatting import fmt_interval
from workbench.checkpoints import label

METRICS = {"rollout 1": ("success", 0), "rollout 2": ("success", 1), "max": ("success_max", None)}
"""Bar-chart metrics: rollout 1 is zero-shot, max is success in either rollout."""


@dataclass
class Evaluated:
    """A checkpoint and one of its evaluations (eval.json by default), if any."""

    path: Path
    report: dict[str, Any] | None
    note: str | None = None
    file: Path | None = None
    """The evaluation file the report was read from."""


def read_reports(paths: Sequence[Path], files: Sequence[Path | None] | None = None
                 ) -> list[Evaluated]:
    """Each checkpoint's evaluation (files[i], else its eval.json); a missing, unreadable or
    stale one gets a note."""
    out = []
    for i, p in enumerate(paths):
        file = files[i] if files is not None and files[i] is not None else None
        try:
            report = read_eval(file if file is not None else p)
        except EvaluationError as e:
            out.append(Evaluated(p, None, str(e)))
            continue
        note = None
        try:
            if is_stale(report, ckpt_io.read_meta(p)):
                note = "this evaluation is older than the weights: re-run it"
        except ckpt_io.CheckpointError as e:
            note = str(e)
        out.append(Evaluated(p, report, note,
                             file if file is not None else ckpt_io.resolve(p) / EVAL_FILE))
    return out


def summaries(reports: Sequence[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[str]]:
    """One across-seed summary per (benchmark, variant); errors (settings that differ) as text."""
    out, errors = [], []
    for (bench, variant), group in group_reports(reports).items():
        try:
            out.append(aggregate(group))
        except EvaluationError as e:
            errors.append(f"{bench}/{variant}: {e}")
    return out, errors


def _estimate(entry: dict[str, Any], metric: str) -> dict[str, Any]:
    field_, k = METRICS[metric]
    value = entry[field_] if k is None else entry[field_][k]
    return value["mean"]


def _bounds(est: dict[str, Any]) -> tuple[float, float] | None:
    """The 95% interval clipped to [0, 1] (a success rate is never below 0 or above 1; a
    t-interval over a few seeds often is); None for a single run."""
    if est["low"] is None:
        return None
    return max(0.0, float(est["low"])), min(1.0, float(est["high"]))


def _cell(est: dict[str, Any]) -> str:
    bounds = _bounds(est)
    if bounds is None:
        return f"{100 * est['estimate']:.1f}"
    return f"{100 * est['estimate']:.1f} [{100 * bounds[0]:.1f}, {100 * bounds[1]:.1f}]"


def ablation_gaps(ablated: Sequence[tuple[Any, dict[str, Any]]], split: str) -> list[str]:
    """What the instruction table cannot show on `split`: per checkpoint, the ablations that
    ran on other splits only ("checkpoints/ml10-cfohlr-s0: shuffled, constant ran on train
    only"), so an own row alone is never mistaken for the whole comparison."""
    out = []
    for e, ablations in ablated:
        missing = {m: sorted(a["splits"]) for m, a in ablations.items()
                   if split not in a["splits"]}
        if not missing:
            continue
        where = sorted({s for splits in missing.values() for s in splits})
        out.append(f"{label(e.path)}: the {', '.join(missing)} instruction"
                   f"{'s' if len(missing) > 1 else ''} ran on the "
                   f"{' and '.join(where) or 'no'} split{'s' if len(where) > 1 else ''} only, "
                   f"not on {split}")
    return out


def comparison_rows(summaries_: Sequence[dict[str, Any]], split: str) -> list[dict[str, str]]:
    """Rows of the per-task table: task, then success % of rollout 1 / 2 / max per variant
    ("mean [95% interval, clipped to 0..100]" over seeds when a variant has several runs)."""
    usable = [s for s in summaries_ if split in s["splits"]]
    classes = list(dict.fromkeys(c for s in usable for c in s["splits"][split]["classes"]))
    rows = []
    for c in [*classes, "mean"]:
        row = {"task": f"{split} mean" if c == "mean" else c}
        for s in usable:
            block = s["splits"][split]
            entry = block["mean"] if c == "mean" else block["classes"].get(c)
            for metric in METRICS:
                col = f"{s['variant']} ({s['n_runs']}) {metric}"
                if metric == "rollout 2" and s["settings"]["n_roll"] < 2:
                    continue
                row[col] = "" if entry is None else _cell(_estimate(entry, metric))
        rows.append(row)
    return rows


def instruction_rows(ablated: Sequence[tuple[Any, dict[str, Any]]], split: str
                     ) -> list[dict[str, str]]:
    """Rows of the instruction table: per checkpoint and instructions (own, then the ablations of
    its eval.json's "instructions"), mean success % over classes per rollout and max, and own -
    this in rollout 2 on the same goals (points, mean over classes, 95% bootstrap over goals)."""
    rows = []
    for e, _ in ablated:
        for mode, mean in instruction_means(e.report, split):
            row = {"checkpoint": label(e.path), "instructions": mode}
            row |= {f"success r{k + 1} %": f"{100 * v:.1f}" for k, v in enumerate(mean["success"])}
            row["success max %"] = f"{100 * mean['success_max']:.1f}"
            diff = None if mode == "own" else paired_differences(e.report, split, mode)
            row["own - this, r2 (points)"] = (
                "" if mode == "own" else "no paired episodes" if diff is None
                else fmt_interval(stats.nested_bootstrap_interval([diff]), signed=True,
                                  bounds=(-1.0, 1.0)))
            rows.append(row)
    return rows


def instruction_class_rows(ablated: Sequence[tuple[Any, dict[str, Any]]], split: str,
                           rollout: int = 2) -> list[dict[str, str]]:
    """Per checkpoint and task class: success % of rollout `rollout` with the own instructions
    and with each ablation, side by side (a mean over classes can hide a gate that helps one
    class and hurts another)."""
    rows = []
    for e, _ in ablated:
        if split not in e.report["splits"]:
            continue
        blocks = {m: b["classes"] for m, b in instruction_splits(e.report, split).items()}
        for c in blocks["own"]:
            row = {"checkpoint": label(e.path), "task class": c}
            row |= {f"{mode} r{rollout} %": f"{100 * b[c]['success'][rollout - 1]:.1f}"
                    for mode, b in blocks.items() if c in b}
            rows.append(row)
    return rows


def comparison_figure(summaries_: Sequence[dict[str, Any]], split: str,
                      metric: str = "max") -> go.Figure:
    """Success rate (%) per task class, one bar per variant, error bars the 95% interval."""
    usable = [s for s in summaries_ if split in s["splits"]]
    if not usable:
        raise ValueError(f"no evaluation has the {split} split")
    classes = list(dict.fromkeys(c for s in usable for c in s["splits"][split]["classes"]))
    xs = [*classes, f"{split} mean"]
    fig = go.Figure()
    for s, colour in zip(usable, palette(len(usable))):
        block = s["splits"][split]
        ys, up, down = [], [], []
        for c in classes + ["mean"]:
            entry = block["mean"] if c == "mean" else block["classes"].get(c)
            est = None if entry is None else _estimate(entry, metric)
            bounds = None if est is None else _bounds(est)
            ys.append(None if est is None else 100 * est["estimate"])
            up.append(0.0 if bounds is None else 100 * max(0.0, bounds[1] - est["estimate"]))
            down.append(0.0 if bounds is None else 100 * max(0.0, est["estimate"] - bounds[0]))
        fig.add_trace(go.Bar(x=xs, y=ys, name=f"{s['variant']} ({s['n_runs']} run(s))",
                             marker_color=colour,
                             error_y={"type": "data", "symmetric": False, "array": up,
                                      "arrayminus": down, "visible": any(up) or any(down)}))
    bench = ", ".join(dict.fromkeys(str(s["benchmark"]) for s in usable))
    fig.update_layout(template="plotly_white", barmode="group",
                      title={"text": f"{bench} {split} tasks: success rate, {metric} (mean and "
                                     "95% interval over seeds, clipped to 0..100)", "x": 0.01},
                      yaxis={"title": "success rate (%)", "range": [0, 105]},
                      margin={"l": 60, "r": 20, "t": 60, "b": 50})
    return fig


def run_evaluation(ck: ckpt_io.Checkpoint, *, split: str, goals: int, seeds: Sequence[int],
                   deterministic: bool = True, horizon: int | None = None,
                   progress: Progress | None = None) -> tuple[dict[str, Any], Path]:
    """evaluate_checkpoint with a progress callback; the report is stored as its own file
    (cfohlr.evaluate.store_evaluation), never over an existing eval.json. Returns the report
    and its file."""
    report = evaluate_checkpoint(ck, split=split, goals=goals, seeds=list(seeds),
                                 deterministic=deterministic, horizon=horizon,
                                 progress=progress or False, write=False,
                                 command="workbench Evaluation page")
    return report, store_evaluation(ck.path, report)


# ------------------------------------------------------------------------------ stored runs


def source_label(folder: Path, file: Path) -> str:
    """eval.json, or evals/NAME.json, for a table's caption and the picker of evaluations."""
    try:
        return file.relative_to(run_folder(Path(folder))).as_posix()
    except ValueError:
        return file.name
