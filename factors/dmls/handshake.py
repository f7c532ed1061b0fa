"""The DMLS handshake (seed 000 section 4.3) as a request/response over Zenoh (transports.rpc).

The Detector has found the Pawn at r_P in its own costmap and sends d = |r_P - r'_D| (r'_D = 0, the
Detector at its costmap's centre). The Pawn serves a queryable on `handshake_key(fleet, pawn)`; it
looks in its own costmap for the one obstacle at distance ~d whose footprint matches the Detector's
(factors.dmls.locate.locate_at_distance) and answers r_D, the Detector's centre in the Pawn's frame.

Wire format: UTF-8 JSON objects with a schema version `v`.
  request  {"v": 1, "detector": str, "stamp_ns": int, "distance_m": float, "tolerance_m": float}
  reply    {"v": 1, "pawn": str, "stamp_ns": int, "status": "ok" | "not_found" | "ambiguous",
            "r_d": [x_m, y_m] | null, "reason": str}
The client adds two statuses of its own, never a guess either: "timeout" (no reply within the
timeout) and "no_responder" (nobody serves the Pawn's key); a failing Pawn handler gives "error".
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass

from fleetloc.factors.base import check_id
from fleetloc.factors.dmls.footprint import Footprint
from fleetloc.factors.dmls.locate import Located, locate_at_distance
from fleetloc.factors.dmls.ros import CostmapLike
from fleetloc.factors.errors import DecodeError, FleetlocError, ValidationError

VERSION = 1
REPLY_STATUSES = ("ok", "not_found", "ambiguous", "timeout", "no_responder", "error")


def handshake_key(fleet: str, pawn: str) -> str:
    """Zenoh key expression of a Pawn's handshake queryable: fleetloc/<fleet>/<pawn>/dmls/handshake."""
    check_id("fleet", fleet)
    check_id("pawn", pawn)
    return f"fleetloc/{fleet}/{pawn}/dmls/handshake"


@dataclass(frozen=True)
class HandshakeRequest:
    detector: str
    stamp_ns: int
    distance_m: float
    tolerance_m: float

    def __post_init__(self) -> None:
        check_id("detector", self.detector)
        if isinstance(self.stamp_ns, bool) or not isinstance(self.stamp_ns, int) or self.stamp_ns < 0:
            raise ValidationError("stamp_ns", self.stamp_ns, "must be an integer >= 0")
        for f in ("distance_m", "tolerance_m"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValidationError(f, v, "must be a finite number > 0 (metres)")

    def encode(self) -> bytes:
        return json.dumps({"v": VERSION, **asdict(self)}).encode()

    @classmethod
    def decode(cls, payload: bytes) -> "HandshakeRequest":
        d = _load(payload)
        try:
            return cls(d["detector"], d["stamp_ns"], d["distance_m"], d["tolerance_m"])
        except KeyError as exc:
            raise DecodeError(f"handshake request lacks {exc}") from None


@dataclass(frozen=True)
class HandshakeReply:
    pawn: str
    stamp_ns: int
    status: str
    r_d: tuple[float, float] | None = None
    reason: str = ""

    def __post_init__(self) -> None:
        if self.status not in REPLY_STATUSES:
            raise ValidationError("status", self.status, f"must be one of {REPLY_STATUSES}")
        if (self.status == "ok") != (self.r_d is not None):
            raise ValidationError("r_d", self.r_d, "is given exactly when status is 'ok'")
        if self.r_d is not None and (len(self.r_d) != 2 or not all(math.isfinite(v) for v in self.r_d)):
            raise ValidationError("r_d", self.r_d, "must be two finite coordinates")

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def encode(self) -> bytes:
        d = asdict(self)
        d["r_d"] = list(self.r_d) if self.r_d is not None else None
        return json.dumps({"v": VERSION, **d}).encode()

    @classmethod
    def decode(cls, payload: bytes) -> "HandshakeReply":
        d = _load(payload)
        try:
            r_d = tuple(float(v) for v in d["r_d"]) if d.get("r_d") is not None else None
            return cls(d["pawn"], d["stamp_ns"], d["status"], r_d, d.get("reason", ""))
        except KeyError as exc:
            raise DecodeError(f"handshake reply lacks {exc}") from None


def _load(payload: bytes) -> dict:
    try:
        d = json.loads(payload.decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DecodeError(f"handshake payload is not JSON: {exc}") from None
    if not isinstance(d, dict) or d.get("v") != VERSION:
        raise DecodeError(f"handshake payload must be an object with v={VERSION}")
    return d


class PawnHandshake:
    """The Pawn's side: answers requests from its costmap at the request's stamp.

    `costmap_at(stamp_ns)` gives the Pawn's local costmap at (or nearest before) that time, or None if
    it has none; `detector_footprint` is the footprint of the robots it may be asked about.
    Thread-safe (Zenoh may call concurrently): one request is answered at a time.
    """

    def __init__(self, pawn: str, costmap_at: Callable[[int], CostmapLike | None], detector_footprint: Footprint,
                 *, centre: str = "footprint") -> None:
        check_id("pawn", pawn)
        self.pawn = pawn
        self._costmap_at = costmap_at
        self.footprint = detector_footprint
        self.centre = centre
        self._lock = threading.Lock()

    def answer(self, req: HandshakeRequest) -> HandshakeReply:
        with self._lock:
            cm = self._costmap_at(req.stamp_ns)
            if cm is None:
                return HandshakeReply(self.pawn, req.stamp_ns, "not_found", None, "no costmap at that time")
            found = locate_at_distance(cm, req.distance_m, req.tolerance_m, self.footprint, centre=self.centre)
        if isinstance(found, Located):
            return HandshakeReply(self.pawn, req.stamp_ns, "ok", found.centre_xy, "")
        return HandshakeReply(self.pawn, req.stamp_ns, found.status, None, found.reason)

    def handle(self, payload: bytes) -> bytes:
        """transports.rpc handler: request bytes -> reply bytes (bad requests raise: an error reply)."""
        return self.answer(HandshakeRequest.decode(payload)).encode()


def handshake_client(pawn: str, send: Callable[[bytes], bytes]) -> Callable[[HandshakeRequest], HandshakeReply]:
    """The Detector's side: request -> reply over `send` (request bytes -> reply bytes), e.g.
    `functools.partial(transports.rpc.request, session, handshake_key(fleet, pawn), timeout_s=1.0)`.

    A transport failure becomes an explicit status, never an exception or a guess: an error carrying a
    `status` attribute (transports.rpc: "timeout", "no_responder", "error") gives that status, any
    other FleetlocError (e.g. an undecodable reply) "error".
    """
    check_id("pawn", pawn)

    def call(req: HandshakeRequest) -> HandshakeReply:
        try:
            return HandshakeReply.decode(send(req.encode()))
        except FleetlocError as exc:
            status = getattr(exc, "status", "error")
            return HandshakeReply(pawn, req.stamp_ns, status if status in REPLY_STATUSES else "error", None, str(exc))

    return call
