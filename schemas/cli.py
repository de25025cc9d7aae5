"""The `tcsm` command: a dispatcher for the subcommands the installed packages contribute.

Each package registers its subcommands under the entry-point group `tcsm.commands`
(`name = "module:register"`, where `register(subparsers)` adds one argparse subparser and sets
its `func`). The dispatcher lives here because tcsm.schemas is the one package that every other
package may import.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tcsm", description="tcsm: persistent shared semantic memory for embodied agents"
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for entry in sorted(entry_points(group="tcsm.commands"), key=lambda e: e.name):
        entry.load()(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
