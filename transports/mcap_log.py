"""The write-ahead log: every accepted observation (and every published estimate) in MCAP files.

One record per observation on topic `fleetloc/<fleet>/<robot>/obs/<kind>` (the Zenoh key), message
encoding `json` (the codec's wire form), channel schema = the kind's JSON Schema (schema name
`fleetloc.<kind>`, encoding `jsonschema`). Estimates go to `fleetloc/<fleet>/<robot>/estimate`
(schema `fleetloc.estimate`) and, so that the file opens in Foxglove's 3D panel, to
`fleetloc/<fleet>/<robot>/pose` (`foxglove.PoseInFrame`, the robot in the reference frame, or in its
own `<robot>/odom` frame while unlinked) and `fleetloc/<fleet>/<robot>/ref_T_odom`
(`foxglove.FrameTransform` ref -> `<robot>/odom`, once linked).

Durability (docs/architecture.md §8): files are written unchunked and flushed to the OS after every
record, so a `kill -9` of the writer loses nothing whose write call returned (the reader stops
cleanly at a torn last record); `fsync=True` also survives power loss, at a cost per record.
mcap's Writer writes each file's header, schema and channel records and its summary; the Message
records after a channel's first are packed here (`McapLog._append_message`: the same bytes and
statistics, a quarter of the Writer's per-message cost).

Files: `<prefix>-<start_ns>-<n>.mcap` in the directory, `start_ns` the log's opening time
(zero-padded to 20 digits, and later than every existing file's, so a clock step back cannot reorder
sessions) and `n` the roll-over index (6 digits). A file is closed with a proper summary and footer
and the next one opened when it reaches `max_bytes` or is older than `max_age_s`. Durable order: the
file sequence (start_ns, n) then record order is exactly the order the writer was called in, which
the server makes its apply order; `fleetloc.transports.mcap_read` reads it back in that order.

Integrity (`fleetloc.transports.log_integrity`): each Message record is followed by a Check record
(a CRC32 of the record and the writer's running record and observation counts), because MCAP's own
CRCs cover chunks and whole closed files, neither of which a per-record-flushed log has; each file is
created under a temporary name and renamed once its header and FILE_START_METADATA counts are on
disk, so an empty log file is always damage, and ends with FILE_END_METADATA (its counts, and whether
the log rolled over to a next file).

The writer is thread-safe (one lock around each record). A failing write (disk full) raises the
OSError: the caller must then not acknowledge or apply the observation. The file it failed in is
abandoned (it may end inside that record: a torn tail) and the next write starts a new file, so a
failure never leaves a torn record in the middle of a file. The failed record may still have
reached the file whole (then a recovery applies it although it was never acknowledged: at least
once, which the (robot, boot_id, seq) de-duplication makes harmless).
"""

from __future__ import annotations

import json
import math
import os
import re
import struct
import threading
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import IO

import orjson
from mcap.opcode import Opcode
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from fleetloc.estimator.types import RobotEstimate
from fleetloc.factors import codec
from fleetloc.factors.base import Observation
from fleetloc.factors.errors import FleetlocError, ValidationError
from fleetloc.transports import foxglove
from fleetloc.transports.log_integrity import (CHECKS_LIBRARY, FILE_END_METADATA, FILE_START_METADATA, channel_seed,
                                               check_record)
from fleetloc.transports.mcap_read import (ESTIMATE_SCHEMA_NAME, FILE_RE, LogRecord, ReadStats, is_obs_topic,
                                           log_files, read_estimates, read_log, read_observations)
from fleetloc.transports.zenoh_keys import FleetKeys

__all__ = ["ESTIMATE_SCHEMA", "ESTIMATE_SCHEMA_NAME", "FILE_RE", "LogClosedError", "LogRecord", "McapLog",
           "ReadStats", "estimate_json", "log_files", "odom_frame", "pose_topic", "read_estimates", "read_log",
           "read_observations", "ref_T_odom_topic"]

