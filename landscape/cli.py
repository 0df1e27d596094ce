"""The ``landscape`` command line: one console script, one subcommand per job.

Every subcommand reports bad input as one line on stderr (``landscape <cmd>: error: ...``) and exits
with status 2, without a traceback; Ctrl-C exits with status 130.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings
from collections.abc import Callable, Sequence

__all__ = ["main"]

#: (module, function) of each subcommand; every package keeps its own beside its code.
_SUBCOMMANDS = [
    ("landscape.commands.study", "add_study"),
    ("landscape.commands.sweep", "add_sweep"),
    ("landscape.commands.train", "add_train"),
    ("landscape.commands.analyze", "add_analyze"),
    ("landscape.commands.watch", "add_watch"),
    ("landscape.commands.evaluate", "add_evaluate"),
    ("landscape.commands.compare", "add_compare"),
    ("landscape.commands.inspect", "add_inspect"),
    ("landscape.commands.inspect", "add_recover"),
    ("landscape.commands.simulate", "add_simulate"),
]


def input_errors() -> tuple[type[Exception], ...]:
    """Exceptions that mean "bad input" from the packages: reported in one line, exit 2."""
    from analysis.errors import AnalysisError
    from landscape.args import UsageError
    from telemetry.errors import RecordingError
    from telemetry.programs import ProgramError

    return (RecordingError, UsageError, AnalysisError, ProgramError)


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, Callable[[argparse.Namespace], int]]]:
    parser = argparse.ArgumentParser(
        prog="landscape",
        description="rl-landscape: train ADHDP on spacecraft attitude control, record every weight "
        "and TD value to MCAP and Rerun, and look at the loss landscapes.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    handlers = {}
    for module, function in _SUBCOMMANDS:
        handler = getattr(importlib.import_module(module), function)(sub)
        handlers[list(sub.choices)[-1]] = handler
    return parser, handlers


def _one_line_warning(command: str) -> Callable:
    """Warnings as a person reads them: one line, ``landscape CMD: warning: ...``, no source line."""

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        text = " ".join(str(message).split())
        print(f"landscape {command}: warning: {text}", file=sys.stderr if file is None else file)

    return show


def main(argv: Sequence[str] | None = None) -> int:
    parser, handlers = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warning(args.command)
            return handlers[args.command](args)
    except input_errors() as exc:
        print(f"landscape {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"landscape {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `landscape inspect RUN | head`: the reader left, nothing is wrong
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (so the interpreter's final flush stays quiet)
        return 0


if __name__ == "__main__":
    sys.exit(main())
