"""Integrity of the write-ahead log: a checksum and a running count after every record, and how a
reader turns what it finds into "this file is damaged, N records lost".

Why a record of our own and not MCAP's CRCs: MCAP checksums chunks (Chunk.uncompressed_crc), the
whole data section (DataEnd.data_section_crc) and the summary, but not single messages. The log is
written unchunked and flushed after every record (a chunk would sit in memory until it is full:
everything in it lost to a `kill -9`, although acknowledged), and the data-section CRC exists only
once a file is closed and covers it whole (no use for a killed writer's file, and it cannot say
which record is bad). So after each Message record the writer appends a Check record, an MCAP
extension record (opcode CHECK_OPCODE in 0x80-0xFF, which the specification reserves for
applications and every MCAP reader skips: Foxglove and the `mcap` tools still open the files):

    record_index u64   records logged before this one by this writer (0, 1, 2, ... across its files)
    obs_count    u64   observation records logged up to and including this one
    is_obs       u8    1 if this record is an observation
    crc32        u32   zlib.crc32 of the channel's topic and schema name, the Message record's bytes
                       (opcode to payload) and the 17 bytes above

A changed byte anywhere in the message, its check, or its channel's topic or schema name fails the
CRC (the schema's body is not covered: nothing fleetloc reads back depends on it). The running counts make every
loss countable: the records between two intact ones are `record_index` minus the last intact one's
plus one, whatever happened between them (a middle file cut, emptied, garbled or deleted). Each file
also starts with a Metadata record FILE_START_METADATA {"records": R, "observations": O} (the counts
before its first record, so the loss before it is counted even if it holds no message) and ends with
FILE_END_METADATA {"next": "rolled" or "closed", "records": R, "observations": O}, so a last file
deleted after a roll-over, and checksum-failed records at the end of a closed file, are said too.
The counts are per writer
(one server run, a "session": one `<prefix>-<start_ns>` file group); a new session starts at 0.

What is normal: a torn tail (the file ends inside a record) on the last file of a session (a killed
writer), or on a file a failed write abandoned (then the next file continues the counts: nothing
lost). Files are created complete with their header (written under a temporary name, then renamed),
so an empty log file is never a writer's doing: it is damage. Files written without these checks
(header library without CHECKS_LIBRARY_TAG: an older server's) are read unchecked and noted as having
no checksums.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

from fleetloc.factors.errors import FleetlocError

#: the Check record's opcode (MCAP: 0x80-0xFF are reserved for application extensions)
CHECK_OPCODE = 0x80
#: body after opcode and length: record_index, obs_count, is_obs, crc32 (little-endian)
CHECK_BODY = struct.Struct("<QQBI")
#: the counted part of the body (what the CRC covers beside the message)
CHECK_COUNTS = struct.Struct("<QQB")
#: opcode, record length, then the body: one whole Check record
CHECK_RECORD = struct.Struct("<BQQQBI")
#: a file whose MCAP Header.library contains this tag has a Check record after every message
CHECKS_LIBRARY_TAG = "record-checks/1"
CHECKS_LIBRARY = f"fleetloc; {CHECKS_LIBRARY_TAG}"
#: name of the Metadata record written after a file's header: the counts before its first record
FILE_START_METADATA = "fleetloc.file_start"
#: name of the Metadata record written before a file's footer: the counts after its last record
FILE_END_METADATA = "fleetloc.file_end"


class DamagedLogError(FleetlocError):
    """The log lost records it had acknowledged (one line: which file, what, how many)."""


@dataclass(frozen=True)
class RecordCheck:
    """A decoded Check record (see the module docstring)."""

    record_index: int
    obs_count: int
    is_obs: bool
    crc: int


def channel_seed(topic: str, schema_name: str) -> int:
    """The CRC a channel's messages start from: a changed topic or schema name fails them too."""
    return zlib.crc32(f"{topic}\0{schema_name}".encode())


def check_record(seed: int, head: bytes, payload: bytes, record_index: int, obs_count: int, is_obs: bool) -> bytes:
    """The Check record that follows the Message record `head + payload` (opcode to payload) on the
    channel whose channel_seed is `seed`."""
    counts = CHECK_COUNTS.pack(record_index, obs_count, int(is_obs))
    crc = zlib.crc32(counts, zlib.crc32(payload, zlib.crc32(head, seed)))
    return CHECK_RECORD.pack(CHECK_OPCODE, CHECK_BODY.size, record_index, obs_count, int(is_obs), crc)


