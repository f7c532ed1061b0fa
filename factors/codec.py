"""The one JSON wire codec and JSON Schema for every observation kind.

A message is a JSON object `{"kind": K, "schema_version": V, <the dataclass fields>}`; vectors are
arrays, matrices arrays of row arrays. Encoding and the schema are both derived from the dataclass
type hints, so a kind defines its fields once; the kinds are the registry's (factors.registry).
Decoding refuses unknown kinds, unknown or missing fields and wrong types with a
DecodeError/ValidationError that names the field and the value.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import types
import typing
from functools import cache
from itertools import chain
from collections.abc import Callable
from typing import Any

import orjson

from fleetloc.factors import registry
from fleetloc.factors.base import Observation, field_doc
from fleetloc.factors.errors import DecodeError, clip, short_repr

#: wire name -> dataclass of every kind the registry finds, in its order (by wire name)
KINDS: dict[str, type[Observation]] = {spec.kind: spec.cls for spec in registry.specs()}

_NAMES: dict[type[Observation], frozenset[str]] = {
    cls: frozenset({f.name for f in dataclasses.fields(cls)} | {"kind", "schema_version"}) for cls in KINDS.values()}

#: Largest accepted wire message (bytes); bigger payloads are refused before parsing.
MAX_MESSAGE_BYTES = 64 * 1024


def _strip_optional(tp: Any) -> tuple[Any, bool]:
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return rest[0], True
    return tp, False


def _type_schema(tp: Any) -> dict:
    tp, optional = _strip_optional(tp)
    if typing.get_origin(tp) is tuple:
        items = typing.get_args(tp)
        schema: dict = {"type": "array", "items": _type_schema(items[0]), "minItems": len(items),
                        "maxItems": len(items)}
    elif tp is str:
        schema = {"type": "string"}
    elif tp is int:
        schema = {"type": "integer"}
    elif tp is float:
        schema = {"type": "number"}
    elif tp is bool:
        schema = {"type": "boolean"}
    else:  # pragma: no cover - a kind with a field type this codec does not know is a programming error
        raise TypeError(f"unsupported field type {tp!r}")
    if optional:
        return {"anyOf": [schema, {"type": "null"}]}
    return schema


@cache
def _hints(cls: type[Observation]) -> dict[str, Any]:
    return typing.get_type_hints(cls)


#: (unit, text) of the two fields every message has besides its dataclass's
_ENVELOPE_DOCS = {"kind": ("-", "The observation kind, the message's type."),
                  "schema_version": ("1", "Version of this kind's message format; a decoder refuses another.")}
#: how a description spells the units of factors.base.UNITLESS
UNIT_WORDS = {"1": "1 (a pure number)", "-": "none (not a number)"}


def field_docs(kind: str) -> dict[str, tuple[str, str]]:
    """{field: (unit, text)} of one kind's message, its envelope (kind, schema_version) first. A field
    declared without factors.base.doc is left out rather than refused: the server writes every
    schema into its log, and a kind module added without docs must not stop it (the tests require
    them of every shipped kind)."""
    docs = dict(_ENVELOPE_DOCS)
    for f in dataclasses.fields(KINDS[kind]):
        found = field_doc(f)
        if found is not None:
            docs[f.name] = found
    return docs


def json_schema(kind: str) -> dict:
    """JSON Schema (draft 2020-12) of one kind's wire message; every property has a `description`
    ending in its unit (field_docs), which validation ignores."""
    cls = KINDS[kind]
    hints = _hints(cls)
    props: dict[str, dict] = {
        "kind": {"const": kind},
        "schema_version": {"const": cls.SCHEMA_VERSION},
    }
    required = ["kind", "schema_version"]
    for f in dataclasses.fields(cls):
        props[f.name] = _type_schema(hints[f.name])
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            required.append(f.name)
    for name, (unit, text) in field_docs(kind).items():
        props[name] = {"description": f"{text} Unit: {UNIT_WORDS.get(unit, unit)}.", **props[name]}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"fleetloc.{kind}",
        "description": kind_summary(kind),
        "type": "object",
        "properties": props,
        "required": required,
        "additionalProperties": False,
    }


def kind_summary(kind: str) -> str:
    """One sentence on what a kind is: the first line of its module's docstring."""
    module = sys.modules[KINDS[kind].__module__]
    return (module.__doc__ or kind).strip().split("\n")[0]


