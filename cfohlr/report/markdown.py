"""The report's text: one section per benchmark (what was trained, success, success per task
class, latent separation, learning curves, the honest reading), the published anchors, the
experiments, the warnings; and writing it with its SVG figures."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cfohlr.evaluate import episode_count
from cfohlr.report import instructions
from cfohlr.report.collect import Group, ReportError, group, headline_split, scan
from cfohlr.report.curves import CURVE_METRIC, group_curve
from cfohlr.report.formatting import duration, fmt_interval, pct, rel, slug, steps
from cfohlr.report.reading import ANCHORS_ML10_TEST, honest_reading
from cfohlr.report.svg import curves_svg, line_colour
from cfohlr.ship import CARD_FILE


def _trained(gs: Sequence[Group], out: Path, h: str) -> list[str]:
    md = [f"{h} What was trained", "",
          "| variant | seeds | env steps | training time per seed (mean) | evaluation | "
          "checkpoints |",
          "| --- | --- | ---: | ---: | --- | --- |"]
    for g in gs:
        st = g.summary["settings"]
        wall = float(np.mean([float(m.meta.get("wall_time_s", 0.0)) for m in g.members]))
        links = ", ".join(
            (f"[{m.name}]({rel(m.path / CARD_FILE, out.parent)})" if m.has_card else m.name)
            + (" (stale eval.json)" if m.stale else "") for m in g.members)
        # Which evaluation each number comes from: the members' eval.json, episodes of each.
        episodes = sorted({episode_count(m.report) for m in g.members})
        md.append(f"| {g.variant} | {', '.join(str(s) for s in g.seeds)} | {steps(g.env_steps)} "
                  f"| {duration(wall)} | eval.json: {'/'.join(st['splits'])}, {st['goals']} goals "
                  f"per class, {st['policy']}, H = {st['horizon']}, "
                  f"{'/'.join(str(n) for n in episodes)} episodes each | {links} |")
    return md


def _success(gs: Sequence[Group], h: str) -> list[str]:
    md = ["", f"{h} Success per variant (%)", "",
          "| variant | seeds | split | rollout 1 | rollout 2 | max |",
          "| --- | ---: | --- | ---: | ---: | ---: |"]
    for g in gs:
        for s in ("train", "test"):
            if s not in g.summary["splits"]:
                continue
            md.append(f"| {g.variant} | {len(g.members)} | {s} | "
                      + " | ".join(fmt_interval(g.interval(s, r)) for r in (1, 2, "max")) + " |")
    splits_seen = [s for s in ("train", "test") if any(s in g.summary["splits"] for g in gs)]
    missing = [s for s in ("train", "test") if s not in splits_seen]
    if missing:
        md += ["", f"The {' and '.join(missing)} split was not evaluated for these checkpoints."]
    return md


def _per_class(gs: Sequence[Group], split: str, h: str) -> list[str]:
    """Rollout-2 success per task class; nothing for a benchmark of one class."""
    classes = list(dict.fromkeys(c for g in gs if split in g.summary["splits"]
                                 for c in g.summary["splits"][split]["classes"]))
    if len(classes) <= 1:
        return []
    md = ["", f"{h} {split.capitalize()} rollout-2 success per task class (%, mean over seeds)",
          "", "| task class | " + " | ".join(g.variant for g in gs) + " |",
          "| --- | " + " | ".join("---:" for _ in gs) + " |"]
    for c in classes:
        cells = []
        for g in gs:
            entry = g.summary["splits"][split]["classes"].get(c)
            cells.append("-" if entry is None else pct(entry["success"][1]["mean"]["estimate"]))
        md.append(f"| {c} | " + " | ".join(cells) + " |")
    return md


def _latent_cell(g: Group, key: str) -> str:
    ci = g.latent_interval(key)
    return "n/a" if ci is None else fmt_interval(ci, scale=1.0, digits=3, signed=True,
                                                 bounds=(-1.0, 1.0))  # a silhouette's range


def _latents(gs: Sequence[Group], h: str) -> list[str]:
    md = ["", f"{h} Latent separation", "",
          "Silhouette scores (in [-1, 1], higher: better separated) of the posterior-mean task "
          "latents z_t along meta-episodes, by task class (holistic) and by goal within a class "
          "(local, mean over classes); from each checkpoint's latent_scores.json.", "",
          "| variant | seeds | episodes per seed | by task class | by goal within a class |",
          "| --- | ---: | --- | ---: | ---: |"]
    for g in gs:
        if any(m.latents is None for m in g.members):
            md.append(f"| {g.variant} | {len(g.members)} | no latent_scores.json | - | - |")
            continue
        eps = sorted({f"{m.latents.get('episodes', '?')} ({m.latents.get('split')})" for m in g.members})
        md.append(f"| {g.variant} | {len(g.members)} | {', '.join(eps)} | "
                  f"{_latent_cell(g, 'category')} | {_latent_cell(g, 'instance_mean')} |")
    return md


def _curves(bench: str, gs: Sequence[Group], smooth: int, fig: Path, out: Path, h: str,
            figures: dict[str, str]) -> list[str]:
    """The learning-curves section; adds its SVG text to figures[str(fig)] when there is one."""
    md = ["", f"{h} Learning curves", ""]
    lines, finals = [], []
    for i, g in enumerate(gs):
        x, y, n = group_curve(g, smooth)
        if n == 0 or len(x) == 0:
            continue
        label = f"{g.variant} ({n} seed{'s' if n != 1 else ''})"
        lines.append((label, line_colour(g.variant, i), x, y))
        finals.append(f"{g.variant} {pct(float(y[-1]))}% at {int(x[-1]):,} steps")
    if not lines:
        md.append("No progress.csv with success_r2 in these checkpoints.")
        return md
    figures[str(fig)] = curves_svg(
        lines, f"{bench}: training success of rollout 2 (mean over seeds)",
        f"{CURVE_METRIC} (moving average of {smooth})")
    md += [f"![{bench} learning curves]({rel(fig, out.parent)})", "",
           f"`{CURVE_METRIC}` of the training batches (train tasks, sampled actions) from "
           "progress.csv against env steps, a trailing moving average of (up to) "
           f"{smooth} iterations per seed, then the mean over seeds. Last smoothed value: "
           + "; ".join(finals) + "."]
    return md


def _benchmark_sections(groups: Sequence[Group], out: Path, fig_dir: Path, smooth: int,
                        figures: dict[str, str], level: int = 2, fig_prefix: str = ""
                        ) -> list[str]:
    """One section (heading `level`) per benchmark of `groups`, in their order; the SVGs are
    named learning_curves-{fig_prefix}{benchmark}.svg in fig_dir."""
    h, sub = "#" * level, "#" * (level + 1)
    md: list[str] = []
    for bench in dict.fromkeys(g.benchmark for g in groups):
        gs = [g for g in groups if g.benchmark == bench]
        split = headline_split(gs)
        fig = fig_dir / f"learning_curves-{fig_prefix}{slug(bench)}.svg"
        md += [f"{h} {bench}", ""]
        md += _trained(gs, out, sub)
        md += _success(gs, sub)
        md += _per_class(gs, split, sub)
        md += instructions.section(gs, "train", sub)
        md += _latents(gs, sub)
        md += _curves(bench, gs, smooth, fig, out, sub, figures)
        md += ["", f"{sub} Honest reading", ""]
        md += [f"- {line}" for line in honest_reading(gs)]
        md.append("")
    return md


def _intro(root: Path, command: str) -> list[str]:
    return [
        "# Results: CFOHLR, its ablations and VariBAD on small budgets",
        "",
        f"Generated by `{command}` from the checkpoints shipped in `{root.as_posix()}` (their "
        "eval.json, latent_scores.json and progress.csv); do not edit by hand, rerun the command.",
        "",
        "Success is the fraction of tasks where `info[\"success\"]` held at any step of the "
        "rollout: rollout 1 is zero-shot, rollout 2 follows one rollout of the same task, max is "
        "success in either; a split's score is the mean over its task classes. Across seeds: "
        "mean and, with 2 or more seeds, the 95% t-interval `[low, high]`, clipped to "
        "[0, 100] (with 2 seeds it is wide); a single number means a single seed.",
        "",
        "All of these runs are tiny next to the paper's (hundreds of millions of env steps): "
        "they show what these budgets give on this machine, not whether the paper's claims hold.",
        "",
    ]


def _anchors() -> list[str]:
    return ["## Published anchors", "",
            "For context only: the Meta-World paper (Yu et al.), Table 1, reports ML10 meta-test "
            "success of "
            + ", ".join(f"{n} {p:.1f}%" for n, p in ANCHORS_ML10_TEST) + ". "
            "The settings differ from ours: their budgets are orders of magnitude larger (hundreds "
            "of millions of env steps), and their Meta-World version, evaluation protocol and "
            "methods are not ours, so these numbers are not directly comparable with the tables "
            "above.", ""]


def _experiments_intro(root: Path) -> list[str]:
    return ["## Experiments", "",
            f"The checkpoints under `{root.as_posix()}/experiments/` were trained with a research "
            "lever that is not the paper's method (cfohlr.experimental; each card names its "
            "lever). They are grouped and compared like the sections above, among themselves "
            "only.", ""]


def build_report(root: str | Path, out: str | Path, figures_dir: str | Path | None = None,
                 smooth: int = 5, command: str | None = None) -> tuple[str, dict[str, str]]:
    """The report's markdown and its figures {path: svg text}, without writing anything.

    out: where the markdown will be written (links are relative to its folder); figures_dir:
    where the SVGs go (default: OUT_STEM/ beside it, e.g. docs/results/). smooth: moving-average
    window of the learning curves, in training iterations."""
    root, out = Path(root), Path(out)
    fig_dir = Path(figures_dir) if figures_dir is not None else out.parent / out.stem
    shipped, skipped = scan(root)
    if not shipped:
        why = "; ".join(f"{n}: {r}" for n, r in skipped) or "no folders holding meta.json"
        raise ReportError(f"no shipped checkpoints with eval.json under {root} ({why}); ship them "
                          f"with `cfohlr ship RUN --out {root.as_posix()}/NAME`")
    groups = group(shipped)
    command = command or f"cfohlr report {root.as_posix()} --out {out.as_posix()}"
    figures: dict[str, str] = {}
    md = _intro(root, command)
    md += _benchmark_sections([g for g in groups if not g.experiment], out, fig_dir, smooth,
                              figures)
    md += _anchors()
    experiments = [g for g in groups if g.experiment]
    if experiments:
        md += _experiments_intro(root)
        md += _benchmark_sections(experiments, out, fig_dir, smooth, figures, level=3,
                                  fig_prefix="experiments-")
    stale = [s.name for s in shipped if s.stale]
    if stale or skipped:
        md += ["## Warnings", ""]
        md += [f"- {n}: eval.json was made at a different env-step count than the weights; "
               "re-ship it." for n in stale]
        md += [f"- {n}: not included ({why})." for n, why in skipped]
        md.append("")
    return "\n".join(md), figures


def write_report(root: str | Path, out: str | Path, figures_dir: str | Path | None = None,
                 smooth: int = 5, command: str | None = None) -> list[Path]:
    """build_report, then write the markdown and the figures; returns the paths written."""
    text, figures = build_report(root, out, figures_dir, smooth, command)
    written = []
    for path, svg in sorted(figures.items()):
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(svg, newline="\n")
        written.append(p)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, newline="\n")
    return [out, *written]