MIB = 1024 * 1024
#: Bytes an MCAP Message record adds to its data: opcode (1) + record length (8) + channel_id (2) +
#: sequence (4) + log_time (8) + publish_time (8) (MCAP specification, "Message" record).
MESSAGE_RECORD_OVERHEAD = 31
#: The Message record's fixed part: opcode, record length (bytes after these 9), channel_id,
#: sequence, log_time, publish_time (little-endian, no padding: 31 bytes).
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_OPCODE = int(Opcode.MESSAGE)
#: (robot, kind) pairs whose observation topic and schema the log keeps (a fleet has a few per robot)
OBS_SPECS_MAX = 4096
PREFIX_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}\Z")  # \Z: `$` would let a trailing newline through


def _number_array(n: int, nullable: bool = False) -> dict:
    arr = {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n}
    return {"anyOf": [arr, {"type": "null"}]} if nullable else arr


def _matrix3(nullable: bool) -> dict:
    m = {"type": "array", "items": _number_array(3), "minItems": 3, "maxItems": 3}
    return {"anyOf": [m, {"type": "null"}]} if nullable else m


#: JSON Schema of `RobotEstimate.to_dict()`.
ESTIMATE_SCHEMA: dict = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": ESTIMATE_SCHEMA_NAME,
    "type": "object",
    "properties": {
        "kind": {"const": "estimate"},
        "schema_version": {"const": 1},
        "robot": {"type": "string"},
        "stamp_ns": {"type": "integer"},
        "xyt": _number_array(3),
        "cov_3x3": _matrix3(nullable=True),
        "ref_T_odom_xyt": _number_array(3, nullable=True),
        "ref_T_odom_cov_3x3": _matrix3(nullable=True),
        "linked": {"type": "boolean"},
        "stale": {"type": "boolean"},
        "n_obs": {"type": "integer"},
    },
    "required": ["kind", "schema_version", "robot", "stamp_ns", "xyt", "linked"],
    "additionalProperties": False,
}


def estimate_json(est: RobotEstimate) -> bytes:
    """`est.to_dict()` as UTF-8 JSON: the estimate's wire and log form (compact separators).

    orjson when every number is finite (about 10x cheaper than the json module: the server encodes
    one estimate per robot per step); otherwise the json module, which writes non-finite numbers as
    NaN/Infinity where orjson would write null, so such an estimate decodes as it always did."""
    d = est.to_dict()
    if math.isfinite(_sum_numbers(est)):  # a finite sum implies finite terms (overflow only takes the slow path)
        return orjson.dumps(d)
    return json.dumps(d, separators=(",", ":")).encode()


def _sum_numbers(est: RobotEstimate) -> float:
    """Sum of every float of an estimate (0 for absent fields): a cheap finiteness probe."""
    total = sum(est.xyt)  # plain sum: inf + -inf is nan and an overflow inf, both not finite
    for block in (est.cov_3x3, est.ref_T_odom_cov_3x3):
        if block is not None:
            total += sum(block[0]) + sum(block[1]) + sum(block[2])
    if est.ref_T_odom_xyt is not None:
        total += sum(est.ref_T_odom_xyt)
    return total


class LogClosedError(FleetlocError):
    """A write after `McapLog.close()`."""


def pose_topic(fleet: str, robot: str) -> str:
    """Topic of the robot's foxglove.PoseInFrame."""
    return f"{FleetKeys(fleet).prefix}/{robot}/pose"


def ref_T_odom_topic(fleet: str, robot: str) -> str:
    """Topic of the robot's foxglove.FrameTransform ref -> <robot>/odom."""
    return f"{FleetKeys(fleet).prefix}/{robot}/ref_T_odom"


def odom_frame(robot: str) -> str:
    """Name of a robot's odometry frame in the Foxglove transform tree."""
    return f"{robot}/odom"


