"""The two ways every fleetloc command is reached: `fleetloc <command>` (registered on the CLI's
subparsers) and `python -m fleetloc.tools.<module>` (a standalone parser for the same arguments)."""

from __future__ import annotations

import argparse
from collections.abc import Callable


def add_command(subparsers, name: str, help: str, description: str | None,
                build: Callable[[argparse.ArgumentParser], object], run: Callable[[argparse.Namespace], int]) -> None:
    """Register `name` on the CLI's subparsers: `build(parser)` adds the arguments, `run(args)` runs."""
    p = subparsers.add_parser(name, help=help, description=description,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    build(p)
    p.set_defaults(func=run)


def standalone(register: Callable[[object], None], prog: str, argv: list[str] | None = None) -> int:
    """Run a module's registered subcommands from `python -m` (argv as after `fleetloc <group>`)."""
    parser = argparse.ArgumentParser(prog=prog)
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)
