"""The ``bayesgrasp`` command line: a thin layer over the library.

Each subcommand lives in its own module ``bayesgrasp.cli.<name>`` exposing
``register(subparsers)``, which adds its parser and sets ``func`` (a callable
taking the parsed ``argparse.Namespace`` and returning an exit code).  Heavy
imports happen inside ``func`` so ``bayesgrasp --help`` stays fast.

A ``func`` reports bad input by raising (ValueError, TypeError or OSError with
a message naming the option, file or field); :func:`main` prints it as one
``bayesgrasp <command>: error: ...`` line on stderr and returns 2.  Output
paths are checked first, with :mod:`bayesgrasp.cli._common`.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from bayesgrasp import __version__

#: Subcommand modules, in the order ``--help`` lists them.
SUBCOMMANDS: tuple[str, ...] = ("toy", "sim", "generate", "relabel", "train_occupancy", "train_grasp", "train_amortised", "snre",
                                "benchmark", "demo", "objects", "study")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bayesgrasp",
        description="Grasp planning by Bayesian inference through physics simulation.",
    )
    parser.add_argument("--version", action="version", version=f"bayesgrasp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        importlib.import_module(f"bayesgrasp.cli.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from bayesgrasp.data.lock import FolderLockedError

    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (ValueError, TypeError, OSError, FolderLockedError) as err:
        # The one place library errors become messages: bad arguments and inputs
        # (ValueError / TypeError, whose messages name the option, file or field),
        # files that cannot be read or written (OSError: FileNotFoundError,
        # NotADirectoryError, PermissionError, ...) and an output folder another
        # run holds (FolderLockedError, for generate and snre alike) give one line and exit 2.
        print(f"bayesgrasp {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
