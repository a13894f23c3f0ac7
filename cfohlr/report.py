"""The results report of shipped checkpoints: `cfohlr report checkpoints/ --out docs/results.md`.

Scans the shipped checkpoint folders under a root (each written by `cfohlr ship`: meta.json,
config.json, eval.json, card.md, progress.csv, latent_scores.json), groups them by benchmark
(ML1 and smoke per task class) and variant, and writes one markdown file with, per benchmark:
what was trained (seeds, env steps, time), train / test success per rollout (mean over seeds with
a 95% t-interval from cfohlr.evaluate.aggregate when there are >= 2 seeds), success per task
class, latent separation scores, learning curves (an SVG per benchmark beside the report), the
published anchors and an "honest reading" whose every sentence is computed from those numbers.

The output is a pure function of the files read: sorted order, fixed float formatting, no
timestamps or absolute paths; rerunning gives byte-identical markdown and SVG files. The SVG is
written by hand (a few polylines): matplotlib is not a dependency, and kaleido's SVG/PNG embed
random element ids and renderer details, so they would not be byte-stable.
"""

from __future__ import annotations

import html
import json
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cfohlr import checkpoint as ckpt_io
from cfohlr import stats
from cfohlr.evaluate import EVAL_FILE, EvaluationError, aggregate, is_stale, read_eval
from cfohlr.ship import CARD_FILE, LATENT_FILE, benchmark_label

VARIANT_ORDER = ("cfohlr", "no_c2f", "no_hlc", "gmvae", "varibad")
VARIANT_COLOURS = {"cfohlr": "#1f77b4", "no_c2f": "#ff7f0e", "no_hlc": "#2ca02c",
                   "gmvae": "#9467bd", "varibad": "#d62728"}
EXTRA_COLOURS = ("#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")
BENCHMARK_ORDER = ("ml10", "ml45", "ml1", "smoke")
# The paper's claimed ordering (CFOHLR > w/o C2F, w/o HLC > VariBAD) as (better, worse) pairs.
PAPER_ORDER = (("cfohlr", "no_c2f"), ("cfohlr", "no_hlc"), ("no_c2f", "varibad"),
               ("no_hlc", "varibad"), ("cfohlr", "varibad"))
# Meta-World paper (Yu et al.), Table 1: ML10 meta-test success rates.
ANCHORS_ML10_TEST = (("RL2", 35.8), ("MAML", 31.6), ("PEARL", 13.0))
CURVE_METRIC = "success_r2"


class ReportError(RuntimeError):
    """A report that cannot be made; the message is one line saying what and how to fix."""


@dataclass
class Shipped:
    """One shipped checkpoint folder, as read from disk."""

    name: str
    """Folder path relative to the scanned root (posix)."""
    path: Path
    meta: dict[str, Any]
    env: dict[str, Any]
    """config.json's env block."""
    report: dict[str, Any]
    """eval.json."""
    latents: dict[str, Any] | None
    """latent_scores.json, if present."""
    progress: dict[str, np.ndarray] | None
    """progress.csv columns (rows,), if present."""
    has_card: bool
    config: dict[str, Any] = field(default_factory=dict)
    """config.json, whole (its sections as dicts)."""

    @property
    def variant(self) -> str:
        return str(self.meta.get("variant", "?"))

    @property
    def benchmark(self) -> str:
        """"ml10", or "ml1 (push-v3)" for the one-class benchmarks (ship.benchmark_label)."""
        return benchmark_label(self.config, self.meta)

    @property
    def stale(self) -> bool:
        return is_stale(self.report, self.meta)


@dataclass
class Group:
    """The checkpoints of one (benchmark, variant): the seeds of a variant."""

    benchmark: str
    variant: str
    members: list[Shipped]
    summary: dict[str, Any] = field(repr=False)
    """cfohlr.evaluate.aggregate of the members' eval.json."""

    @property
    def seeds(self) -> list[Any]:
        return [m.meta.get("seed") for m in self.members]

    @property
    def env_steps(self) -> list[int]:
        return [int(m.meta.get("env_steps", 0)) for m in self.members]

    def interval(self, split: str, rollout: int | str) -> stats.Interval | None:
        """Mean success over seeds with its 95% t-interval (fractions); rollout 1-based or "max".
        None when the split was not evaluated."""
        block = self.summary["splits"].get(split)
        if block is None:
            return None
        entry = block["mean"]["success_max" if rollout == "max" else "success"]
        if rollout != "max":
            entry = entry[int(rollout) - 1]
        return stats.t_interval(entry["values"])


