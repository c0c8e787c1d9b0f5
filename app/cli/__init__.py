"""The ``wayfinder`` command: ``main`` is its entry point.

- ``commands.py``: each subcommand, a function that adds its arguments and one that runs
  it (``SUBCOMMANDS``; add a command by adding a pair);
- ``parser.py``: argument types and the parser built from ``SUBCOMMANDS``;
- ``local.py`` / ``remote.py``: the two back ends of ``import``, ``train``, ``walk`` and
  ``coverage``: the services on ``WAYFINDER_DATABASE_URL`` in this process, or, with
  ``--url``, a running server's admin API;
- ``inputs.py``: the files a command is given (manifest, graph, walk), checked first;
- ``common.py``: ``CliError``, the progress bar, following a job.
"""

from __future__ import annotations

import argparse
import sys

from app.cli.common import CliError

__all__ = ["main", "build_parser", "CliError"]


def build_parser() -> argparse.ArgumentParser:
    from app.cli.commands import SUBCOMMANDS
    from app.cli.parser import build_parser as build

    return build(SUBCOMMANDS)


def main(argv: list[str] | None = None) -> int:
    from pydantic import ValidationError
    from pydantic_settings import SettingsError

    from app.client import HttpError
    from app.errors import WayfinderError

    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except ValidationError as exc:  # Settings: a bad WAYFINDER_* value
        print(f"wayfinder: invalid configuration:\n{exc}", file=sys.stderr)
    except SettingsError as exc:  # Settings: a list value that is not JSON, say
        cause = f" ({exc.__cause__})" if exc.__cause__ else ""
        print(
            f"wayfinder: invalid configuration: {exc}{cause}; a list setting takes JSON, "
            """e.g. WAYFINDER_CORS_ORIGINS='["https://app.example"]'""",
            file=sys.stderr,
        )
    except (CliError, WayfinderError, HttpError) as exc:
        print(f"wayfinder: {exc}", file=sys.stderr)
    except KeyboardInterrupt:
        print("wayfinder: interrupted", file=sys.stderr)
        return 130
    return 2
