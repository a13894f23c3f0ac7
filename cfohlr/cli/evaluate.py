"""`cfohlr evaluate CKPT... [options]`: zero-shot tables; each run stored as its own file in
the checkpoint's evals/ (never over its eval.json unless --out names it)."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from cfohlr import checkpoint as ckpt_io
from cfohlr.evaluate import (
    EVAL_FILE,
    INSTRUCTION_ABLATIONS,
    SPLIT_CHOICES,
    EvaluationError,
    aggregate,
    describe_evaluation,
    evaluate_checkpoint,
    format_table,
    group_reports,
    instruction_lines,
    merge_evaluations,
    read_eval,
    store_evaluation,
    write_eval,
)
from cfohlr.ship import CARD_FILE, refresh_card
from cfohlr.tasks import TaskSelectionError


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cfohlr evaluate",
        description="Zero-shot evaluation: success and return per task class and rollout. "
                    "Stores each run as its own file evals/<splits>-<goals>g-<seeds>s-<policy>-"
                    "<time>.json beside the checkpoint (a checkpoint's eval.json, what its card "
                    "shows, is written only when it has none) and prints a table; several "
                    "checkpoints of one variant (training seeds) get mean and 95%% t-interval.")
    parser.add_argument("checkpoints", nargs="+", help="checkpoint or run folders")
    parser.add_argument("--split", default="test", choices=SPLIT_CHOICES)
    parser.add_argument("--goals", type=int, default=40,
                        help="goals (instances) per task class, the first N (default 40)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0],
                        help="evaluation seeds (policy noise with --stochastic; default 0)")
    parser.add_argument("--stochastic", action="store_true",
                        help="sample actions (default: the mean action)")
    parser.add_argument("--classes", nargs="+", default=None, help="only these task classes")
    parser.add_argument("--horizon", type=int, default=None,
                        help="steps per rollout (default: the checkpoint's, 500 for Meta-World)")
    parser.add_argument("--n-envs", type=int, default=None, help="envs stepped together")
    parser.add_argument("--n-workers", type=int, default=None, help="sampler worker processes")
    parser.add_argument("--benchmark", default=None,
                        help="refuse checkpoints not trained on this benchmark")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--instructions", nargs="+", default=[], choices=INSTRUCTION_ABLATIONS,
                        help="also evaluate with other instructions for the expert gate: "
                             "shuffled (each class reads another class's) and/or constant (one "
                             "text for all); reported beside the own instructions")
    parser.add_argument("--iqm", action="store_true",
                        help="also report the IQM with 95%% bootstrap intervals")
    parser.add_argument("--summary", default=None, help="also write the across-run summary JSON")
    parser.add_argument("--out", default=None,
                        help="write the evaluation to this file instead of evals/ (one "
                             "checkpoint only; naming the checkpoint's eval.json replaces it)")
    parser.add_argument("--merge", action="store_true",
                        help="add this run's splits to the checkpoint's eval.json (or --out's "
                             "file) instead of leaving it as it is: same goals, seeds, policy "
                             "and horizon; a split evaluated again replaces its numbers. The "
                             "run is stored in evals/ as well")
    parser.add_argument("--no-write", action="store_true", help="write no evaluation file")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _write(report: dict, out: str | None, merge: bool = False) -> None:
    """Store the run (evals/, or --out; with merge, evals/ and its splits added to eval.json or
    --out) and say where, and what it measured."""
    folder = Path(report["checkpoint"]["path"])
    if merge:
        target = Path(out) if out is not None else folder / EVAL_FILE
        # Merge first: a refused merge (other settings) must not leave a new eval.json behind.
        merged = merge_evaluations(read_eval(target), report) if target.exists() else report
        lines = [f"{store_evaluation(folder, report)} ({describe_evaluation(report)})",
                 f"{write_eval(target, merged)} ({describe_evaluation(merged)})"]
        if target == folder / EVAL_FILE and (folder / CARD_FILE).exists():
            lines.append(str(refresh_card(folder)))  # a shipped checkpoint: its card shows both
        for line in lines:
            print(f"wrote {line}", file=sys.stderr)
        return
    if out is not None:
        written = [write_eval(out, report)]
    else:
        had_own = (folder / EVAL_FILE).exists()
        written = [store_evaluation(folder, report)]
        if not had_own:
            written.append(folder / EVAL_FILE)  # the checkpoint had none: its card shows this
    for file in written:
        print(f"wrote {file} ({describe_evaluation(report)})", file=sys.stderr)


def main(argv: list[str]) -> int:
    """Evaluate each checkpoint, print one table per (benchmark, variant); 0 done, 1 failed."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.out is not None and (args.no_write or len(args.checkpoints) != 1):
        parser.error("--out takes one checkpoint and no --no-write")
    if args.merge and args.no_write:
        parser.error("--merge writes into eval.json: drop --no-write")
    command = "cfohlr evaluate " + " ".join(shlex.quote(a) for a in argv)
    reports = []
    try:
        for path in args.checkpoints:
            report = evaluate_checkpoint(
                path, split=args.split, goals=args.goals, seeds=args.seeds,
                deterministic=not args.stochastic, classes=args.classes, horizon=args.horizon,
                n_envs=args.n_envs, n_workers=args.n_workers, benchmark=args.benchmark,
                device=args.device, progress=not args.quiet, write=False,
                command=command, instructions=args.instructions)
            for note in report["notes"]:
                print(f"note: {note}", file=sys.stderr)
            if not args.no_write:
                _write(report, args.out, args.merge)
            reports.append(report)
        summaries = []
        for group in group_reports(reports).values():
            summary = aggregate(group, with_iqm=args.iqm)
            summaries.append(summary)
            print(format_table(summary))
            if args.iqm:
                print(format_table(summary, iqm=True))
            print()
        for line in instruction_lines(reports):
            print(line)
    except (EvaluationError, ckpt_io.CheckpointError, TaskSelectionError) as e:
        print(f"cfohlr evaluate: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # --out in a missing or read-only folder
        print(f"cfohlr evaluate: cannot write {e.filename}: {e.strerror}", file=sys.stderr)
        return 1
    if args.summary:
        Path(args.summary).write_text(json.dumps(summaries[0] if len(summaries) == 1 else summaries,
                                                 indent=1))
    return 0
