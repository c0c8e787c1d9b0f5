"""The command line: argument types, the options every back end takes, and the parser
built from ``SUBCOMMANDS`` (``app/cli/commands.py``)."""

from __future__ import annotations

import argparse
from collections.abc import Callable

__all__ = ["Configure", "Run", "PORT", "VOCABULARY_SIZE", "HelpFormatter", "add_remote_options", "build_parser"]

Configure = Callable[[argparse.ArgumentParser], None]
Run = Callable[[argparse.Namespace], int]


def _bounded_int(low: int, high: int) -> Callable[[str], int]:
    """An argparse type: an integer in ``low..high``, or a usage error naming the range."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{value} is outside {low}..{high}")
        return value

    return parse


PORT = _bounded_int(0, 65535)
# The bounds of POST /train's vocabulary_size.
VOCABULARY_SIZE = _bounded_int(2, 200_000)


def add_remote_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--url", help="server base URL (default: work on WAYFINDER_DATABASE_URL directly)")
    parser.add_argument("--token", help="admin token for --url (default: $WAYFINDER_ADMIN_TOKEN)")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default after its help, unless there is none to show (None, a flag's False)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default is None or action.default is False:
            return action.help or ""
        return super()._get_help_string(action) or ""


def build_parser(subcommands: dict[str, tuple[str, Configure, Run]]) -> argparse.ArgumentParser:
    """``wayfinder`` with one subparser per entry of ``subcommands`` (name: help, configure, run)."""
    parser = argparse.ArgumentParser(
        prog="wayfinder", description="Wayfinder: visual indoor localization.", formatter_class=HelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (help_text, configure, run) in subcommands.items():
        command = sub.add_parser(name, help=help_text, description=help_text, formatter_class=HelpFormatter)
        configure(command)
        command.set_defaults(run=run)
    return parser
