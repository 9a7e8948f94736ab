"""What every realissim command line shares: ``--version``, ``-v`` after a subcommand too,
a description and the defaults in every ``--help``, and one set of exit codes.

Each entry point ends its parser with ``return add_common(p)``; the codes are documented in
the README ("Exit codes").
"""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Callable
from importlib import metadata

EXIT_OK = 0  # done, or a daemon/follower stopped by Ctrl-C or SIGTERM (its normal stop)
EXIT_FAILURE = 1  # a runtime failure: no router within --wait, a robot error, an episode failed
EXIT_USAGE = 2  # a bad option or configuration (argparse's own code): nothing was started
EXIT_REFUSED = 3  # refused to start: another twind of that name, robot far from the twin, ...
EXIT_INTERRUPTED = 130  # a one-shot command cut short by Ctrl-C (128 + SIGINT)

_NO_DEFAULT = (None, False, argparse.SUPPRESS)


def _shows_default(default) -> bool:
    return not any(default is x for x in _NO_DEFAULT)  # `is`: 0 and 0.0 are real defaults


def version() -> str:
    """The installed realissim version (``unknown`` when run from a bare source tree)."""
    try:
        return metadata.version("realissim")
    except metadata.PackageNotFoundError:
        return "unknown"


class _Defaults:
    """Appends ``(default: X)`` to an option's help unless it states its default already."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (not _shows_default(action.default) or "default" in text.lower() or action.nargs == 0
                or not (action.option_strings or action.nargs in ("?", "*"))):
            return text
        if isinstance(action.default, list | tuple):
            if not action.default:  # an empty list is "none given", not a value to show
                return text
            return f"{text} (default: {' '.join(str(v) for v in action.default)})".lstrip()
        return f"{text} (default: %(default)s)".lstrip()


def _with_defaults(cls: type) -> type:
    if issubclass(cls, _Defaults):
        return cls
    return type(f"Defaults{cls.__name__}", (_Defaults, cls), {})


def _subparsers(parser: argparse.ArgumentParser):
    # argparse keeps subcommands (and their one-line help) only in private fields
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                yield name, sub, helps.get(name)


def add_common(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Give ``parser`` and its subcommands the shared options and help layout; returns it."""
    if "--version" not in parser._option_string_actions:
        parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    _prepare(parser, verbose="-v" in parser._option_string_actions)
    return parser


def _prepare(parser: argparse.ArgumentParser, verbose: bool) -> None:
    parser.formatter_class = _with_defaults(parser.formatter_class)
    for action in parser._actions:
        if action.help is None and "--verbose" in action.option_strings:
            action.help = "more log output"
        elif action.help is None and action.option_strings and action.nargs != 0 \
                and _shows_default(action.default):
            action.help = "(default: %(default)s)"  # argparse shows no line for help=None
    for name, sub, text in _subparsers(parser):
        if not sub.description:
            sub.description = text or f"{parser.prog} {name}"
        if not sub.add_help:  # it forwards its arguments to another program (twind demo)
            continue
        if verbose and "-v" not in sub._option_string_actions:
            # SUPPRESS: `twind -v serve` keeps the top level's value unless -v follows serve
            sub.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                             help="log debug messages")
        _prepare(sub, verbose)


def entry(main: Callable[..., int]) -> Callable[..., int]:
    """Decorates a console script's ``main``: Ctrl-C outside its own handling exits 130 quietly."""

    @functools.wraps(main)
    def wrapper(*args, **kwargs) -> int:
        try:
            return main(*args, **kwargs)
        except KeyboardInterrupt:
            print(f"{sys.argv[0].rsplit('/', 1)[-1]}: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED

    return wrapper