def _to_json_value(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_to_json_value(x) for x in v]
    return v


def to_dict(obs: Observation) -> dict:
    out: dict[str, Any] = {"kind": obs.KIND, "schema_version": obs.SCHEMA_VERSION}
    for f in dataclasses.fields(obs):
        out[f.name] = _to_json_value(getattr(obs, f.name))
    return out


def encode(obs: Observation) -> bytes:
    """The wire form: compact UTF-8 JSON."""
    return json.dumps(to_dict(obs), separators=(",", ":"), allow_nan=False).encode()


_FLOAT_ONLY, _LIST_ONLY = {float}, {list}


def _float_vector_len(tp: Any) -> int | None:
    """n when `tp` is tuple[float, ...] of n floats (n >= 1), else None."""
    args = typing.get_args(tp)
    if typing.get_origin(tp) is tuple and args and all(t is float for t in args):
        return len(args)
    return None


def _bad(name: str, value: Any, check: str) -> DecodeError:
    """The DecodeError of a field whose value fails `check`: the message quotes the value clipped
    (errors.short_repr: a 60 KB or 1000-deep value would otherwise make a reason as big, or a
    RecursionError), its reason class leaves the value out."""
    return DecodeError(f"{name}={short_repr(value)}: {check}", reason_class=f"{name}: {check}")


def _converter(name: str, tp: Any) -> Callable[[Any], Any]:
    """A function JSON value -> field value for one field type, raising DecodeError naming the field.
    Built once per kind (the hot path of every decode)."""
    tp, optional = _strip_optional(tp)
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        items = [_converter(f"{name}[{i}]", t) for i, t in enumerate(args)]
        n = len(items)
        all_float = all(t is float for t in args)
        row_len = _float_vector_len(args[0]) if args and all(t == args[0] for t in args) else None

        def convert(v: Any) -> Any:
            if not isinstance(v, list) or len(v) != n:
                raise _bad(name, v, f"must be an array of {n} items")
            # the common cases, nothing to convert: a vector of floats, a matrix of float rows
            if all_float and set(map(type, v)) == _FLOAT_ONLY:
                return tuple(v)
            if (row_len is not None and set(map(type, v)) == _LIST_ONLY and set(map(len, v)) == {row_len}
                    and set(map(type, chain.from_iterable(v))) == _FLOAT_ONLY):
                return tuple(map(tuple, v))
            return tuple(c(x) for c, x in zip(items, v))
    elif tp is float:
        def convert(v: Any) -> Any:
            if v.__class__ is float:
                return v
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise _bad(name, v, "must be a number")
            try:
                return float(v)
            except OverflowError:  # an integer beyond the float range (the json module reads any size)
                raise _bad(name, v, "must be a finite number") from None
    elif tp is int:
        def convert(v: Any) -> Any:
            if isinstance(v, bool) or not isinstance(v, int):
                raise _bad(name, v, "must be an integer")
            return v
    elif tp is str:
        def convert(v: Any) -> Any:
            if not isinstance(v, str):
                raise _bad(name, v, "must be a string")
            return v
    elif tp is bool:
        def convert(v: Any) -> Any:
            if not isinstance(v, bool):
                raise _bad(name, v, "wrong type")
            return v
    else:  # pragma: no cover - a kind with a field type this codec does not know is a programming error
        raise TypeError(f"unsupported field type {tp!r}")

    def convert_or_none(v: Any) -> Any:
        if v is None:
            if optional:
                return None
            raise DecodeError(f"{name}=None: field is required", reason_class=f"{name}: field is required")
        return convert(v)

    return convert_or_none


_SCALAR = (str, int, float, bool)
_ABSENT = object()


@cache
def _defaults(cls: type[Observation]) -> dict[str, Any] | None:
    """The field defaults of a kind, or None when its dataclass __init__ does more than assign the
    given values and these defaults (a default_factory or an init=False field)."""
    fields = dataclasses.fields(cls)
    if any(not f.init or f.default_factory is not dataclasses.MISSING for f in fields):
        return None
    return {f.name: f.default for f in fields if f.default is not dataclasses.MISSING}


