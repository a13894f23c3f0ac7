"""Config fields from the command line (`--section.field VALUE`, tyro), a bad one as one line.

tyro reports a parse failure as a box of a dozen lines on stderr and exits 2; the commands report
every other bad value as one line (`cfohlr train: what: why`) with exit 2. parse_config gives
tyro's failures the same shape: ArgumentsError with one line, which the command prints and turns
into exit 2. `--help` still goes through tyro (its help text, exit 0).

The line is written from tyro's parse-error hook (tyro._errors, which tyro marks private and
unstable): where the hook is missing (tyro < 1.0), cannot be read, or reports a kind of failure
this module does not know, tyro's own box is caught instead and condensed to its first sentence.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import io
import re
import sys
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cfohlr.config import Config


class ArgumentsError(ValueError):
    """A Config field on the command line that tyro could not parse; the message is one line."""


class _Reported(Exception):
    """Raised from tyro's hook to leave tyro before it prints its box, carrying our line."""


_BOX_CHARS = "│╭╮╰╯─"
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def config_flags(config: Any, prefix: str = "--") -> list[str]:
    """Every `--section.field` flag of a Config (or of any nested dataclass instance), spelled as
    tyro spells them (dashes; bools also as `--section.no-field`)."""
    flags: list[str] = []
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        name = prefix + field.name.replace("_", "-")
        if dataclasses.is_dataclass(value):
            flags += config_flags(value, name + ".")
        else:
            flags.append(name)
            if isinstance(value, bool):
                head, _, last = name.rpartition(".")
                flags.append(f"{head}.no-{last}" if head else f"--no-{last.removeprefix('--')}")
    return flags


def _flag(argument: Any) -> str:
    return str(argument.lowered.name_or_flags[0])


def _suggestion(tokens: Sequence[str], flags: Sequence[str]) -> str:
    for token in tokens:
        if token.startswith("--"):
            close = difflib.get_close_matches(token.split("=", 1)[0], flags, n=1, cutoff=0.6)
            if close:
                return f" (did you mean {close[0]}?)"
        elif token.lower() in ("true", "false", "yes", "no", "1", "0"):
            # `--ppo.anneal-lr true`: tyro's bools are flags without a value.
            return " (a bool field takes no value: --section.field or --section.no-field)"
    return ""


def describe_parse_error(event: Any, flags: Sequence[str]) -> str | None:
    """One line for a tyro parse-error event, or None for a kind this module does not know
    (tyro's box is condensed then). flags: the valid flags, for a did-you-mean."""
    from tyro import _errors as tyro_errors

    if isinstance(event, tyro_errors.InstantiationFailure):
        if event.argument is None:
            return str(event.message)
        metavar = event.argument.lowered.metavar
        return f"{_flag(event.argument)}: {event.message}" + (f" (expects {metavar})" if metavar else "")
    if isinstance(event, tyro_errors.InvalidChoice):
        return (f"{_flag(event.argument)}: {event.value!r} is not one of "
                f"{', '.join(map(str, event.choices))}")
    if isinstance(event, tyro_errors.BadValue):
        if event.reason == "fixed":
            return f"{_flag(event.argument)}: takes no value (got {event.offending_value!r})"
        metavar = event.argument.lowered.metavar
        return f"{_flag(event.argument)}: needs a value" + (f" ({metavar})" if metavar else "")
    if isinstance(event, tyro_errors.UnrecognizedArgs):
        tokens = list(event.tokens)
        noun = "argument" if len(tokens) == 1 else "arguments"
        return f"unrecognized {noun} {' '.join(tokens)}{_suggestion(tokens, flags)}"
    return None


def condense_box(text: str) -> str:
    """The first sentence block of an error box tyro printed, as one line (tyro's wrapping
    undone); a fallback for failures the hook did not describe.

    tyro draws the box in UTF-8 (title in the top border) or, where stdout is not UTF-8, as
    plain lines (title, a rule of dashes, the message, ...); blocks are split at the rules.
    """
    blocks: list[list[str]] = [[]]
    titled_border = False
    for raw in _ANSI.sub("", text).splitlines():
        stripped = raw.strip()
        if stripped.startswith(("╭", "╰")):  # the borders; the top one holds only the title
            titled_border = True
            continue
        inner = stripped.strip("│").strip()
        if inner and set(inner) <= set(_BOX_CHARS + "-"):  # a rule between blocks
            blocks.append([])
        elif inner:
            blocks[-1].append(inner)
    blocks = [b for b in blocks if b]
    if not titled_border and len(blocks) > 1:
        blocks = blocks[1:]  # the plain box's first block is its title
    message = " ".join(" ".join(blocks[0]).split()) if blocks else ""
    return message or "could not parse the arguments (--help lists them)"


@contextlib.contextmanager
def _hook(flags: Sequence[str]) -> Iterator[None]:
    try:
        from tyro import _errors as tyro_errors

        register = tyro_errors.on_parse_error
    except (ImportError, AttributeError):  # an older tyro: its box is condensed instead
        yield
        return

    def hook(event: Any) -> None:
        try:
            line = describe_parse_error(event, flags)
        except AttributeError:  # the private event payload changed shape: use tyro's own text
            line = None
        if line is not None:
            raise _Reported(line)

    with register(hook):
        yield


def parse_config(default: Config, args: Sequence[str], prog: str) -> Config:
    """Config `default` with the fields given in args (`--section.field VALUE`, tyro syntax; the
    launch fields' old flags, `--device` or `--env.n-workers`, are aliases of `--launch.*`).

    A value tyro cannot parse raises ArgumentsError with one line (`--env.n-envs: invalid
    literal for int() with base 10: 'abc' (expects INT)`); `--help` prints the fields and exits
    0 (SystemExit) as before. Values that parse but are out of range are config_problems' job.
    """
    import tyro

    from cfohlr.config import Config
    from cfohlr.config_migration import upgrade_flags

    args = upgrade_flags(args)
    captured = io.StringIO()
    try:
        # tyro writes its box to stderr; kept here so only our line reaches the user.
        with contextlib.redirect_stderr(captured), _hook(config_flags(default)):
            cfg = tyro.cli(Config, default=default, args=list(args), prog=prog)
    except _Reported as reported:
        raise ArgumentsError(str(reported)) from None
    except SystemExit as exit_:
        if exit_.code in (0, None):  # --help: its text went to stdout
            sys.stderr.write(captured.getvalue())
            raise
        raise ArgumentsError(condense_box(captured.getvalue())) from None
    sys.stderr.write(captured.getvalue())  # warnings tyro or the config printed on the way
    return cfg
