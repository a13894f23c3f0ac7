"""`cfohlr train [--preset P] [--out RUN] [--resume] [Config fields...]`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    """Train a preset (any Config field overridable, tyro syntax); 0 done, 1 failed, 2 bad usage."""
    import tyro

    from cfohlr import checkpoint as ckpt_io
    from cfohlr.config import PRESETS, Config, from_dict, preset
    from cfohlr.train import CHECKPOINT_DIR, train

    parser = argparse.ArgumentParser(
        prog="cfohlr train", add_help=False,
        description="Train CFOHLR or an ablation. Any Config field can be set after these options "
                    "(--variant, --seed, --device, --env.n-envs, --train.total-env-steps, ...).")
    parser.add_argument("--preset", default="ml10", choices=list(PRESETS),
                        help="named config to start from (default ml10)")
    parser.add_argument("--out", default=None, help="run folder (default runs/PRESET-VARIANT-sSEED)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its last checkpoint (its saved config "
                             "is the default; only train.* and --device may change)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("-h", "--help", action="store_true")
    known, rest = parser.parse_known_args(argv)
    if known.help:
        parser.print_help()
        print("\nConfig fields:")
        tyro.cli(Config, default=preset(known.preset), args=["--help"], prog="cfohlr train")
        return 0
    default = preset(known.preset)
    if known.resume:
        if known.out is None:
            print("cfohlr train: --resume needs --out RUN_FOLDER", file=sys.stderr)
            return 2
        saved = Path(known.out) / CHECKPOINT_DIR / "config.json"
        if not saved.exists():
            print(f"cfohlr train: nothing to resume in {known.out} (no {saved}); "
                  "drop --resume to start a new run", file=sys.stderr)
            return 2
        default = from_dict(ckpt_io.upgrade_config(json.loads(saved.read_text())))
    cfg = tyro.cli(Config, default=default, args=rest, prog="cfohlr train")
    out = known.out or f"runs/{known.preset}-{cfg.variant}-s{cfg.seed}"
    try:
        path = train(cfg, out, resume=known.resume, quiet=known.quiet)
    except ckpt_io.CheckpointError as e:
        print(f"cfohlr train: {e}", file=sys.stderr)
        return 1
    print(f"checkpoint: {path}")
    return 0
