"""Observation base class and the validation helpers every kind uses.

Conventions (docs/architecture.md §4): time is integer nanoseconds (`stamp_ns`), units are in field
names, `a_T_b` maps b-coordinates into a. Every observation is a frozen, keyword-only dataclass that
validates itself at construction and raises `ValidationError(field, value, reason)`.
"""

from __future__ import annotations

import math
import re
from dataclasses import MISSING, Field, dataclass, field
from itertools import chain
from typing import Any, ClassVar

import numpy as np

from fleetloc.factors.errors import ValidationError

#: `\Z`, not `$`: Python's `$` also matches before a trailing newline ("r1\n" would pass)
ROBOT_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}\Z")

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Mat2 = tuple[Vec2, Vec2]
Mat3 = tuple[Vec3, Vec3, Vec3]

#: Largest stamp accepted (year ~2262 is where int64 nanoseconds end); negative stamps are refused.
MAX_STAMP_NS = 2**63 - 1


#: ids already found valid (a fleet has a few: the check becomes a set lookup); bounded
_VALID_IDS: set[str] = set()
_VALID_IDS_MAX = 4096


def check_id(field: str, value: object) -> None:
    """A robot or landmark id: 1-64 characters of [A-Za-z0-9_-]."""
    if value.__class__ is str and value in _VALID_IDS:
        return
    if not isinstance(value, str) or not ROBOT_ID_RE.match(value):
        raise ValidationError(field, value, "must match ^[A-Za-z0-9_-]{1,64}$")
    if len(_VALID_IDS) >= _VALID_IDS_MAX:
        _VALID_IDS.clear()
    _VALID_IDS.add(value)


def check_int(field: str, value: object, minimum: int = 0) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValidationError(field, value, "must be an integer")
    if value < minimum or value > MAX_STAMP_NS:
        raise ValidationError(field, value, f"must be in [{minimum}, 2^63-1]")


