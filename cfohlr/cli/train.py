"""`cfohlr train [--preset P] [--out RUN] [--resume] [Config fields...]`."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    """Train a preset (any Config field overridable, tyro syntax); 0 done, 1 failed, 2 bad usage,
    128 + N stopped by signal N after saving (130 SIGINT, 143 SIGTERM)."""
    from cfohlr import checkpoint as ckpt_io
    from cfohlr import run_lock
    from cfohlr.config import PRESETS

    def fail(message: str, status: int) -> int:
        print(f"cfohlr train: {message}", file=sys.stderr)
        return status

    parser = argparse.ArgumentParser(
        prog="cfohlr train", add_help=False,
        description="Train CFOHLR or an ablation. Any Config field can be set after these options "
                    "(--variant, --seed, --env.n-envs, --train.total-env-steps, --launch.device, ...).")
    parser.add_argument("--preset", default="ml10", choices=list(PRESETS),
                        help="named config to start from (default ml10)")
    parser.add_argument("--out", default=None, help="run folder (default runs/PRESET-VARIANT-sSEED)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its last checkpoint (its saved config "
                             "is the default; only train.* and launch.* may change)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("-h", "--help", action="store_true")
    known, rest = parser.parse_known_args(argv)
    # A folder another trainer holds is refused first, before the slow imports.
    if known.out is not None and (pid := run_lock.lock_holder(Path(known.out) / "checkpoint")):
        return fail(run_lock.in_use_message(known.out, pid), 1)

    from cfohlr.cli.config_args import ArgumentsError, parse_config
    from cfohlr.config import ConfigError, config_problems, preset
    from cfohlr.config_migration import ConfigFileError, read_config
    from cfohlr.distributed import RolloutWorkerError  # a failed rollout actor: one line
    from cfohlr.run_folder import CHECKPOINT_DIR, RunFolderError, check_run_folder
    from cfohlr.tasks.instructions import ALL_CLASSES
    from cfohlr.train import Trainer
    from cfohlr.train_loop import TrainError

    if known.help:
        parser.print_help()
        print("\nConfig fields:")
        parse_config(preset(known.preset), ["--help"], prog="cfohlr train")  # exits 0 (SystemExit)
        return 0
    default = preset(known.preset)
    if known.resume:
        if known.out is None:
            return fail("--resume needs --out RUN_FOLDER", 2)
        try:
            check_run_folder(known.out, resume=True)
        except RunFolderError as e:
            return fail(str(e), 2)
        # A save killed between its two renames is finished here, as load does.
        saved = ckpt_io.resolve(Path(known.out) / CHECKPOINT_DIR) / "config.json"
        if not saved.exists():
            return fail(f"nothing to resume in {known.out} (no {saved}); drop --resume to start a "
                        "new run", 2)
        try:
            default = read_config(saved.parent)
        except ConfigFileError as e:
            return fail(f"{saved} is not a readable config ({e}); the checkpoint is corrupt", 1)
    try:
        cfg = parse_config(default, rest, prog="cfohlr train")
    except ArgumentsError as e:  # a value tyro cannot parse: one line, like every bad value
        return fail(str(e), 2)
    # Every bad value is named before any env or model is built.
    problems = config_problems(cfg, ALL_CLASSES)
    if problems:
        for line in problems:
            print(f"cfohlr train: {line}", file=sys.stderr)
        return 2
    out = known.out or f"runs/{known.preset}-{cfg.variant}-s{cfg.seed}"
    trainer = None
    try:
        if cfg.variant == "million":
            from cfohlr.million_train import MillionTrainer

            trainer = MillionTrainer(cfg, out, resume=known.resume, quiet=known.quiet)
        else:
            trainer = Trainer(cfg, out, resume=known.resume, quiet=known.quiet)
        path = trainer.run()
    except (ConfigError, RunFolderError) as e:
        return fail(str(e), 2)
    except (ckpt_io.CheckpointError, run_lock.RunLockedError, TrainError, RolloutWorkerError) as e:
        return fail(str(e), 1)
    except KeyboardInterrupt:
        if trainer is None:
            return fail("interrupted while starting: nothing was trained or saved", 128 + signal.SIGINT)
        return fail("interrupted twice: stopped without saving this iteration; the last "
                    "checkpoint is kept (--resume continues from it)", 128 + signal.SIGINT)
    print(f"checkpoint: {path}")
    return 128 + trainer.stop_signal if trainer.stop_signal is not None else 0
