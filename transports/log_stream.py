"""The primary's log stream: its apply sequence, record by record, for a hot standby to follow.

A replicated server (`fleetloc serve --standby`) that is the primary puts every event it logs, in
log order, on fleetloc/<fleet>/server/stream/<rank> (transports.leadership: its rank): an accepted observation (the JSON it was decoded from)
or a step watermark, each numbered n = 0, 1, ... within the session. A standby applies them to its
own FusionCore the way a replay of the log does (FusionCore.accept, FusionCore.step at the logged
watermarks), so its graph is the primary's, bit for bit (estimator.fusion: the same calls in the
same order give the same estimates).

Records: b"C" + the primary's estimator configuration (transports.config_record, JSON; the first
record of every history reply: a standby with other options would not have the primary's graph),
b"O" + n (8 bytes, big-endian) + the observation's JSON exactly as the primary decoded it
(the standby decodes the same bytes the same way, codec.decode), or b"S" + n + W (the watermark, ns,
8 bytes signed).

Every replicated server keeps the session's records it applied or produced (EventHistory, in
memory, at most HISTORY_MAX_BYTES) and, while primary, answers fleetloc/<fleet>/server/history/<rank>
?from=N with the records from N on, in chunks of length-prefixed records: a standby that starts late,
or that missed records (a gap in n), fetches what it lacks from there.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator

import orjson
import zenoh

from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors import Observation, codec
from fleetloc.factors.errors import DecodeError, FleetlocError
from fleetloc.transports.config_record import config_of, config_record
from fleetloc.transports.zenoh_keys import FleetKeys

#: records of the session kept for standbys that join late (~200 B an observation: ~2.5M of them)
HISTORY_MAX_BYTES = 512 * 1024 * 1024
#: records per history reply
CHUNK_RECORDS = 20_000
_LEN = struct.Struct(">I")


class HistoryLost(FleetlocError):
    """The primary no longer holds the records a standby needs (HISTORY_MAX_BYTES passed)."""


_N = struct.Struct(">Q")
_STEP = struct.Struct(">Qq")


def config_record_of(config: tuple[GraphConfig, bool]) -> bytes:
    """The C record of (graph config, auto_reference)."""
    return b"C" + orjson.dumps(config_record(*config))


def config_of_record(record: bytes) -> tuple[GraphConfig, bool] | None:
    """The configuration of a C record, None for any other record."""
    return config_of(orjson.loads(record[1:])) if record[:1] == b"C" else None


def obs_record(n: int, payload: bytes) -> bytes:
    """The record of accepted observation number `n` (`payload`: its JSON, as the robot sent it)."""
    return b"O" + _N.pack(n) + payload


def step_record(n: int, watermark_ns: int) -> bytes:
    return b"S" + _STEP.pack(n, watermark_ns)


def read_record(record: bytes) -> tuple[int, Observation | int, bytes | None]:
    """(n, the observation or the step watermark, the observation's JSON or None) of a record;
    DecodeError / ValidationError (codec) for one that is not a record of a valid observation."""
    if record[:1] == b"S":
        n, watermark_ns = _STEP.unpack_from(record, 1)
        return n, watermark_ns, None
    if record[:1] != b"O" or len(record) < 9:
        raise DecodeError("not a log stream record")
    payload = record[9:]
    return _N.unpack_from(record, 1)[0], codec.decode(payload), payload


class EventHistory:
    """The session's records in order (n = first .. next_n - 1), bounded by HISTORY_MAX_BYTES: past
    it the history is dropped and `first` moves to next_n (a standby needing older records is told,
    HistoryLost). Appended by the worker thread; read by the history queryable (slices of a list are
    single steps under the GIL)."""

    def __init__(self, max_bytes: int = HISTORY_MAX_BYTES) -> None:
        self.max_bytes = max_bytes
        self.first = 0
        self._records: list[bytes] = []
        self._bytes = 0

    @property
    def next_n(self) -> int:
        return self.first + len(self._records)

    def append(self, record: bytes) -> None:
        if self._bytes + len(record) > self.max_bytes:
            self.first, self._records, self._bytes = self.next_n, [], 0
        self._records.append(record)
        self._bytes += len(record)

    def extend(self, events) -> None:
        """Append the records of a log's events (observations, and step watermarks as ints)."""
        for event in events:
            n = self.next_n
            self.append(step_record(n, event) if isinstance(event, int) else obs_record(n, codec.encode(event)))

    def skip_to(self, n: int) -> None:
        """Records before `n` are lost for good: hold from `n` on."""
        self.first, self._records, self._bytes = n, [], 0

    def since(self, n: int) -> list[bytes]:
        """The records from `n` on; HistoryLost if they are no longer held."""
        if n < self.first:
            raise HistoryLost(f"the primary no longer holds its log stream from record {n} (it keeps "
                              f"{self.max_bytes // 2**20} MB; held from {self.first})")
        return self._records[n - self.first:]


class StreamOut:
    """The primary's side: puts each record on the stream key (RELIABLE, congestion control BLOCK:
    a standby never misses a record for a full queue) and answers history queries."""

    def __init__(self, session: zenoh.Session, keys: FleetKeys, rank: str, history: EventHistory,
                 config: tuple[GraphConfig, bool]) -> None:
        self._history = history
        self._config = config_record_of(config)
        self._pub = session.declare_publisher(keys.server_stream(rank), reliability=zenoh.Reliability.RELIABLE,
                                              congestion_control=zenoh.CongestionControl.BLOCK)
        self._queryable = session.declare_queryable(keys.server_history(rank), self._on_query)

    def observation(self, obs: Observation, payload: bytes | None) -> None:
        self._put(obs_record(self._history.next_n, payload if payload is not None else codec.encode(obs)))

    def step(self, watermark_ns: int) -> None:
        self._put(step_record(self._history.next_n, watermark_ns))

    def _put(self, record: bytes) -> None:
        self._history.append(record)
        self._pub.put(record)

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            start = int(query.parameters.get("from") or 0)
            records = self._history.since(start)
        except (ValueError, HistoryLost) as exc:
            query.reply_err(str(exc).encode())
            return
        records = [self._config, *records]
        for i in range(0, len(records), CHUNK_RECORDS):
            query.reply(query.key_expr, b"".join(_LEN.pack(len(r)) + r for r in records[i:i + CHUNK_RECORDS]))

    def close(self) -> None:
        for e in (self._queryable, self._pub):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 - already gone with the session
                pass


def fetch_history(session: zenoh.Session, keys: FleetKeys, rank: str, start: int, timeout_s: float) -> Iterator[bytes]:
    """The records from `start` on of the primary of `rank` (its history queryable); HistoryLost
    when it no longer has them, FleetlocError when it does not answer within `timeout_s`."""
    answered = False
    for reply in session.get(f"{keys.server_history(rank)}?from={start}", timeout=timeout_s):
        if reply.ok is None:
            raise HistoryLost(reply.err.payload.to_bytes().decode(errors="replace"))
        answered = True
        data = reply.ok.payload.to_bytes()
        i = 0
        while i < len(data):
            (size,) = _LEN.unpack_from(data, i)
            yield data[i + 4:i + 4 + size]
            i += 4 + size
    if not answered:
        raise FleetlocError(f"the primary {rank} of fleet {keys.fleet!r} did not answer for its log stream in "
                            f"{timeout_s:g} s")
