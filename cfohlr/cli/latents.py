"""`cfohlr latents CKPT [options]`: collect task latents (cached), print separation scores,
optionally write the holistic and local 2-D views."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from cfohlr import checkpoint as ckpt_io
from cfohlr.analysis import figures
from cfohlr.analysis.export import export_figures
from cfohlr.analysis.latents import (
    STEP_CHOICES,
    SeparationScores,
    collect_latents,
    latent_scores,
    store_default_view,
)
from cfohlr.tasks import TaskSelectionError


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cfohlr latents",
        description="Collect task latents z_t (posterior means) along meta-episodes, cached in "
                    "CKPT/cache/; print silhouette scores by category and by instance; "
                    "optionally write 2-D views.")
    parser.add_argument("checkpoint")
    parser.add_argument("--split", default=None, choices=("train", "test"),
                        help="split of --classes (default train) or of --tasks (default both)")
    parser.add_argument("--tasks", nargs="+", default=None,
                        help="task ids (push-v3/3); default: --goals instances of --classes")
    parser.add_argument("--classes", nargs="+", default=None)
    parser.add_argument("--goals", type=int, default=5, help="instances per class (default 5)")
    parser.add_argument("--horizon", type=int, default=None)
    parser.add_argument("--stochastic", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", default="all", choices=STEP_CHOICES)
    parser.add_argument("--stride", type=int, default=10, help="every N-th step (--steps all)")
    parser.add_argument("--method", default="tsne", choices=("tsne", "pca"))
    parser.add_argument("--out", default=None, help="folder for the figures (holistic, local)")
    parser.add_argument("--category", default=None, help="category of the local view")
    parser.add_argument("--no-cache", action="store_true")
    parser.add_argument("--json", action="store_true", help="print the scores as JSON")
    parser.add_argument("--ship-view", action="store_true",
                        help="collect the workbench Latent space page's first view (train, 3 "
                             "per class, mean action, seed 0) into CKPT/views/, which a shipped "
                             "checkpoint carries in git (cfohlr ship does it too); other "
                             "options are ignored")
    return parser


def _print_scores(scores: SeparationScores, n_episodes: int, steps: str, stride: int) -> None:
    def fmt(v: float) -> str:
        return f"{v:+.3f}" if np.isfinite(v) else "n/a (fewer than 2 labels)"

    print(f"{n_episodes} meta-episodes, {scores.n_points} points (steps={steps}, stride={stride})")
    print(f"silhouette by category            {fmt(scores.category)}")
    print(f"silhouette by instance (mean)     {fmt(scores.instance_mean)}")
    for c, v in scores.instance.items():
        print(f"  {c:<30} {fmt(v)}")


def main(argv: list[str]) -> int:
    """Collect, score and optionally draw a checkpoint's latents; 0 done, 1 failed."""
    args = _parser().parse_args(argv)
    if args.ship_view:
        try:
            ck = ckpt_io.load(args.checkpoint, device="cpu")
            print(f"wrote {store_default_view(ck, progress=True)}")
        except (TaskSelectionError, ckpt_io.CheckpointError, ValueError) as e:
            print(f"cfohlr latents: {e}", file=sys.stderr)
            return 1
        return 0
    try:
        lat = collect_latents(args.checkpoint, args.tasks, split=args.split, classes=args.classes,
                              goals=args.goals, deterministic=not args.stochastic,
                              horizon=args.horizon, seed=args.seed, cache=not args.no_cache,
                              progress=True)
        scores = latent_scores(lat, args.steps, args.stride)
    except (TaskSelectionError, ckpt_io.CheckpointError, ValueError) as e:
        print(f"cfohlr latents: {e}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(scores.to_dict(), indent=1))
    else:
        _print_scores(scores, len(lat.task_ids), args.steps, args.stride)
    if args.out:
        cat = args.category or lat.categories[0]
        figs = {"latents_holistic": figures.latent_holistic_figure(lat, args.method, args.steps,
                                                                   args.stride),
                "latents_local": figures.latent_local_figure(lat, cat, args.method, args.steps,
                                                             args.stride)}
        for line in export_figures(figs, args.out).describe():
            print(line)
    return 0
