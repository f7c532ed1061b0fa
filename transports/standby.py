"""A hot standby's side of replication: following one primary's log stream, in order, and holding
what the robots sent it directly until the stream shows the primary logged it.

Follower.events() yields the primary's events (transports.log_stream) in record order, exactly once
each: first its history from the first record this standby lacks (a standby that starts late
catches up), then the live stream; a gap in the numbering (records lost on the way) is filled from
the history again. The server applies each one to its core and its own log the way a replay does,
so its graph is the primary's.

Why it also holds the robots' observations: the primary acknowledges an observation once it is in
its log, and its log stream goes out on another link than the ack; a primary killed in between
(kill -9) can have acked an observation whose stream record never left it. The robot dropped it
from its outbox, but the standby received it from the robot too (it subscribes to the same keys):
held for HOLD_S [s] and released at takeover (admitted like any observation: a duplicate of a
streamed one is recognised and acked), it is not lost. Memory: the fleet's admission budget for
HOLD_S seconds at most.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from collections.abc import Iterator

import zenoh

from fleetloc.factors import Observation
from fleetloc.factors.errors import FleetlocError
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.transports.log_stream import EventHistory, config_of_record, fetch_history, read_record
from fleetloc.transports.refusals import sender_ids
from fleetloc.transports.server_options import ServerError
from fleetloc.transports.sessions import changed_options
from fleetloc.transports.zenoh_keys import FleetKeys

log = logging.getLogger(__name__)
#: how long an observation received directly waits for the primary's stream to show it [s]
HOLD_S = 10.0
#: stream records the standby's channel holds before Zenoh pushes back on the primary
STREAM_QUEUE = 50_000


class Follower:
    """Follows the primary of rank `rank` (see the module docstring)."""

    def __init__(self, session: zenoh.Session, keys: FleetKeys, rank: str, history: EventHistory,
                 config: tuple[GraphConfig, bool], *, timeout_s: float = 5.0) -> None:
        self.rank = rank
        self._session = session
        self._keys = keys
        self._history = history
        self._timeout_s = timeout_s
        # subscribed before the history is asked for: a record put meanwhile is in one or the other
        self._sub = session.declare_subscriber(keys.server_stream(rank), zenoh.handlers.FifoChannel(STREAM_QUEUE))
        self._config = config
        self._held: OrderedDict[tuple, tuple[str, bytes, float]] = OrderedDict()
        self._unnamed = 0
        #: records that could not be applied (a gap the primary could no longer fill)
        self.gaps = 0
        self._backlog = self._history_from(history.next_n, strict=True)  # catching up, checked first

    def events(self) -> Iterator[tuple[Observation | int, bytes | None]]:
        """(observation and its JSON, or step watermark and None) of each record not applied yet, in order."""
        backlog, self._backlog = self._backlog, []
        for raw in backlog:
            yield from self._next(raw)
        while (sample := self._sub.try_recv()) is not None:
            yield from self._in_order(sample.payload.to_bytes())

    def _in_order(self, raw: bytes) -> Iterator[tuple[Observation | int, bytes | None]]:
        n, event, payload = read_record(raw)
        expected = self._history.next_n
        if n > expected:  # records lost on the way: the history has them (and this one)
            yield from self._fill(expected)
            if self._history.next_n > n:
                return
            self.gaps += n - self._history.next_n
            log.warning("log stream of %s: records %d-%d lost and no longer held by the primary; going on",
                        self.rank, self._history.next_n, n - 1)
            self._history.skip_to(n)
        if n == self._history.next_n:
            yield from self._applied(raw, event, payload)

    def _fill(self, start: int) -> Iterator[tuple[Observation | int, bytes | None]]:
        """The primary's history from `start` on (nothing if it cannot answer: said in one warning)."""
        for raw in self._history_from(start, strict=False):
            yield from self._next(raw)

    def _next(self, raw: bytes) -> Iterator[tuple[Observation | int, bytes | None]]:
        n, event, payload = read_record(raw)
        if n == self._history.next_n:
            yield from self._applied(raw, event, payload)

    def _history_from(self, start: int, *, strict: bool) -> list[bytes]:
        """The primary's records from `start` on, its configuration checked against this server's
        (ServerError, one line, if they differ). `strict` (the first catch-up, at start): a primary
        that cannot answer is an error; else it is said in one warning and nothing is returned."""
        try:
            records = list(fetch_history(self._session, self._keys, self.rank, start, self._timeout_s))
        except FleetlocError as exc:
            if strict:
                raise ServerError(f"cannot follow the primary {self.rank}: {exc}") from exc
            log.warning("log stream of %s: %s", self.rank, exc)
            return []
        if records and (theirs := config_of_record(records[0])) is not None:
            changed = changed_options(theirs, self._config)
            if changed:
                raise ServerError(f"the primary {self.rank} runs other estimator options ({changed}): start the "
                                  "standby with the primary's options")
            records = records[1:]
        return records

    def _applied(self, raw: bytes, event: Observation | int, payload: bytes | None):
        self._history.append(raw)
        if not isinstance(event, int):
            self._held.pop((event.robot, event.boot_id, event.seq), None)
        yield event, payload

    def hold(self, robot: str, key: str, payload: bytes) -> None:
        """Keep an observation a robot sent (its key's robot, the key, the JSON) until the stream shows
        it, HOLD_S at most."""
        boot_id, seq = sender_ids(payload)
        if boot_id is None or seq is None:
            self._unnamed += 1
            ident: tuple = ("", "", -self._unnamed)  # refused when released, as the primary refused it
        else:
            ident = (robot, boot_id, seq)
        now = time.monotonic()
        self._held[ident] = (key, payload, now)
        self._held.move_to_end(ident)
        while self._held and now - next(iter(self._held.values()))[2] > HOLD_S:
            self._held.popitem(last=False)

    def release(self) -> list[tuple[str, bytes]]:
        """(key, JSON) of the observations held, in arrival order, and forget them (at takeover)."""
        held, self._held = self._held, OrderedDict()
        return [(key, payload) for key, payload, _ in held.values()]

    @property
    def held(self) -> int:
        return len(self._held)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # noqa: BLE001 - already gone with the session
            pass