# --------------------------------------------------------------------------------------------
# Reading


def _read_json(file: Path) -> dict[str, Any]:
    try:
        data = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ReportError(f"{file} is unreadable ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise ReportError(f"{file} does not hold a JSON object")
    return data


def scan(root: str | Path) -> tuple[list[Shipped], list[tuple[str, str]]]:
    """The shipped checkpoints under root (folders holding meta.json; hidden folders and caches
    skipped), sorted by name, and the folders left out with the reason (no eval.json, ...)."""
    from cfohlr.analysis.figures import read_progress

    root = Path(root)
    if not root.is_dir():
        raise ReportError(f"no folder {root}: ship checkpoints into it with "
                          f"`cfohlr ship RUN --out {root}/NAME`")
    found: list[Shipped] = []
    skipped: list[tuple[str, str]] = []
    metas = sorted(root.rglob("meta.json"), key=lambda p: p.relative_to(root).as_posix())
    for meta_file in metas:
        folder = meta_file.parent
        rel = folder.relative_to(root)
        if any(part.startswith(".") or part == "cache" for part in rel.parts):
            continue
        name = rel.as_posix() if rel.parts else root.name
        try:
            meta = ckpt_io.read_meta(folder)
        except ckpt_io.CheckpointError as e:
            skipped.append((name, str(e).replace(str(folder), name)))
            continue
        if not (folder / EVAL_FILE).exists():
            skipped.append((name, "no eval.json (ship it with `cfohlr ship`)"))
            continue
        try:
            report = read_eval(folder / EVAL_FILE)
        except EvaluationError as e:
            skipped.append((name, str(e).replace(str(folder), name)))
            continue
        config = ckpt_io.upgrade_config(_read_json(folder / "config.json"))
        env = config.get("env", {})
        latents = _read_json(folder / LATENT_FILE) if (folder / LATENT_FILE).exists() else None
        try:
            progress = read_progress(folder / "progress.csv")
        except (FileNotFoundError, ValueError):
            progress = None
        found.append(Shipped(name, folder, meta, env, report, latents, progress,
                             (folder / CARD_FILE).exists(), config))
    return found, skipped


def _variant_rank(v: str) -> tuple[int, str]:
    return (VARIANT_ORDER.index(v) if v in VARIANT_ORDER else len(VARIANT_ORDER), v)


def _bench_rank(b: str) -> tuple[int, str]:
    base = b.split(" ")[0]
    return (BENCHMARK_ORDER.index(base) if base in BENCHMARK_ORDER else len(BENCHMARK_ORDER), b)


def _seed_key(s: Shipped) -> tuple[int, str, str]:
    seed = s.meta.get("seed")
    return (int(seed) if isinstance(seed, int) else 1 << 30, str(seed), s.name)


def group(shipped: Sequence[Shipped]) -> list[Group]:
    """Group by (benchmark, variant) in report order (benchmark, then VARIANT_ORDER), members by
    seed; each group's eval.json files pooled with cfohlr.evaluate.aggregate."""
    by: dict[tuple[str, str], list[Shipped]] = {}
    for s in shipped:
        by.setdefault((s.benchmark, s.variant), []).append(s)
    out = []
    for bench, variant in sorted(by, key=lambda k: (_bench_rank(k[0]), _variant_rank(k[1]))):
        members = sorted(by[(bench, variant)], key=_seed_key)
        try:
            summary = aggregate([m.report for m in members])
        except EvaluationError as e:
            names = ", ".join(m.name for m in members)
            raise ReportError(f"cannot pool {variant} on {bench} ({names}): {e}") from None
        if summary["settings"]["n_roll"] < 2:
            raise ReportError(f"{variant} on {bench} was evaluated with 1 rollout per meta-episode; "
                              "the report compares rollout 1 and 2 (n_roll >= 2)")
        out.append(Group(bench, variant, members, summary))
    return out


# --------------------------------------------------------------------------------------------
# Formatting


def _pct(v: float) -> str:
    return f"{100.0 * v:.1f}"


def fmt_interval(ci: stats.Interval | None, scale: float = 100.0, digits: int = 1,
                 signed: bool = False) -> str:
    """"45.0 [30.1, 59.9]" (estimate [95% low, high]), or the estimate alone for one seed."""
    if ci is None:
        return "not evaluated"
    f = f"{{:{'+' if signed else ''}.{digits}f}}"
    est = f.format(ci.estimate * scale)
    if math.isnan(ci.low):
        return est
    return f"{est} [{f.format(ci.low * scale)}, {f.format(ci.high * scale)}]"


def _duration(seconds: float) -> str:
    if seconds >= 3600:
        return f"{seconds / 3600:.2f} h"
    if seconds >= 60:
        return f"{seconds / 60:.1f} min"
    return f"{seconds:.1f} s"


def _steps(values: Sequence[int]) -> str:
    if len(set(values)) == 1:
        return f"{values[0]:,}"
    return f"{min(values):,} to {max(values):,}"


def _steps_short(v: float) -> str:
    if v >= 1e6:
        return f"{v / 1e6:g}M"
    if v >= 1e3:
        return f"{v / 1e3:g}k"
    return f"{v:g}"


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in text).strip("-").replace("--", "-")


