"""`cfohlr export-figures CKPT --out DIR`: the paper's figure set of a checkpoint as files."""

from __future__ import annotations

import argparse
import sys

from cfohlr import checkpoint as ckpt_io
from cfohlr.analysis.export import FORMATS
from cfohlr.analysis.figure_set import collect_figure_set, write_figure_set
from cfohlr.tasks import TaskSelectionError


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cfohlr export-figures",
        description="Write the paper's figure set for a checkpoint as PNG, SVG and PDF "
                    "(self-contained HTML where no Chromium exists).")
    parser.add_argument("checkpoint", help="checkpoint or run folder")
    parser.add_argument("--out", required=True, help="folder for the figures")
    parser.add_argument("--formats", nargs="+", default=list(FORMATS), choices=FORMATS)
    parser.add_argument("--no-latents", action="store_true", help="skip the latent views")
    parser.add_argument("--latent-goals", type=int, default=3, help="instances per class")
    parser.add_argument("--latent-split", default="train", choices=("train", "test"))
    parser.add_argument("--method", default="tsne", choices=("tsne", "pca"))
    parser.add_argument("--horizon", type=int, default=None,
                        help="rollout length of the collected episodes (default: checkpoint's)")
    parser.add_argument("--task", default=None, help="task of the recorded episode")
    parser.add_argument("--html", action="store_true", help="also write interactive HTML")
    return parser


def main(argv: list[str]) -> int:
    """Collect and write the figure set, printing each file; 0 done, 1 failed."""
    args = _parser().parse_args(argv)
    try:
        fset = collect_figure_set(args.checkpoint, latents=not args.no_latents,
                                  latent_goals=args.latent_goals, latent_split=args.latent_split,
                                  method=args.method, horizon=args.horizon,
                                  episode_task=args.task)
        result = write_figure_set(fset, args.out, args.formats, html=args.html)
    except (ckpt_io.CheckpointError, TaskSelectionError, ValueError) as e:
        print(f"cfohlr export-figures: {e}", file=sys.stderr)
        return 1
    for line in result.describe():
        print(line)
    return 0
