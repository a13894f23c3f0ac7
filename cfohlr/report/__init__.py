"""The results report of shipped checkpoints: `cfohlr report checkpoints/ --out docs/results.md`.

Scans the shipped checkpoint folders under a root (each written by `cfohlr ship`: meta.json,
config.json, eval.json, card.md, progress.csv, latent_scores.json), groups them by benchmark
(ML1 and smoke per task class) and variant, and writes one markdown file with, per benchmark:
what was trained (seeds, env steps, time), train / test success per rollout (mean over seeds with
a 95% t-interval from cfohlr.evaluate.aggregate when there are >= 2 seeds), success per task
class, the instruction ablation of gated variants (own against shuffled / constant instructions,
paired over goals), latent separation scores, learning curves (an SVG per benchmark beside the report), the
published anchors and an "honest reading" whose every sentence is computed from those numbers.
Checkpoints under ROOT/experiments/ (research levers, cfohlr.experimental) get their own section,
grouped and compared among themselves only.

The output is a pure function of the files read: sorted order, fixed float formatting, no
timestamps or absolute paths; rerunning gives byte-identical markdown and SVG files.

Modules: `collect` (finding and reading shipped checkpoints, grouping them into seeds of a
variant), `curves` (learning-curve data), `svg` (the hand-written line chart), `formatting`
(numbers as the report prints them), `instructions` (does the instruction matter),
`reading` (the honest reading's sentences), `markdown`
(the report text, and writing it).
"""

from cfohlr.report.collect import EXPERIMENTS_DIR, Group, ReportError, Shipped, group, scan
from cfohlr.report.curves import CURVE_METRIC, group_curve, mean_curve, smoothed
from cfohlr.report.formatting import fmt_interval
from cfohlr.report.markdown import build_report, write_report
from cfohlr.report.reading import honest_reading, setting_differences
from cfohlr.report.svg import curves_svg

__all__ = ["CURVE_METRIC", "EXPERIMENTS_DIR", "Group", "ReportError", "Shipped", "build_report",
           "curves_svg", "fmt_interval", "group", "group_curve", "honest_reading", "mean_curve",
           "scan", "setting_differences", "smoothed", "write_report"]
