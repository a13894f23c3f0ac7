"""`cfohlr report ROOT --out docs/results.md`: the results report of shipped checkpoints."""

from __future__ import annotations

import argparse
import sys

from cfohlr import checkpoint as ckpt_io
from cfohlr.evaluate import EvaluationError
from cfohlr.report import ReportError, write_report


def _parser() -> argparse.ArgumentParser:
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
    return parser


def main(argv: list[str]) -> int:
    """Write the report and its SVGs, printing each path; 0 done, 1 failed, 2 bad --smooth."""
    args = _parser().parse_args(list(argv))
    if args.smooth < 1:
        print(f"cfohlr report: --smooth must be >= 1, got {args.smooth}", file=sys.stderr)
        return 2
    root = args.root.rstrip("/") or args.root
    # The command as the report quotes it: the arguments as given, defaults left out.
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
