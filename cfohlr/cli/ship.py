"""`cfohlr ship RUN --out checkpoints/NAME [options]`: a slim, evaluated, carded checkpoint."""

from __future__ import annotations

import argparse
import json
import sys

from cfohlr import checkpoint as ckpt_io
from cfohlr.evaluate import EVAL_FILE, EvaluationError
from cfohlr.ship import ShipError, ship
from cfohlr.tasks import TaskSelectionError


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cfohlr ship",
        description="Copy a trained run's checkpoint for shipping (without optim.pt and "
                    "vae_buffer.safetensors), check that it loads, evaluate it (eval.json), "
                    "score its task latents (latent_scores.json) and write its model card (card.md).")
    parser.add_argument("run", help="run folder (runs/NAME) or checkpoint folder")
    parser.add_argument("--out", required=True, help="the shipped folder, e.g. checkpoints/NAME")
    parser.add_argument("--goals", type=int, default=40,
                        help="evaluation goals per task class (default 40)")
    parser.add_argument("--split", default="test", choices=("train", "test", "both"),
                        help="evaluation split (default test)")
    parser.add_argument("--machine", default=None,
                        help="the training machine for the card (default: this machine, "
                             "from os.cpu_count(), platform and torch)")
    parser.add_argument("--latents", action=argparse.BooleanOptionalAction, default=True,
                        help="also compute latent separation scores (default on)")
    parser.add_argument("--latent-goals", type=int, default=5,
                        help="goals per task class for the latents (default 5)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def main(argv: list[str]) -> int:
    """Ship one run; prints the shipped folder's size and files; 0 done, 1 failed."""
    args = _parser().parse_args(list(argv))
    try:
        out = ship(args.run, args.out, goals=args.goals, split=args.split, machine=args.machine,
                   latents=args.latents, latent_goals=args.latent_goals, force=args.force,
                   progress=not args.quiet)
    except (ShipError, ckpt_io.CheckpointError, EvaluationError, TaskSelectionError) as e:
        print(f"cfohlr ship: {e}", file=sys.stderr)
        return 1
    for note in json.loads((out / EVAL_FILE).read_text()).get("notes", []):
        print(f"note: {note}", file=sys.stderr)
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"shipped {out} ({size / 1e6:.2f} MB): {', '.join(sorted(p.name for p in out.iterdir()))}")
    return 0