def check_finite(field: str, value: object, positive: bool = False) -> None:
    """A finite real number (strictly positive when `positive`)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValidationError(field, value, "must be a number")
    if not math.isfinite(value):
        raise ValidationError(field, value, "must be finite")
    if positive and value <= 0.0:
        raise ValidationError(field, value, "must be > 0")


def check_vector(field: str, value: object, n: int) -> None:
    if not isinstance(value, tuple) or len(value) != n:
        raise ValidationError(field, value, f"must be a tuple of {n} numbers")
    for v in value:  # the common case (finite floats) without building a field name per element
        if v.__class__ is not float or not math.isfinite(v):
            break
    else:
        return
    for i, v in enumerate(value):
        check_finite(f"{field}[{i}]", v)


#: covariances already found valid (robots send the same few matrices in every message: the check,
#: ~10 us, becomes a hash lookup); bounded, cleared when full
_VALID_COVARIANCES: dict[tuple, int] = {}
_VALID_COVARIANCES_MAX = 4096
_TUPLE_ONLY, _FLOAT_ONLY = {tuple}, {float}


def check_covariance(field: str, value: object, n: int) -> None:
    """An n x n symmetric positive-definite covariance given as a tuple of row tuples."""
    # only tuples of float tuples are cached (1 == 1.0 == True as dict keys, but ints and bools are
    # checked, and bools refused, by the full check); type sets: C loops, no per-element Python frame
    cacheable = (value.__class__ is tuple and set(map(type, value)) == _TUPLE_ONLY
                 and set(map(type, chain.from_iterable(value))) == _FLOAT_ONLY)
    if cacheable and _VALID_COVARIANCES.get(value) == n:
        return
    _check_covariance(field, value, n)
    if cacheable:
        if len(_VALID_COVARIANCES) >= _VALID_COVARIANCES_MAX:
            _VALID_COVARIANCES.clear()
        _VALID_COVARIANCES[value] = n


def _check_covariance(field: str, value: object, n: int) -> None:
    if not isinstance(value, tuple) or len(value) != n:
        raise ValidationError(field, value, f"must be {n} rows of {n} numbers")
    for i, row in enumerate(value):
        check_vector(f"{field}[{i}]", row, n)
    for i in range(n):  # |a_ij - a_ji| <= atol + rtol |a_ji|, as numpy.allclose(m, m.T, 1e-9, 1e-12)
        for j in range(i + 1, n):
            a, b = value[i][j], value[j][i]
            if abs(a - b) > 1e-12 + 1e-9 * max(abs(a), abs(b)):
                raise ValidationError(field, value, "must be symmetric")
    if not _cholesky_ok(value, n):
        raise ValidationError(field, value, "must be positive definite")


def _cholesky_ok(value: tuple[tuple[float, ...], ...], n: int) -> bool:
    """Positive definite: the Cholesky factorisation exists (plain Python for the usual n <= 3,
    where numpy's per-call overhead dominates; numpy beyond)."""
    if n > 3:
        try:
            np.linalg.cholesky(np.asarray(value, dtype=float))
            return True
        except np.linalg.LinAlgError:
            return False
    L = [[0.0] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = value[i][j] - sum(L[i][k] * L[j][k] for k in range(j))
            if i == j:
                if not s > 0.0:
                    return False
                L[i][i] = math.sqrt(s)
            else:
                L[i][j] = s / L[j][j]
    return True


def as_matrix(value: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
    """Normalise a nested sequence (list, ndarray) into the tuple-of-tuples form the dataclasses hold."""
    return tuple(tuple(float(x) for x in row) for row in value)


def diag(*sigmas: float) -> tuple[tuple[float, ...], ...]:
    """Diagonal covariance from standard deviations."""
    return as_matrix(np.diag(np.square(np.asarray(sigmas, dtype=float))))


TARGET_KINDS = ("robot", "landmark")

#: the unit of a field with no physical unit: "1" a pure number (a count, a ratio), "-" not a number
#: (an id, a name, a choice)
UNITLESS = ("1", "-")


def doc(unit: str, text: str, default: Any = MISSING) -> Any:
    """A dataclass field that says what it is: `unit` (SI, e.g. "m", "rad", "m^2, m^2, rad^2" per
    component, or one of UNITLESS) and one sentence `text`, kept in the field's metadata; the codec
    writes both into the kind's JSON Schema as the field's description (`fleetloc schema KIND`).
    Next to the field rather than in a table elsewhere, so a new field cannot go without them."""
    return field(default=default, metadata={"unit": unit, "doc": text})


def field_doc(f: Field) -> tuple[str, str] | None:
    """(unit, text) of a field declared with `doc`, None for one without."""
    meta = f.metadata
    return (meta["unit"], meta["doc"]) if "unit" in meta and "doc" in meta else None


@dataclass(frozen=True, kw_only=True)
class Observation:
    """What every observation carries.

    robot:    the sender (observer), ^[A-Za-z0-9_-]{1,64}$
    boot_id:  changes each time the sender starts; (robot, boot_id, seq) identifies a message
    stamp_ns: time of validity, integer nanoseconds (Unix epoch for real data)
    seq:      per (robot, boot_id) sequence number, >= 0
    """

    KIND: ClassVar[str] = ""
    SCHEMA_VERSION: ClassVar[int] = 1

    robot: str = doc("-", "The sender (the observer): its robot id, 1-64 characters of [A-Za-z0-9_-].")
    stamp_ns: int = doc("ns", "When the observation holds (the measurement's time, the end of an odometry "
                              "interval): integer nanoseconds, since the Unix epoch for real data.")
    boot_id: str = doc("-", "Changes each time the sender starts (1-64 characters of [A-Za-z0-9_-]); data of a "
                            "new boot is a new track of the robot.", default="0")
    seq: int = doc("1", "The sender's message counter within one boot_id, >= 0: (robot, boot_id, seq) "
                        "identifies a message, and a repeat is ignored as a duplicate.", default=0)

    def __post_init__(self) -> None:
        check_id("robot", self.robot)
        check_id("boot_id", self.boot_id)
        check_int("stamp_ns", self.stamp_ns)
        check_int("seq", self.seq)
        self.validate()

    def validate(self) -> None:
        """Kind-specific checks; raise ValidationError naming the field and value."""

    @property
    def message_id(self) -> tuple[str, str, int]:
        """(robot, boot_id, seq): a second message with the same id is a duplicate."""
        return (self.robot, self.boot_id, self.seq)

    def robots(self) -> list[str]:
        """The robots the observation involves: its sender, and a robot it measures."""
        return [self.robot]


@dataclass(frozen=True, kw_only=True)
class TargetedObservation(Observation):
    """An observation of a target: another robot or a landmark, named by id."""

    target: str = doc("-", "Id of the robot or landmark measured (1-64 characters of [A-Za-z0-9_-]).")
    target_kind: str = doc("-", 'What the target is: "robot" or "landmark".', default="robot")

    def __post_init__(self) -> None:
        check_id("target", self.target)
        if self.target_kind not in TARGET_KINDS:
            raise ValidationError("target_kind", self.target_kind, f"must be one of {TARGET_KINDS}")
        if self.target_kind == "robot" and self.target == self.robot:
            raise ValidationError("target", self.target, "a robot cannot observe itself")
        super().__post_init__()

    def robots(self) -> list[str]:
        return [self.robot, self.target] if self.target_kind == "robot" else [self.robot]
