"""`cfohlr sweep --variants V... --seeds S... --preset P --budget N [--out runs/] [-- Config fields]`."""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import time

# Set by the sweep for each trial; given after `--` they would fight it.
_OWN_FIELDS = ("--variant", "--seed", "--train.total-env-steps", "--train.total_env_steps", "--out",
               "--resume", "--preset")


def _parser() -> argparse.ArgumentParser:
    from cfohlr.config import PRESETS, VARIANTS

    parser = argparse.ArgumentParser(
        prog="cfohlr sweep",
        description="Train every (variant, seed) of a grid on Ray, one trial each, into "
                    "OUT/PRESET-VARIANT-sSEED/ (the folders `cfohlr train` writes; ship and report "
                    "read them). Rerunning it keeps finished trials and resumes the others from "
                    "their checkpoints. SIGTERM or Ctrl-C: every running trial saves and stops. "
                    "Config fields for every trial go after `--` (e.g. -- --env.n-envs 8). "
                    "RAY_ADDRESS set: runs on that cluster; else on a Ray of this machine alone.",
        epilog="docs/distributed.md: clusters, resources, the paper-scale plan")
    parser.add_argument("--variants", nargs="+", required=True, choices=VARIANTS, metavar="VARIANT",
                        help=f"variants to train ({', '.join(VARIANTS)})")
    parser.add_argument("--seeds", nargs="+", type=int, required=True, help="training seeds")
    parser.add_argument("--preset", default="ml10", choices=list(PRESETS),
                        help="named config of every trial (default ml10)")
    parser.add_argument("--budget", type=int, required=True, help="env steps per trial")
    parser.add_argument("--out", default="runs", help="folder of the run folders (default runs/)")
    parser.add_argument("--cpus-per-trial", type=int, default=None,
                        help="CPUs Ray reserves per trial (default: the preset's launch.n_workers, "
                             "at least 1); also the trainer's update threads")
    parser.add_argument("--gpus-per-trial", type=float, default=0.0,
                        help="GPUs per trial, fractions allowed (default 0; add -- --launch.device cuda)")
    parser.add_argument("--poll", type=float, default=2.0, help="seconds between progress updates")
    return parser


def main(argv: list[str]) -> int:
    """Run the sweep; 0 every trial done, 1 a trial failed or the sweep could not run, 2 bad
    usage, 128 + N stopped by signal N (the trials saved; rerun to resume)."""
    argv = list(argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    args = _parser().parse_args(argv[:argv.index("--")] if "--" in argv else argv)

    def fail(message: str, status: int) -> int:
        print(f"cfohlr sweep: {message}", file=sys.stderr)
        return status

    clash = [a for a in extra if a.split("=")[0] in _OWN_FIELDS]
    if clash:
        return fail(f"{', '.join(clash)} after `--`: the sweep sets it per trial (use --variants, "
                    "--seeds, --budget, --preset, --out)", 2)
    from cfohlr.cli.config_args import ArgumentsError, parse_config
    from cfohlr.config import ConfigError, config_problems, preset
    from cfohlr.sweep import SweepError, default_cpus, environment_note, plan, run_sweep
    from cfohlr.tasks.instructions import ALL_CLASSES

    # Every trial's config is checked here, before Ray or any trainer starts.
    for variant in args.variants:
        try:
            cfg = parse_config(dataclasses.replace(preset(args.preset), variant=variant), extra,
                               prog="cfohlr sweep ... --")
        except ArgumentsError as e:
            return fail(str(e), 2)
        problems = config_problems(cfg, ALL_CLASSES)
        if problems:
            for line in problems:
                print(f"cfohlr sweep: {line}", file=sys.stderr)
            return 2
    cpus = args.cpus_per_trial if args.cpus_per_trial is not None else default_cpus(args.preset)
    try:
        trials = plan(args.preset, args.variants, args.seeds, args.out)
    except SweepError as e:
        return fail(str(e), 2)
    print(f"sweep: {len(trials)} trials of {args.preset} to {args.budget} env steps each, "
          f"{cpus} CPUs and {args.gpus_per_trial:g} GPUs per trial, {environment_note()}", flush=True)
    tty = sys.stdout.isatty()
    drawn = {"lines": 0, "status": None, "at": 0.0}

    def show(table: str, status: dict[str, str]) -> None:
        if tty:  # redraw in place
            sys.stdout.write(f"\x1b[{drawn['lines']}F\x1b[J" if drawn["lines"] else "")
            print(table, flush=True)
            drawn["lines"] = table.count("\n") + 1
        elif status != drawn["status"] or time.monotonic() - drawn["at"] > 60:
            print(table + "\n", flush=True)  # a log: on every status change, else once a minute
            drawn["status"], drawn["at"] = status, time.monotonic()

    try:
        result = run_sweep(trials, args.budget, cpus_per_trial=cpus, gpus_per_trial=args.gpus_per_trial,
                           extra=extra, poll_s=args.poll, show=show)
    except (SweepError, ConfigError) as e:
        return fail(str(e), 2)
    except KeyboardInterrupt:
        return fail("stopped at once (second signal): the trials save on their way out; rerun the "
                    "same command to resume them", 128 + signal.SIGINT)
    failed = [f"{n}: {s}" for n, s in result.status.items() if s.startswith("failed")]
    for line in failed:
        print(f"cfohlr sweep: {line}", file=sys.stderr)
    if result.stop_signal is not None:
        print(f"stopped by {signal.Signals(result.stop_signal).name}: rerun the same command to resume "
              "the unfinished trials", file=sys.stderr)
        return 128 + result.stop_signal
    return 1 if failed else 0