def _build(cls: type[Observation], kwargs: dict[str, Any]) -> Observation:
    """`cls(**kwargs)` for validated field names (all required ones present): what the frozen
    dataclass __init__ does (defaults, then the values, then __post_init__, which validates), with
    the attributes set in one dict update instead of one object.__setattr__ per field (the frozen
    __init__ is ~1 us of a ~5 us decode)."""
    defaults = _defaults(cls)
    if defaults is None:
        return cls(**kwargs)
    obs = object.__new__(cls)
    obs.__dict__.update(defaults)
    obs.__dict__.update(kwargs)
    obs.__post_init__()
    return obs


@cache
def _fields(cls: type[Observation]) -> tuple[tuple[str, type | None, Callable[[Any], Any], bool], ...]:
    """(name, exact, converter, required) per field of a kind. `exact`: the field's scalar type (str,
    int, float, bool) when a value of exactly that class needs no conversion and no check (bool is
    not an int here: `True.__class__ is bool`), else None."""
    hints = _hints(cls)
    return tuple((f.name, hints[f.name] if hints[f.name] in _SCALAR else None, _converter(f.name, hints[f.name]),
                  f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
                 for f in dataclasses.fields(cls))


def from_dict(d: Any) -> Observation:
    """Decode and validate one message; raises DecodeError or ValidationError with the reason."""
    if not isinstance(d, dict):
        raise DecodeError(f"message={type(d).__name__}: must be a JSON object",
                          reason_class="message: must be a JSON object")
    kind = d.get("kind")
    if kind.__class__ is not str or kind not in KINDS:  # a list or dict is not hashable: no `in` on it
        raise _bad("kind", kind, f"unknown kind (known: {sorted(KINDS)})")
    cls = KINDS[kind]
    if d.get("schema_version") != cls.SCHEMA_VERSION:
        raise _bad("schema_version", d.get("schema_version"), f"expected {cls.SCHEMA_VERSION}")
    if not d.keys() <= _NAMES[cls]:
        unknown = sorted(set(d) - _NAMES[cls])
        raise DecodeError(f"{clip(unknown[0], 64)}: unknown field for kind {kind}",
                          reason_class=f"unknown field for kind {kind}")
    kwargs = {}
    for name, exact, convert, required in _fields(cls):
        v = d.get(name, _ABSENT)
        if v is _ABSENT:
            if required:
                raise DecodeError(f"{name}: missing (required for kind {kind})",
                                  reason_class=f"{name}: missing (required for kind {kind})")
        else:
            kwargs[name] = v if v.__class__ is exact else convert(v)
    return _build(cls, kwargs)


def decode(payload: bytes | str) -> Observation:
    """Parse a wire payload (refusing oversized or non-JSON input) and validate it.

    Parsed with orjson (about 5x cheaper than the json module; the server decodes every observation),
    and whenever that fails (orjson refuses NaN/Infinity, lone surrogates, UTF-16 input, which the json
    module accepts) or the message does not validate (orjson reads an integer beyond 64 bits as a
    float), decoded again with the json module: the outcome, observation or error, is the json
    module's in every case.

    Only a FleetlocError leaves this function, whatever the bytes: nesting deeper than the json
    module's recursion limit (orjson's limit is 1024 levels, the json module's about 1000 minus the
    caller's stack) and integers of more than 4300 digits are DecodeErrors too."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise DecodeError(f"payload={len(payload)} bytes: larger than {MAX_MESSAGE_BYTES}",
                          reason_class="payload: larger than the largest message")
    try:
        return from_dict(orjson.loads(payload))
    except Exception:  # noqa: BLE001 - whatever failed, the json module's outcome below decides
        pass
    try:
        d = json.loads(payload, parse_constant=lambda c: float("nan"))
    except RecursionError:
        raise DecodeError("payload: nested too deeply to read", reason_class="payload: nested too deeply") from None
    except (UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError, or an integer too long to read
        raise DecodeError(f"payload: not JSON ({clip(str(exc), 120)})", reason_class="payload: not JSON") from None
    return from_dict(d)
