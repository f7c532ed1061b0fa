"""`fleetloc schema [KIND]`: the JSON Schema of an observation kind (what robots publish,
factors.codec), or the list of kinds."""

from __future__ import annotations

import argparse
import json

from fleetloc.factors.errors import FleetlocError


def register(subparsers) -> None:
    """Add `schema` to the fleetloc commands."""
    sc = subparsers.add_parser("schema", help="print the JSON Schema of an observation kind (what robots publish)")
    sc.add_argument("kind", nargs="?", help="kind (default: list the kinds)")
    sc.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fleetloc.factors.codec import KINDS, json_schema

    if not args.kind:
        print("\n".join(KINDS))
        return 0
    if args.kind not in KINDS:
        raise FleetlocError(f"unknown kind {args.kind!r}; known: {', '.join(KINDS)}")
    print(json.dumps(json_schema(args.kind), indent=2))
    return 0
