"""The ``orchard-servo`` command line: one subcommand per task, each with its own --help."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence


def _cmd_urdf(args: argparse.Namespace) -> int:
    from server.hardware.mico_description import urdf_path

    path = urdf_path(regenerate=args.regenerate)
    if args.print_path:
        print(path)
    else:
        print(path.read_text())
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="orchard-servo",
        description="Visual servoing of an eye-in-hand camera onto apples (Häni & Isler 2016).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    urdf = sub.add_parser("urdf", help="generate (if needed) and show the Mico URDF")
    urdf.add_argument("--print-path", action="store_true", help="print only the URDF's path")
    urdf.add_argument("--regenerate", action="store_true", help="regenerate even if cached")
    urdf.set_defaults(handler=_cmd_urdf)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Callable[[argparse.Namespace], int] = args.handler
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