def _rel(target: Path, start: Path) -> str:
    return Path(os.path.relpath(target.resolve(), start.resolve())).as_posix()


def _headline_split(groups: Sequence[Group]) -> str:
    """"test" when every group evaluated it, else "train"."""
    return "test" if all("test" in g.summary["splits"] for g in groups) else "train"


# --------------------------------------------------------------------------------------------
# Learning curves


def smoothed(x: np.ndarray, y: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Trailing moving average of y over the last `window` rows (fewer at the start, so every
    row keeps its point); NaN rows removed first. Returns (x (M,), y (M,))."""
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep].astype(np.float64)
    w = max(1, int(window))
    if len(y) == 0 or w == 1:
        return x, y
    c = np.concatenate([[0.0], np.cumsum(y)])
    idx = np.arange(1, len(y) + 1)
    start = np.maximum(0, idx - w)
    return x, (c[idx] - c[start]) / (idx - start)


def mean_curve(curves: Sequence[tuple[np.ndarray, np.ndarray]], n_grid: int = 100
               ) -> tuple[np.ndarray, np.ndarray]:
    """The mean over seeds of (x, y) curves: on their shared x values when the seeds logged the
    same env steps (common prefix), else linearly interpolated onto n_grid points of the range
    all seeds cover."""
    curves = [c for c in curves if len(c[0])]
    if not curves:
        return np.zeros(0), np.zeros(0)
    if len(curves) == 1:
        return curves[0]
    n = min(len(c[0]) for c in curves)
    if all(np.array_equal(c[0][:n], curves[0][0][:n]) for c in curves):
        return curves[0][0][:n], np.mean([c[1][:n] for c in curves], axis=0)
    lo, hi = max(c[0][0] for c in curves), min(c[0][-1] for c in curves)
    if hi <= lo:
        return np.zeros(0), np.zeros(0)
    grid = np.linspace(lo, hi, n_grid)
    return grid, np.mean([np.interp(grid, c[0], c[1]) for c in curves], axis=0)


def _nice_ticks(hi: float, n: int = 5) -> list[float]:
    if hi <= 0:
        return [0.0]
    raw = hi / n
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    return [i * step for i in range(int(hi / step + 1e-9) + 1)]


def curves_svg(lines: Sequence[tuple[str, str, np.ndarray, np.ndarray]], title: str,
               y_label: str) -> str:
    """A line chart as SVG text: lines are (label, colour, x env steps (M,), y success in [0, 1]
    (M,)); y axis 0-100%. Fixed formatting, so the same data give the same bytes."""
    W, H, L, R, T, B = 820, 420, 70, 200, 50, 55
    pw, ph = W - L - R, H - T - B
    x_max = max([float(x[-1]) for _, _, x, _ in lines if len(x)] + [1.0])
    ticks = _nice_ticks(x_max)
    x_hi = max(ticks[-1], x_max)

    def px(x: float) -> str:
        return f"{L + pw * x / x_hi:.1f}"

    def py(y: float) -> str:
        return f"{T + ph * (1.0 - y):.1f}"

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" '
           f'viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12">',
           f'<rect x="0" y="0" width="{W}" height="{H}" fill="white"/>',
           f'<text x="{L}" y="24" font-size="14">{html.escape(title)}</text>']
    for k in range(6):
        y = k / 5
        out.append(f'<line x1="{L}" y1="{py(y)}" x2="{L + pw}" y2="{py(y)}" stroke="#e5e5e5"/>')
        out.append(f'<text x="{L - 8}" y="{float(py(y)) + 4:.1f}" text-anchor="end">'
                   f'{100 * y:.0f}%</text>')
    for t in ticks:
        out.append(f'<line x1="{px(t)}" y1="{T + ph}" x2="{px(t)}" y2="{T + ph + 5}" stroke="#333"/>')
        out.append(f'<text x="{px(t)}" y="{T + ph + 19}" text-anchor="middle">{_steps_short(t)}</text>')
    out.append(f'<rect x="{L}" y="{T}" width="{pw}" height="{ph}" fill="none" stroke="#333"/>')
    out.append(f'<text x="{L + pw / 2:.1f}" y="{H - 12}" text-anchor="middle">env steps</text>')
    out.append(f'<text x="16" y="{T + ph / 2:.1f}" text-anchor="middle" '
               f'transform="rotate(-90 16 {T + ph / 2:.1f})">{html.escape(y_label)}</text>')
    for i, (label, colour, x, y) in enumerate(lines):
        if len(x) == 1:
            out.append(f'<circle cx="{px(float(x[0]))}" cy="{py(float(y[0]))}" r="3" fill="{colour}"/>')
        elif len(x):
            pts = " ".join(f"{px(float(a))},{py(float(b))}" for a, b in zip(x, y))
            out.append(f'<polyline fill="none" stroke="{colour}" stroke-width="2" points="{pts}"/>')
        ly = T + 14 + 20 * i
        out.append(f'<line x1="{L + pw + 15}" y1="{ly - 4}" x2="{L + pw + 40}" y2="{ly - 4}" '
                   f'stroke="{colour}" stroke-width="2"/>')
        out.append(f'<text x="{L + pw + 46}" y="{ly}">{html.escape(label)}</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def _colour(variant: str, i: int) -> str:
    return VARIANT_COLOURS.get(variant, EXTRA_COLOURS[i % len(EXTRA_COLOURS)])


def group_curve(g: Group, window: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(x, y, n seeds with a curve): CURVE_METRIC vs env steps, smoothed per seed, averaged."""
    per = [smoothed(m.progress["env_steps"], m.progress[CURVE_METRIC], window)
           for m in g.members
           if m.progress is not None and CURVE_METRIC in m.progress and "env_steps" in m.progress]
    x, y = mean_curve(per)
    return x, y, len(per)


# --------------------------------------------------------------------------------------------
# The honest reading


def _overlap(a: stats.Interval, b: stats.Interval) -> bool | None:
    """Whether two 95% intervals overlap; None when either is undefined (one seed)."""
    if math.isnan(a.low) or math.isnan(b.low):
        return None
    return a.low <= b.high and b.low <= a.high


# Config fields that say how a run was launched, not what it learned from.
_NOT_A_SETTING = {"variant", "seed", "device", "train.checkpoint_every", "train.torch_threads",
                  "train.update_threads", "env.n_workers"}


def setting_differences(groups: Sequence[Group]) -> dict[str, dict[str, Any]]:
    """Config fields ("section.name") whose values differ between the checkpoints of `groups`,
    each mapped to {checkpoint name: value}; launch details (_NOT_A_SETTING) left out."""
    flat: dict[str, dict[str, Any]] = {}
    for g in groups:
        for m in g.members:
            for key, value in m.config.items():
                items = value.items() if isinstance(value, dict) else [(None, value)]
                for name, v in items:
                    full = key if name is None else f"{key}.{name}"
                    flat.setdefault(full, {})[m.name] = v
    n = sum(len(g.members) for g in groups)
    return {k: v for k, v in flat.items() if k not in _NOT_A_SETTING
            and (len(v) < n or len({json.dumps(x, sort_keys=True) for x in v.values()}) > 1)}


def honest_reading(groups: Sequence[Group]) -> list[str]:
    """Bullet sentences about one benchmark's groups, each computed from their numbers."""
    split = _headline_split(groups)
    out: list[str] = []
    lacking = [g.variant for g in groups if split not in g.summary["splits"]]
    if lacking:
        out.append(f"Not evaluated on the {split} split, so left out of this reading: "
                   f"{', '.join(lacking)}.")
        groups = [g for g in groups if split in g.summary["splits"]]
        if not groups:
            return out
    if any(m.env.get("goal_observable") for g in groups for m in g.members):
        out.append("The goal is in the observation here (an oracle): nothing has to be inferred, "
                   "so these numbers measure the learner (PPO, the policy network, the reward "
                   "scale), not task inference, and are no target for the goal-hidden runs.")
    differ = setting_differences(groups)
    if differ:
        listed = "; ".join(f"{k} ({', '.join(f'{n}: {json.dumps(v)}' for n, v in sorted(by.items()))})"
                           for k, by in sorted(differ.items()))
        out.append(f"The checkpoints here were not all trained with the same settings, so their "
                   f"differences are not the variants' alone: {listed}.")
    steps = sorted({s for g in groups for s in g.env_steps})
    seeds = {g.variant: len(g.members) for g in groups}
    seed_text = ", ".join(f"{v} {n}" for v, n in seeds.items())
    if len(steps) == 1:
        out.append(f"Every checkpoint here trained for {steps[0]:,} env steps (seeds: {seed_text}). "
                   "The paper trains for hundreds of millions of env steps: these are small runs, "
                   "not paper-level results.")
    else:
        out.append(f"The budgets differ ({steps[0]:,} to {steps[-1]:,} env steps; seeds: "
                   f"{seed_text}), so this is not an equal-budget comparison. The paper trains for "
                   "hundreds of millions of env steps: these are small runs, not paper-level results.")
    r2 = {g.variant: g.interval(split, 2) for g in groups}
    r1 = {g.variant: g.interval(split, 1) for g in groups}
    mx = {g.variant: g.interval(split, "max") for g in groups}
    if all(mx[v].estimate == 0 for v in mx):
        out.append(f"No variant succeeds on any {split} task in any rollout (0.0% everywhere): at "
                   "this budget these runs cannot rank the variants.")
    elif len(groups) > 1:
        ranked = sorted(r2, key=lambda v: (-round(r2[v].estimate, 12), _variant_rank(v)))
        top = r2[ranked[0]].estimate
        best = [v for v in ranked if round(r2[v].estimate, 12) == round(top, 12)]
        if len(best) > 1:
            out.append(f"Highest {split} rollout-2 success: a tie between {', '.join(best)} at "
                       f"{_pct(top)}%.")
        else:
            b = best[0]
            out.append(f"Highest {split} rollout-2 success: {b} at {_pct(top)}% "
                       f"({seeds[b]} seed{'s' if seeds[b] != 1 else ''}).")
            for v in ranked[1:]:
                ov = _overlap(r2[b], r2[v])
                if ov is None:
                    why = ("one seed on at least one side, so there is no interval and the "
                           "difference is untested")
                elif ov:
                    why = f"the 95% intervals overlap, so these seeds do not separate it from {b}"
                else:
                    why = f"its 95% interval lies entirely below {b}'s"
                out.append(f"{v}: {_pct(r2[v].estimate)}%; {why}.")
        pairs = [(a, b) for a, b in PAPER_ORDER if a in r2 and b in r2]
        if pairs:
            agree = [(a, b) for a, b in pairs if r2[a].estimate > r2[b].estimate]
            separated = [(a, b) for a, b in agree if _overlap(r2[a], r2[b]) is False]
            listed = "; ".join(f"{a} vs {b}: {_pct(r2[a].estimate)}% vs {_pct(r2[b].estimate)}%"
                               for a, b in pairs)
            out.append(f"The paper's ordering (CFOHLR > w/o C2F, w/o HLC > VariBAD) on {split} "
                       f"rollout-2 success: {len(agree)} of the {len(pairs)} pairs present have "
                       f"their means in the paper's order, {len(separated)} of them with "
                       f"non-overlapping 95% intervals ({listed}).")
    diffs = ", ".join(f"{v} {100 * (r2[v].estimate - r1[v].estimate):+.1f}" for v in r2)
    out.append(f"Rollout 2 minus rollout 1 ({split} success, percentage points; positive: the second "
               f"rollout of a task succeeds more often than the first): {diffs}.")
    lat = {g.variant: _latent_interval(g, "category") for g in groups}
    lat = {v: ci for v, ci in lat.items() if ci is not None}
    if len(lat) > 1:
        b = max(lat, key=lambda v: (lat[v].estimate, -_variant_rank(v)[0]))
        out.append(f"Highest latent silhouette by task class: {b} ({lat[b].estimate:+.3f}); "
                   "a clustering score of the task latents, not a success measure.")
    if groups[0].benchmark == "ml10" and split == "test":
        best_r2 = max(r2[v].estimate for v in r2)
        anchors = ", ".join(f"{n} {p:.1f}%" for n, p in ANCHORS_ML10_TEST)
        n_below = sum(1 for _, p in ANCHORS_ML10_TEST if 100 * best_r2 < p)
        out.append(f"The best test rollout-2 success here ({_pct(best_r2)}%) is below {n_below} of "
                   f"the 3 published ML10 anchors ({anchors}); their settings and budgets differ, "
                   "so this places the numbers, it does not rank the methods.")
    return out


def _latent_interval(g: Group, key: str) -> stats.Interval | None:
    vals = []
    for m in g.members:
        v = None if m.latents is None else m.latents.get("scores", {}).get(key)
        if v is None:
            return None
        vals.append(float(v))
    return stats.t_interval(vals) if vals else None


# --------------------------------------------------------------------------------------------
# The report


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
    benches = list(dict.fromkeys(g.benchmark for g in groups))
    command = command or f"cfohlr report {root.as_posix()} --out {out.as_posix()}"
    md: list[str] = [
        "# Results: CFOHLR, its ablations and VariBAD on small budgets",
        "",
        f"Generated by `{command}` from the checkpoints shipped in `{root.as_posix()}` (their "
        "eval.json, latent_scores.json and progress.csv); do not edit by hand, rerun the command.",
        "",
        "Success is the fraction of tasks where `info[\"success\"]` held at any step of the "
        "rollout: rollout 1 is zero-shot, rollout 2 follows one rollout of the same task, max is "
        "success in either; a split's score is the mean over its task classes. Across seeds: "
        "mean and, with 2 or more seeds, the 95% t-interval `[low, high]` (not clipped to "
        "[0, 100]); a single number means a single seed.",
        "",
        "All of these runs are tiny next to the paper's (hundreds of millions of env steps): "
        "they show what these budgets give on this machine, not whether the paper's claims hold.",
        "",
    ]
    figures: dict[str, str] = {}
    for bench in benches:
        gs = [g for g in groups if g.benchmark == bench]
        split = _headline_split(gs)
        md += [f"## {bench}", "", "### What was trained", "",
               "| variant | seeds | env steps | training time per seed (mean) | evaluation | "
               "checkpoints |",
               "| --- | --- | ---: | ---: | --- | --- |"]
        for g in gs:
            st = g.summary["settings"]
            wall = float(np.mean([float(m.meta.get("wall_time_s", 0.0)) for m in g.members]))
            links = ", ".join(
                (f"[{m.name}]({_rel(m.path / CARD_FILE, out.parent)})" if m.has_card else m.name)
                + (" (stale eval.json)" if m.stale else "") for m in g.members)
            md.append(f"| {g.variant} | {', '.join(str(s) for s in g.seeds)} | {_steps(g.env_steps)} "
                      f"| {_duration(wall)} | {'/'.join(st['splits'])}, {st['goals']} goals per class, "
                      f"{st['policy']}, H = {st['horizon']} | {links} |")
        md += ["", "### Success per variant (%)", "",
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
        classes = list(dict.fromkeys(c for g in gs if split in g.summary["splits"]
                                     for c in g.summary["splits"][split]["classes"]))
        if len(classes) > 1:
            md += ["", f"### {split.capitalize()} rollout-2 success per task class (%, mean over seeds)",
                   "", "| task class | " + " | ".join(g.variant for g in gs) + " |",
                   "| --- | " + " | ".join("---:" for _ in gs) + " |"]
            for c in classes:
                cells = []
                for g in gs:
                    entry = g.summary["splits"][split]["classes"].get(c)
                    cells.append("-" if entry is None else _pct(entry["success"][1]["mean"]["estimate"]))
                md.append(f"| {c} | " + " | ".join(cells) + " |")
        md += ["", "### Latent separation", "",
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

            def lat_cell(key: str, g: Group = g) -> str:
                ci = _latent_interval(g, key)
                return "n/a" if ci is None else fmt_interval(ci, scale=1.0, digits=3, signed=True)

            md.append(f"| {g.variant} | {len(g.members)} | {', '.join(eps)} | {lat_cell('category')} "
                      f"| {lat_cell('instance_mean')} |")
        md += ["", "### Learning curves", ""]
        lines, finals = [], []
        for i, g in enumerate(gs):
            x, y, n = group_curve(g, smooth)
            if n == 0 or len(x) == 0:
                continue
            label = f"{g.variant} ({n} seed{'s' if n != 1 else ''})"
            lines.append((label, _colour(g.variant, i), x, y))
            finals.append(f"{g.variant} {_pct(float(y[-1]))}% at {int(x[-1]):,} steps")
        if lines:
            fig = fig_dir / f"learning_curves-{_slug(bench)}.svg"
            figures[str(fig)] = curves_svg(
                lines, f"{bench}: training success of rollout 2 (mean over seeds)",
                f"{CURVE_METRIC} (moving average of {smooth})")
            md += [f"![{bench} learning curves]({_rel(fig, out.parent)})", "",
                   f"`{CURVE_METRIC}` of the training batches (train tasks, sampled actions) from "
                   "progress.csv against env steps, a trailing moving average of (up to) "
                   f"{smooth} iterations per seed, then the mean over seeds. Last smoothed value: "
                   + "; ".join(finals) + "."]
        else:
            md.append("No progress.csv with success_r2 in these checkpoints.")
        md += ["", "### Honest reading", ""]
        md += [f"- {line}" for line in honest_reading(gs)]
        md.append("")
    md += ["## Published anchors", "",
           "For context only: the Meta-World paper (Yu et al.), Table 1, reports ML10 meta-test "
           "success of "
           + ", ".join(f"{n} {p:.1f}%" for n, p in ANCHORS_ML10_TEST) + ". "
           "The settings differ from ours: their budgets are orders of magnitude larger (hundreds "
           "of millions of env steps), and their Meta-World version, evaluation protocol and "
           "methods are not ours, so these numbers are not directly comparable with the tables "
           "above.", ""]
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


def main(argv: Sequence[str]) -> int:
    """`cfohlr report ROOT --out docs/results.md`."""
    import argparse

    parser = argparse.ArgumentParser(
        prog="cfohlr report",
        description="Write the results report (markdown, plus an SVG of learning curves per "
                    "benchmark) of the shipped checkpoints under ROOT. Deterministic: rerunning "
                    "gives the same bytes.")
    parser.add_argument("root", help="folder of shipped checkpoints, e.g. checkpoints/")
    parser.add_argument("--out", default="docs/results.md", help="markdown file (default docs/results.md)")
    parser.add_argument("--figures", default=None,
                        help="folder for the SVGs (default: beside --out, e.g. docs/results/)")
    parser.add_argument("--smooth", type=int, default=5,
                        help="moving-average window of the learning curves, in iterations (default 5)")
    args = parser.parse_args(list(argv))
    if args.smooth < 1:
        print(f"cfohlr report: --smooth must be >= 1, got {args.smooth}", file=sys.stderr)
        return 2
    root = args.root.rstrip("/") or args.root
    command = f"cfohlr report {args.root} --out {args.out}"
    if args.figures:
        command += f" --figures {args.figures}"
    if args.smooth != 5:
        command += f" --smooth {args.smooth}"
    try:
        written = write_report(root, args.out, args.figures, args.smooth, command)
    except (ReportError, EvaluationError, ckpt_io.CheckpointError) as e:
        print(f"cfohlr report: {e}", file=sys.stderr)
        return 1
    for p in written:
        print(f"wrote {p}")
    return 0
