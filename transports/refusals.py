"""The server's refusal bookkeeping, in memory bounded whatever senders publish.

A refusal goes back to its sender (on the robot's `rejected` topic) with a reason, and is counted by
its reason's *class*: the reason without the offending value ("seq: must be in [0, 2^63-1]", not
"seq=-17: ..."). Keying the counter by the reason text would add a key per distinct bad value a
sender invents; the class is a short template, the counter holds at most MAX_REASON_CLASSES of them
and counts the rest under OTHER. A reason is one line of at most REASON_MAX characters (the value in
it is already clipped where the error is raised, errors.short_repr), and the ids a refusal echoes are
only ones a valid observation could carry.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections import Counter
from dataclasses import dataclass, field

import orjson

from fleetloc.estimator.fusion import Refusal
from fleetloc.factors import codec
from fleetloc.factors.base import MAX_STAMP_NS, ROBOT_ID_RE
from fleetloc.factors.errors import clip, one_line

#: longest refusal reason sent or kept (characters)
REASON_MAX = 300
#: longest reason class (characters): a counter key
CLASS_MAX = 100
#: distinct reason classes counted by name; the rest are counted under OTHER
MAX_REASON_CLASSES = 1024  # the kinds' fields times their checks are a few hundred; ~150 KB at most
OTHER = "other"
#: longest observation kind echoed in a refusal (the kind of a refused payload comes from its key)
KIND_MAX = 64

# what a reason quotes of its input: a quoted string (possibly cut by the clip; an apostrophe inside
# a word, "key's", opens none) and a number standing alone with a point, an exponent or 3+ digits
# (stamps, seqs, measured times; the check's own "2^63-1", "{1,64}", "cov_3x3", "5 s" stay)
_QUOTED = re.compile(r"""(?<!\w)(?:'(?:[^'\\]|\\.)*(?:'|$)|"(?:[^"\\]|\\.)*(?:"|$))""")
_NUMBER = re.compile(r"(?<![\w.])[-+]?(?:\d+\.\d*(?:[eE][-+]?\d+)?|\d+[eE][-+]?\d+|\d{3,})(?![\w.])")


class ReasonCounter(Counter):
    """A Counter of refusal reason classes with at most `limit` keys: a key it does not hold yet,
    once it is full, is counted under OTHER (which always has room). Reading is a Counter's."""

    def __init__(self, *args, limit: int = MAX_REASON_CLASSES, **kwargs) -> None:
        self.limit = limit
        super().__init__(*args, **kwargs)

    def __setitem__(self, key: str, value: int) -> None:
        if key != OTHER and key not in self and len(self) >= self.limit - (OTHER not in self):
            key, value = OTHER, self.get(OTHER, 0) + value  # a new key: it held 0
        super().__setitem__(key, value)


@dataclass
class ServerStats:
    """What the server counts: `counts` by fixed names (received, rejected, ...), `reasons` by
    refusal reason class (bounded, see ReasonCounter)."""

    counts: Counter = field(default_factory=Counter)
    reasons: ReasonCounter = field(default_factory=ReasonCounter)


def reason_class(reason: str | BaseException) -> str:
    """The class a refusal is counted under, one line of at most CLASS_MAX characters: an error's
    own `reason_class` (FleetlocError: the field and the check, no value) when it has one, else the
    reason's text with the strings it quotes replaced by '…'; in both the numbers it quotes by #
    (a check may name a value of the observation: "must be before stamp_ns=...")."""
    given = getattr(reason, "reason_class", None)
    if isinstance(given, str) and given:
        text = bound_reason(given)
    else:
        text = _QUOTED.sub("'…'", bound_reason(str(reason)))
    return clip(_NUMBER.sub("#", text), CLASS_MAX) or OTHER


def bound_reason(reason: str) -> str:
    """A refusal reason as sent and kept: one line, at most REASON_MAX characters."""
    return clip(one_line(clip(reason, 2 * REASON_MAX)), REASON_MAX)


def bound_refusal(refusal: Refusal) -> Refusal:
    """`refusal` with its reason bounded (bound_reason) and its kind at most KIND_MAX characters;
    the same object when both already are."""
    reason = bound_reason(refusal.reason)
    kind = refusal.kind if refusal.kind is None or len(refusal.kind) <= KIND_MAX else clip(refusal.kind, KIND_MAX)
    if reason == refusal.reason and kind == refusal.kind:
        return refusal
    return dataclasses.replace(refusal, reason=reason, kind=kind)


def sender_ids(payload: bytes) -> tuple[str | None, int | None]:
    """(boot_id, seq) of a payload that did not decode, when it is a JSON object that has valid ones
    (so the sender can drop it from its outbox); (None, None) otherwise. Never raises: oversized
    payloads are not parsed, orjson (depth limit 1024) reads first and the json module (which also
    reads NaN and Infinity) only what orjson refused, any error of either (RecursionError on deep
    nesting, ValueError on a 5000-digit integer) meaning no ids."""
    if len(payload) > codec.MAX_MESSAGE_BYTES:
        return None, None
    try:
        d = orjson.loads(payload)
    except Exception:  # noqa: BLE001 - whatever orjson refuses, the json module may still read
        try:
            d = json.loads(payload)
        except Exception:  # noqa: BLE001 - not JSON (or too deep, too long a number): no ids
            return None, None
    if not isinstance(d, dict):
        return None, None
    boot_id, seq = d.get("boot_id"), d.get("seq")
    return (boot_id if isinstance(boot_id, str) and ROBOT_ID_RE.match(boot_id) else None,
            seq if isinstance(seq, int) and not isinstance(seq, bool) and 0 <= seq <= MAX_STAMP_NS else None)
