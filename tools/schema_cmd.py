"""`fleetloc schema [KIND]`: the JSON Schema of an observation kind (what robots publish,
factors.codec), or the list of kinds.

Two forms: the JSON Schema itself (`--json`, and the default when stdout is not a terminal, so a
script that reads `fleetloc schema KIND | ...` gets exactly what it always got) and a table of the
fields with their type, whether they are required, their unit and description (`--table`, the
default on a terminal, where a person reads it).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import textwrap

from fleetloc.factors.errors import FleetlocError

#: the description column is at least this wide [characters], wider as the terminal allows
MIN_DESCRIPTION_WIDTH = 40


def register(subparsers) -> None:
    """Add `schema` to the fleetloc commands."""
    sc = subparsers.add_parser("schema", help="print the JSON Schema of an observation kind (what robots publish)",
                               description="The JSON Schema of an observation kind's wire message, or the list of "
                                           "kinds. On a terminal: a table of the fields (type, required, unit, "
                                           "description); piped or with --json: the JSON Schema.")
    sc.add_argument("kind", nargs="?", help="kind (default: list the kinds)")
    form = sc.add_mutually_exclusive_group()
    form.add_argument("--json", dest="form", action="store_const", const="json",
                      help="print the JSON Schema (the default when stdout is not a terminal)")
    form.add_argument("--table", dest="form", action="store_const", const="table",
                      help="print the fields as a table (the default on a terminal)")
    sc.set_defaults(func=run, form=None)


def run(args: argparse.Namespace) -> int:
    from fleetloc.factors.codec import KINDS, json_schema, kind_summary

    table = args.form == "table" or (args.form is None and sys.stdout.isatty())
    if not args.kind:
        width = max(map(len, KINDS))
        print("\n".join(f"{k:<{width}}  {kind_summary(k)}" if table else k for k in KINDS))
        return 0
    if args.kind not in KINDS:
        raise FleetlocError(f"unknown kind {args.kind!r}; known: {', '.join(KINDS)}")
    if table:
        print(schema_table(args.kind))
    else:
        print(json.dumps(json_schema(args.kind), indent=2))
    return 0


def _type_name(prop: dict) -> str:
    """A property's JSON type in a few characters: "integer", "number[3]", "number[3][3] | null", "= 1"."""
    if "const" in prop:
        return f"= {json.dumps(prop['const'])}"
    if "anyOf" in prop:
        return " | ".join(_type_name(p) for p in prop["anyOf"])
    if prop.get("type") == "array":
        return f"{_type_name(prop['items'])}[{prop['minItems']}]"
    return prop["type"]


def schema_table(kind: str) -> str:
    """One kind's fields as a plain-text table: field, type, required, unit, description (wrapped)."""
    from fleetloc.factors.codec import field_docs, json_schema, kind_summary

    schema = json_schema(kind)
    docs = field_docs(kind)
    rows = [(name, _type_name(prop), "yes" if name in schema["required"] else "no", *docs.get(name, ("?", "")))
            for name, prop in schema["properties"].items()]
    head = ("field", "type", "required", "unit", "description")
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(4)]
    indent = sum(widths) + 2 * 4
    width = max(MIN_DESCRIPTION_WIDTH, shutil.get_terminal_size().columns - indent - 1)
    lines = [f"{kind}: {kind_summary(kind)}", ""]
    for row in [head, *rows]:
        wrapped = textwrap.wrap(row[4], width) or [""]
        lines.append("  ".join(c.ljust(w) for c, w in zip(row[:4], widths)) + "  " + wrapped[0])
        lines += [" " * indent + more for more in wrapped[1:]]
    lines += ["", "unit 1: a pure number; unit -: not a number. Types: number[3] is an array of 3 numbers, "
                  "number[3][3] 3 rows of 3.", f"The JSON Schema: fleetloc schema {kind} --json"]
    return "\n".join(lines)
