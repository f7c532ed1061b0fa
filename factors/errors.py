"""The one error hierarchy of fleetloc (docs/architecture.md §4)."""

from __future__ import annotations

import reprlib

#: longest quote of an offending value in an error message: a message names the value so the sender
#: can find it, and a server refusing a 64 KB payload must not answer (or keep) a 64 KB message
VALUE_REPR_MAX = 100


class FleetlocError(Exception):
    """Root of every error fleetloc raises on purpose.

    reason_class: the error's reason without the offending value ("robot: must match ..."), which a
    server counts refusals by (a key per distinct value would grow with what senders invent); None
    when the error does not say, and the counter derives one from the text."""

    reason_class: str | None = None


class ValidationError(FleetlocError, ValueError):
    """An observation (or a config value) is malformed; the message names the field and the value
    (its repr clipped to VALUE_REPR_MAX characters, see `short_repr`)."""

    def __init__(self, field: str, value: object, reason: str) -> None:
        self.field = field
        self.value = value
        self.reason = reason
        self.reason_class = f"{field}: {reason}"
        super().__init__(f"{field}={short_repr(value)}: {reason}")


class DecodeError(FleetlocError, ValueError):
    """A wire payload could not be decoded into an observation. `reason_class`, when given, is the
    message without the value (see FleetlocError)."""

    def __init__(self, message: str, *, reason_class: str | None = None) -> None:
        super().__init__(message)
        self.reason_class = reason_class


def one_line(text: object) -> str:
    """An error's text on one line (its whitespace runs, newlines included, as single spaces)."""
    return " ".join(str(text).split())


def clip(text: str, n: int = 150) -> str:
    """`text` cut to at most n characters, "..." marking the cut."""
    return text if len(text) <= n else text[:n - 3] + "..."


def _short_reprlib() -> reprlib.Repr:
    r = reprlib.Repr()
    r.maxlevel = 3  # a 1000-deep array is shown as [[[...]]], never recursed into
    r.maxstring = VALUE_REPR_MAX
    r.maxlong = 40
    r.maxother = 40
    r.maxlist = r.maxtuple = r.maxset = r.maxfrozenset = r.maxdeque = r.maxarray = 6
    r.maxdict = 4
    return r


_SHORT = _short_reprlib()


def short_repr(value: object, n: int = VALUE_REPR_MAX) -> str:
    """repr(value) in at most n characters, in bounded time and stack: long strings and containers
    are shortened with "...", nesting is cut at 3 levels, and a value whose repr fails (an int of
    more than 4300 digits) is named by its type. Short values read exactly as repr() would."""
    try:
        text = _SHORT.repr(value)
    except Exception:  # noqa: BLE001 - a message about a bad value must not fail on that value
        text = f"<{type(value).__name__}>"
    return clip(text, n)
