"""Command line: `cfohlr train | info | evaluate | latents | export-figures | ship | report | sweep`.

Each command's argument parsing lives in its own module here (cfohlr.cli.train, ...; the module
is named after the command, `-` as `_`), with a `main(argv) -> exit status`; this package only
dispatches, importing a command's module when it runs, so `cfohlr --help` loads nothing heavy.
`config_args` (no command) parses the Config fields of train and sweep with tyro and turns a
value tyro cannot parse into the same one-line error, exit 2, as every other bad value.
The library modules (cfohlr.evaluate, cfohlr.ship, cfohlr.report, cfohlr.analysis) parse no
arguments.
"""

from __future__ import annotations

import importlib
import os
import signal
import sys

HELP = """usage: cfohlr COMMAND [...]

commands:
  train           train a variant on a benchmark preset (cfohlr train --help)
  info            describe a checkpoint, or a variant's parameter counts (cfohlr info --help)
  evaluate        zero-shot success and return per task and rollout; writes eval.json
  latents         collect task latents z_t, print separation scores, draw 2-D views
  export-figures  write the paper's figure set (PNG, SVG, PDF) for a checkpoint
  ship            copy a run's checkpoint for shipping, evaluate it, write its model card
  report          the results report (markdown + learning curves) of shipped checkpoints
  sweep           train a variant x seed grid on Ray, resumable (cfohlr sweep --help)
"""

COMMANDS = ("train", "info", "evaluate", "latents", "export-figures", "ship", "report", "sweep")


def main(argv: list[str] | None = None) -> int:
    """Run `cfohlr COMMAND ARGS...` (argv without the program name; default sys.argv[1:]);
    returns the exit status: 0 done, 1 failed (one line on stderr), 2 bad usage, 128 + N
    stopped by signal N (130 Ctrl-C, 143 SIGTERM; 141 when the reader of stdout went away)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(HELP)
        return 0
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"cfohlr: unknown command {command!r}\n\n{HELP}", file=sys.stderr)
        return 2
    try:
        module = importlib.import_module(f"cfohlr.cli.{command.replace('-', '_')}")
        status = module.main(rest)
        sys.stdout.flush()  # a closed pipe shows here, inside the try, not at interpreter exit
        return status
    except BrokenPipeError:
        # `cfohlr info X | head`: the reader left. Quiet, like other Unix tools; stdout goes to
        # /dev/null so the interpreter's final flush does not complain either.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except KeyboardInterrupt:
        print(f"cfohlr {command}: interrupted", file=sys.stderr)
        return 128 + signal.SIGINT


if __name__ == "__main__":
    raise SystemExit(main())
