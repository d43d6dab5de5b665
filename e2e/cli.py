"""The ``pwfc`` command line. Library code never prints; this module owns the terminal.

Every user error (bad config, missing file, bad option) prints one line and exits with status 2.
"""
from __future__ import annotations

import argparse
import logging
import sys

from pwfc_files.errors import InputError

from .errors import UserError

log = logging.getLogger("pwfc")

# Each entry: module path with a ``register(subparsers)`` function adding its subcommands.
_SUBCOMMAND_MODULES = (
    "e2e.commands",
    "pipelines.cli",
)


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a bad option is one line (``pwfc: error: ...``, the command's ``--help``
    named) and exit 2, as every other user error, instead of the usage and the error."""

    def error(self, message: str):
        print(f"pwfc: error: {self.prog}: {message} (see {self.prog} --help).", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    import importlib

    parser = OneLineParser(
        prog="pwfc",
        description="Keck II PyWFS + NIRC2 vortex end-to-end simulator and ADI contrast pipelines.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.register(sub)
    return parser




def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a bad option (2, one line printed)
        return int(exc.code or 0)
    console = logging.StreamHandler()
    console.setLevel(logging.DEBUG if args.verbose else logging.WARNING)
    console.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, handlers=[console])
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"pwfc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pwfc: interrupted", file=sys.stderr)
        return 130
    except InputError as exc:  # the pipelines' and the output folders' bad inputs
        print(f"pwfc: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