class McapLog:
    """Append-only, rolling, crash-safe MCAP log of one fleet (see the module docstring).

    directory: created if missing; several logs may share it (they sort by start_ns)
    fleet:     fleet id (^[A-Za-z0-9_-]{1,64}$), the `<fleet>` chunk of every topic
    max_bytes: roll over to a new file once the current one has at least this many bytes
    max_age_s: roll over once the current file is this old [s] (checked at each write)
    fsync:     os.fsync after every record (power-loss safe; the default flush survives kill -9)
    prefix:    file-name prefix
    """

    def __init__(self, directory: str | Path, fleet: str, *, max_bytes: int = 64 * MIB, max_age_s: float = 3600.0,
                 fsync: bool = False, prefix: str = "fleetloc") -> None:
        self.keys = FleetKeys(fleet)
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes <= 0:
            raise ValidationError("max_bytes", max_bytes, "must be a positive integer")
        if not (isinstance(max_age_s, (int, float)) and max_age_s > 0):
            raise ValidationError("max_age_s", max_age_s, "must be a positive number of seconds")
        if not isinstance(prefix, str) or not PREFIX_RE.match(prefix):
            raise ValidationError("prefix", prefix, f"must match {PREFIX_RE.pattern}")
        self.fleet = fleet
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.max_bytes = max_bytes
        self.max_age_s = float(max_age_s)
        self.fsync = fsync
        self.prefix = prefix
        existing = [int(FILE_RE.match(p.name)["start_ns"]) for p in log_files(self.directory)]
        self.start_ns = max([time.time_ns(), *(s + 1 for s in existing)])
        self.paths: list[Path] = []
        self.records_written = 0
        self.observations_written = 0  # records on observation topics (the Check records' obs_count)
        self._lock = threading.Lock()
        self._fh: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._size = 0  # bytes in the current file, tracked (a tell() per record is an lseek syscall)
        self._opened_at = 0.0
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._stats = None  # the current Writer's Statistics, which its summary is written from
        self._seeds: dict[int, tuple[int, bool]] = {}  # channel id -> (log_integrity.channel_seed, observation?)
        self._obs_specs: dict[tuple[str, str], tuple[str, str, Callable[[], dict]]] = {}  # (topic, schema)
        self._closed = False
        self._open_next()

    # ----------------------------------------------------------------- files
    @property
    def path(self) -> Path:
        """The file being written."""
        return self.paths[-1]

    def _open_next(self) -> None:
        """Open the next file: written under a temporary name (which log_files ignores) until its
        header is with the OS, then renamed, so a log file never exists without its header."""
        path = self.directory / f"{self.prefix}-{self.start_ns:020d}-{len(self.paths):06d}.mcap"
        tmp = path.with_name(f".{path.name}.tmp")
        fh = open(tmp, "xb")
        try:
            writer = Writer(fh, use_chunking=False, compression=CompressionType.NONE, enable_data_crcs=False)
            writer.start(profile="", library=CHECKS_LIBRARY)
            writer.add_metadata(FILE_START_METADATA, self._counts())
            fh.flush()
            if self.fsync:
                os.fsync(fh.fileno())
            os.rename(tmp, path)
            if self.fsync:
                _fsync_dir(self.directory)
        except BaseException:
            fh.close()
            tmp.unlink(missing_ok=True)
            raise
        self._fh, self._writer = fh, writer
        # the Statistics the summary is written from: mcap 1.x keeps it private (see _append_message);
        # without it (another mcap version) every record goes through Writer.add_message
        self._stats = getattr(writer, "_Writer__statistics", None)
        self._size = fh.tell()
        self._opened_at = time.monotonic()
        self._schemas, self._channels, self._seq, self._seeds = {}, {}, {}, {}
        self.paths.append(path)

    def _finish_current(self, next_: str) -> None:
        """Close the current file with its file-end counts (`next_`: "rolled" or "closed"), summary
        and footer."""
        if self._writer is None:
            return
        self._writer.add_metadata(FILE_END_METADATA, {"next": next_, **self._counts()})
        self._writer.finish()
        self._fh.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())
        self._fh.close()
        self._writer = self._fh = None

    def _counts(self) -> dict[str, str]:
        """The running counts a file's start and end Metadata records carry (log_integrity)."""
        return {"records": str(self.records_written), "observations": str(self.observations_written)}

    def _maybe_roll(self) -> None:
        if self._writer is None:  # the last file was abandoned after a failed write
            self._open_next()
        elif self._size >= self.max_bytes or time.monotonic() - self._opened_at >= self.max_age_s:
            self._finish_current("rolled")
            self._open_next()

    def _abandon_current(self) -> None:
        """After a failed write the file may end inside a record: never append to it again (the reader
        sees a torn tail there, not corruption in the middle); the next write opens a new file."""
        fh, self._writer, self._fh = self._fh, None, None
        if fh is not None:
            try:
                fh.close()
            except OSError:
                pass

    # --------------------------------------------------------------- records
    def _channel(self, topic: str, schema_name: str, schema: dict | Callable[[], dict]) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                body = schema() if callable(schema) else schema
                sid = self._writer.register_schema(schema_name, SchemaEncoding.JSONSchema,
                                                   json.dumps(body, separators=(",", ":")).encode())
                self._schemas[schema_name] = sid
            cid = self._writer.register_channel(topic, MessageEncoding.JSON, sid)
            self._channels[topic] = cid
            self._seeds[cid] = (channel_seed(topic, schema_name), is_obs_topic(topic))
        return cid

    def write_record(self, topic: str, data: bytes | dict, *, schema_name: str, schema: dict | Callable[[], dict],
                     log_time_ns: int | None = None) -> None:
        """Append one JSON message on `topic` (registering the channel/schema in this file on first use),
        then flush (and fsync if asked). Returns only once the bytes are with the OS.

        data:   a dict (JSON-encoded here, NaN refused) or the already encoded UTF-8 JSON bytes
        schema: the channel's JSON Schema, or a function returning it (called once per file)
        """
        payload = data if isinstance(data, bytes) else json.dumps(data, separators=(",", ":"),
                                                                   allow_nan=False).encode()
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        if t < 0:
            raise ValidationError("log_time_ns", log_time_ns, "must be >= 0")
        with self._lock:
            if self._closed:
                raise LogClosedError(f"McapLog {self.directory} is closed")
            try:
                self._maybe_roll()
                cid = self._channels.get(topic)
                if cid is None or self._stats is None:  # registering a channel: the Writer writes it
                    cid = self._channel(topic, schema_name, schema)
                    seq = self._seq.get(cid, 0)
                    self._writer.add_message(channel_id=cid, log_time=t, data=payload, publish_time=t, sequence=seq)
                    head = _MESSAGE_HEAD.pack(_MESSAGE_OPCODE, MESSAGE_RECORD_OVERHEAD - 9 + len(payload), cid, seq,
                                              t, t)
                    self._fh.write(self._check(cid, head, payload))
                    self._size = self._fh.tell()
                else:
                    seq = self._seq[cid]
                    self._append_message(cid, seq, t, payload)
                self._fh.flush()
                if self.fsync:
                    os.fsync(self._fh.fileno())
            except BaseException:
                self._abandon_current()
                raise
            self._seq[cid] = (seq + 1) & 0xFFFFFFFF
            self.records_written += 1
            self.observations_written += self._seeds[cid][1]

    def _check(self, cid: int, head: bytes, payload: bytes) -> bytes:
        """The Check record of the Message record `head + payload` on channel `cid`, about to be the
        next record."""
        seed, is_obs = self._seeds[cid]
        return check_record(seed, head, payload, self.records_written, self.observations_written + is_obs, is_obs)

    def _append_message(self, cid: int, seq: int, t: int, payload: bytes) -> None:
        """One MCAP Message record on an already registered channel, written straight to the file:
        the bytes `Writer.add_message` writes for an unchunked file (header + data; this Writer
        computes no data-section CRC), and the summary statistics it keeps (message count and time
        range, per-channel counts), at ~1/4 of its cost (it builds a Message object and a BytesIO
        record per call). Only called with the Writer's record buffer empty (every Writer call that
        fills it, schema and channel registration, is followed by its add_message here)."""
        head = _MESSAGE_HEAD.pack(_MESSAGE_OPCODE, MESSAGE_RECORD_OVERHEAD - 9 + len(payload), cid, seq, t, t)
        check = self._check(cid, head, payload)
        self._fh.write(head)
        self._fh.write(payload)
        self._fh.write(check)
        self._size += MESSAGE_RECORD_OVERHEAD + len(payload) + len(check)
        st = self._stats
        st.message_start_time = min(t, st.message_start_time) if st.message_count else t
        st.message_end_time = max(t, st.message_end_time)
        st.channel_message_counts[cid] += 1
        st.message_count += 1

    def write_observation(self, obs: Observation, *, payload: bytes | None = None,
                          log_time_ns: int | None = None) -> None:
        """Log one (already validated) observation on `fleetloc/<fleet>/<robot>/obs/<kind>`.

        payload:     the wire bytes `obs` was decoded from, logged as received (decoding them gives
                     `obs` again; saves re-encoding on the server's hot path); default codec.encode(obs)
        log_time_ns: MCAP log (and publish) time, default the wall clock now [ns since the Unix epoch].
        """
        spec = self._obs_specs.get((obs.robot, obs.KIND))
        if spec is None:  # built once per (robot, kind): the server logs every observation
            if len(self._obs_specs) >= OBS_SPECS_MAX:
                self._obs_specs.clear()
            spec = self._obs_specs[(obs.robot, obs.KIND)] = (
                self.keys.obs(obs.robot, obs.KIND), f"fleetloc.{obs.KIND}", partial(codec.json_schema, obs.KIND))
        topic, schema_name, schema = spec
        self.write_record(topic, codec.encode(obs) if payload is None else payload, schema_name=schema_name,
                          schema=schema, log_time_ns=log_time_ns)

    def write_estimate(self, est: RobotEstimate, *, frame_ref: str = "ref", log_time_ns: int | None = None,
                       payload: bytes | None = None) -> None:
        """Log a published estimate as fleetloc JSON plus Foxglove PoseInFrame (and FrameTransform
        `frame_ref` -> `<robot>/odom` once ref_T_odom is known); message timestamps are est.stamp_ns.

        payload: `estimate_json(est)`, logged as given, when the caller has it (the server encoded it to
                 publish it); default `est.to_dict()` encoded here (NaN refused, as for every dict record)."""
        t = time.time_ns() if log_time_ns is None else log_time_ns
        self.write_record(self.keys.estimate(est.robot), est.to_dict() if payload is None else payload,
                          schema_name=ESTIMATE_SCHEMA_NAME,
                          schema=ESTIMATE_SCHEMA, log_time_ns=t)
        frame = frame_ref if est.linked else odom_frame(est.robot)
        self.write_record(pose_topic(self.fleet, est.robot), foxglove.pose_in_frame(est.stamp_ns, frame, est.xyt),
                          schema_name=foxglove.POSE_IN_FRAME, schema=foxglove.SCHEMAS[foxglove.POSE_IN_FRAME],
                          log_time_ns=t)
        if est.ref_T_odom_xyt is not None:
            msg = foxglove.frame_transform(est.stamp_ns, frame_ref, odom_frame(est.robot), est.ref_T_odom_xyt)
            self.write_record(ref_T_odom_topic(self.fleet, est.robot), msg, schema_name=foxglove.FRAME_TRANSFORM,
                              schema=foxglove.SCHEMAS[foxglove.FRAME_TRANSFORM], log_time_ns=t)

    # ------------------------------------------------------------- lifecycle
    def close(self) -> None:
        """Finish the current file with its summary and footer (idempotent)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._finish_current("closed")

    def __enter__(self) -> "McapLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _fsync_dir(directory: Path) -> None:
    """Make a new file's directory entry durable (POSIX)."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
