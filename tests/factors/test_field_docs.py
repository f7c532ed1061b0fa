"""Every field of every kind says what it is and in which unit; the schema carries that as
descriptions and is otherwise the wire contract it was; `fleetloc schema` prints JSON to scripts and
a table of the fields to people."""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import re

import pytest

from fleetloc.factors.base import UNITLESS, field_doc
from fleetloc.factors.codec import KINDS, field_docs, json_schema
from fleetloc.tools import schema_cmd

#: sha256 of every kind's schema without its descriptions: types, required fields, consts. A change
#: here is a change of the wire format: bump the kind's SCHEMA_VERSION and then this hash.
WIRE_CONTRACT_SHA256 = "ac515130d4f94e0a8cfbcde700ef8e4dbc03414f85a8cfbd3d09428b479e4562"
#: a physical unit: SI symbols, per-component lists, powers, ratios and sqrt
UNIT = re.compile(r"^(ns|s|m|rad)([/^*]?[-\w()^/*]*)?(, (ns|s|m|rad)[-\w()^/*]*)*$")


def _without_descriptions(value):
    if isinstance(value, dict):
        return {k: _without_descriptions(v) for k, v in value.items() if k != "description"}
    if isinstance(value, list):
        return [_without_descriptions(v) for v in value]
    return value


@pytest.mark.parametrize("kind", list(KINDS))
def test_every_field_has_a_description_and_a_unit(kind) -> None:
    for f in dataclasses.fields(KINDS[kind]):
        found = field_doc(f)
        assert found is not None, f"{kind}.{f.name}: declare it with factors.base.doc(unit, text)"
        unit, text = found
        assert unit in UNITLESS or UNIT.match(unit), f"{kind}.{f.name}: unit {unit!r}"
        assert len(text) > 20 and text.endswith("."), f"{kind}.{f.name}: {text!r}"
    schema = json_schema(kind)
    assert schema["description"]
    for name, prop in schema["properties"].items():
        assert re.search(r" Unit: .+\.$", prop["description"]), (kind, name, prop["description"])
    assert set(field_docs(kind)) == set(schema["properties"])


def test_the_descriptions_are_all_the_schema_gained() -> None:
    stripped = json.dumps({k: _without_descriptions(json_schema(k)) for k in KINDS}, sort_keys=True)
    assert hashlib.sha256(stripped.encode()).hexdigest() == WIRE_CONTRACT_SHA256


def _run(capsys, kind: str | None = None, form: str | None = None) -> str:
    assert schema_cmd.run(argparse.Namespace(kind=kind, form=form)) == 0
    return capsys.readouterr().out


def test_piped_schema_output_is_the_json_schema_and_the_kind_list_as_before(capsys) -> None:
    # pytest's stdout is not a terminal: what a script sees
    assert json.loads(_run(capsys, "odometry")) == json_schema("odometry")
    assert _run(capsys).split() == list(KINDS)


def test_the_table_lists_every_field_with_its_unit(capsys) -> None:
    out = _run(capsys, "odometry", "table")
    for name, (unit, _) in field_docs("odometry").items():
        assert re.search(rf"^{name} +\S.* {re.escape(unit)} ", out, re.M), (name, unit)
    assert re.search(r"^twist_psd_3x3 +number\[3\]\[3\] \| null +no ", out, re.M)
    assert "fleetloc schema odometry --json" in out
    assert re.search(r"^range_bearing +Range and bearing", _run(capsys, form="table"), re.M)
