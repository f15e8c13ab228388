"""Build an argparse parser from a dataclass: each field is an option with type, default, help.

Field metadata: ``help`` (required; state units), optional ``choices``; ``min`` (counts: the
smallest value allowed, checked by :func:`check_minimums`); ``cli=False`` keeps a field off the
command line (it keeps its default). Underscores become dashes (``r_star`` -> ``--r-star``).
``bool`` fields become ``--flag`` switches.

Errors: :class:`Parser` and :func:`run_cli` print one line on stderr and return exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, NoReturn, TypeVar

from unicycle_env.scenarios.registry import parse_assignments

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

_T = TypeVar("_T", bound="DataclassInstance")

__all__ = ["Parser", "make_parser", "add_dataclass_options", "parse_into", "parse_assignments",
           "check_minimums", "check_count", "run_cli", "MAX_DURATION", "INTERRUPTED"]


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``PROG: error: MESSAGE`` on stderr, exit status 2."""

    def error(self, message: str) -> NoReturn:
        """Print ``PROG: error: MESSAGE`` on stderr and exit with status 2."""
        sys.stderr.write(f"{self.prog}: error: {message} (see {self.prog} --help)\n")
        sys.exit(2)


def make_parser(prog: str, doc: str | None) -> Parser:
    """The parser of one ``unicycle`` command, its module docstring as the description."""
    return Parser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)


def _base_type(tp):
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    return args[0] if args else tp


def add_dataclass_options(parser: argparse.ArgumentParser,
                          cls: type[DataclassInstance]) -> argparse.ArgumentParser:
    """Add one option per dataclass field of ``cls`` to ``parser``."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.metadata.get("cli", True) is False:
            continue
        flag = "--" + f.name.replace("_", "-")
        tp = _base_type(hints[f.name])
        help_text = f.metadata.get("help", "")
        default = f.default if f.default is not dataclasses.MISSING else None
        if tp is bool:
            parser.add_argument(flag, dest=f.name, action="store_true", default=default,
                                help=help_text)
            continue
        shown = "" if default in (None, "") else f" (default: {default})"
        parser.add_argument(flag, dest=f.name, type=tp, default=default,
                            choices=f.metadata.get("choices"), help=help_text + shown,
                            metavar=f.metadata.get("metavar"))
    return parser


def parse_into(cls: type[_T], parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> _T:
    """Parse ``argv`` and return an instance of ``cls``."""
    ns = parser.parse_args(argv)
    return cls(**{f.name: getattr(ns, f.name) for f in dataclasses.fields(cls)
                  if hasattr(ns, f.name)})


MAX_DURATION = 86_400.0
"""Longest episode a CLI accepts [s] (a day of simulated time; 4.3 M control periods at 50 Hz)."""


def check_count(flag: str, value: float | None, minimum: int = 1) -> None:
    """``ValueError`` unless the count ``value`` of option ``flag`` is at least ``minimum``
    (``None``, an unset option, passes)."""
    if value is not None and value < minimum:
        raise ValueError(f"{flag} must be >= {minimum}, got {value}")


COUNT_MAX = 10**9
"""Largest value of a count option (episodes, steps, batch, ...) unless its metadata gives
``max``: beyond it a request is a typo, not a study (1e9 episodes of Example 1 take years on
one machine)."""


def check_minimums(args: DataclassInstance) -> None:
    """Check every count field of the dataclass instance ``args`` (metadata ``min``): at least
    ``min`` and at most ``max`` (default :data:`COUNT_MAX`)."""
    for f in dataclasses.fields(args):
        if "min" in f.metadata:
            flag, value = "--" + f.name.replace("_", "-"), getattr(args, f.name)
            check_count(flag, value, f.metadata["min"])
            top = f.metadata.get("max", COUNT_MAX)
            if value is not None and value > top:
                raise ValueError(f"{flag} must be <= {top:.3g}, got {value}")


INTERRUPTED = 130
"""The exit status of a command stopped by Ctrl-C (128 + SIGINT, the shell's convention)."""


def run_cli(fn: Callable[[], int]) -> int:
    """Run ``fn``; a ``ValueError`` or an ``OSError`` (the filesystem refused something)
    becomes one line on stderr and exit status 2, Ctrl-C one line and :data:`INTERRUPTED`
    (what was finished is in the command's checkpoint: the same command resumes)."""
    try:
        return fn()
    except KeyboardInterrupt:
        print("interrupted: the finished work is in the checkpoint (eval, compare, certify, "
              "reproduce, train, sweep); the same command resumes from it", file=sys.stderr)
        return INTERRUPTED
    except ValueError as exc:
        message = str(exc)
    except OSError as exc:
        name = f"{exc.filename}: " if exc.filename else ""
        message = f"{name}{exc.strerror or exc}"
    print("error: " + " ".join(message.split()), file=sys.stderr)
    return 2