def crc_matches(seed: int, head: bytes, payload: bytes, check: RecordCheck) -> bool:
    """Whether `check` is the Check of the Message record `head + payload` on the channel of `seed`."""
    counts = CHECK_COUNTS.pack(check.record_index, check.obs_count, int(check.is_obs))
    return zlib.crc32(counts, zlib.crc32(payload, zlib.crc32(head, seed))) == check.crc


def read_check(body: bytes) -> RecordCheck:
    """A Check record's body (struct.error if it is not CHECK_BODY.size bytes)."""
    index, obs, is_obs, crc = CHECK_BODY.unpack(body)
    return RecordCheck(index, obs, bool(is_obs), crc)


@dataclass(frozen=True)
class Damage:
    """Damage found in a log: where, what, and what was lost (None: an unknown number)."""

    path: str
    what: str
    lost_records: int | None
    lost_observations: int | None

    @property
    def lost_acknowledged(self) -> bool:
        """Whether observations (acknowledged data) were, or may have been, lost."""
        return self.lost_observations is None or self.lost_observations > 0

    def line(self) -> str:
        """`<file>: <what>: <what was lost>` on one line."""
        from pathlib import Path

        return f"{Path(self.path).name}: {self.what}: {lost_text(self.lost_records, self.lost_observations)}"


def lost_text(records: int | None, observations: int | None) -> str:
    if records is None:
        return "an unknown number of records lost"
    if records == 0:
        return "no records lost"
    obs = "unknown" if observations is None else f"{observations:,}"
    return f"{records:,} record{'s' if records != 1 else ''} lost ({obs} of them observations)"


class SessionCheck:
    """Counts the loss in one session's records (one writer's files, in order) from the running
    counts of the intact ones. Suspicious things the reader meets (a middle file cut, a bad
    checksum, a missing file) wait in `pending` until the next intact record says how many records
    went with them; what is still pending at the end of the session lost an unknown number."""

    def __init__(self, known_start: bool = True) -> None:
        self.next_index: int | None = 0 if known_start else None  # record_index the next record should have
        self.obs_seen = 0  # obs_count of the last intact record
        self.pending: list[tuple[str, str, bool]] = []  # (path, what, said even when nothing was lost)
        self.found: list[Damage] = []  # damage whose count is known, not yet taken by the reader

    def suspect(self, path: str, what: str, *, always: bool = False) -> None:
        """Something that lost records if the counts say so (`always`: said even when they do not)."""
        self.pending.append((path, what, always))

    def intact(self, path: str, check: RecordCheck) -> None:
        """An intact record (its checksum matched): the records since the last intact one are lost."""
        obs_before = check.obs_count - int(check.is_obs)
        self._resolve(path, check.record_index, obs_before, "records missing before an intact one")
        self.next_index = max(self.next_index or 0, check.record_index + 1)
        self.obs_seen = max(self.obs_seen, check.obs_count)

    def boundary(self, path: str, records: int, observations: int) -> None:
        """A file start's or end's counts: every record before `records` should have been seen."""
        self._resolve(path, records, observations, "records missing before the file's end")
        self.next_index = max(self.next_index or 0, records)
        self.obs_seen = max(self.obs_seen, observations)

    def finish(self) -> None:
        """End of the session: whatever is still pending lost an unknown number of records."""
        self.found.extend(Damage(p, what, None, None) for p, what, _ in self.pending)
        self.pending = []

    def take(self) -> list[Damage]:
        found, self.found = self.found, []
        return found

    def _resolve(self, path: str, index: int, obs_before: int, what_if_unexplained: str) -> None:
        if self.next_index is None:  # a single file read alone: its first record starts the count
            self.next_index, self.obs_seen = index, obs_before
        lost, lost_obs = index - self.next_index, obs_before - self.obs_seen
        if lost > 0 and not self.pending:
            self.pending.append((path, what_if_unexplained, True))
        if lost > 0 or any(always for *_, always in self.pending):
            p, what, _ = self.pending[0]
            rest = len(self.pending) - 1
            what = what + (f" (and {rest} more problem{'s' if rest > 1 else ''} before the next intact record)"
                           if rest else "")
            self.found.append(Damage(p, what, max(lost, 0), max(lost_obs, 0)))
        self.pending = []
