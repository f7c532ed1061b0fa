"""The log's control records (transports.control_records): versioned, older versions read, and loud
about what this code does not know, in a real MCAP log read back by the server's recovery."""

from __future__ import annotations

import re

import pytest

from fleetloc.transports.control_records import QUARANTINE, SESSION, STEP, ControlRecordError
from fleetloc.transports.sessions import read_sessions
from fleetloc.transports.wal import Wal, wal_events


def test_each_kind_writes_its_version_and_reads_it_back() -> None:
    for kind, fields in ((STEP, {"watermark_ns": 5}), (SESSION, {"session": 2, "mode": "new"}),
                         (QUARANTINE, {"watermark_ns": 5, "why": "x", "observations": [["r1", "b", 3]]})):
        rec = kind.record(**fields)
        assert rec["version"] == kind.version == 2
        assert kind.read(rec) == fields
        assert kind.read(fields) == fields  # version 1: the same fields, no version key
        assert kind.schema["properties"]["version"] == {"const": kind.version}
    with pytest.raises(ValueError, match="unknown"):
        STEP.record(watermark_ns=1, extra=2)  # the writer cannot invent a field either


@pytest.mark.parametrize("data, message", [
    ({"version": 3, "watermark_ns": 1}, "step record version 3 was written by a newer fleetloc"),
    ({"version": True, "watermark_ns": 1}, "step record version=True: must be a whole number"),
    ({"version": 2, "watermark_ns": 1, "lag_ns": 4}, "step record (version 2): unknown field(s) lag_ns"),
    ({"version": 2}, "step record (version 2): field(s) watermark_ns missing"),
    ([1, 2], "step record: not a JSON object"),
])
def test_what_this_code_cannot_read_faithfully_is_one_line(data, message) -> None:
    with pytest.raises(ControlRecordError, match=re.escape(message)) as err:
        STEP.read(data)
    assert "\n" not in str(err.value)


def test_a_log_with_an_unknown_control_field_is_refused_not_replayed_with_a_guess(tmp_path) -> None:
    with Wal(tmp_path / "old", "f") as wal:  # a version-1 log: steps and a session without versions
        wal.write_record(SESSION.topic, {"session": 1, "mode": "new"}, schema_name="fleetloc.session", schema={})
        wal.write_record(STEP.topic, {"watermark_ns": 7}, schema_name="fleetloc.step", schema={})
        wal.write_control(STEP, watermark_ns=9)
    assert list(wal_events(tmp_path / "old")) == [7, 9]
    assert [s.index for s in read_sessions(tmp_path / "old")] == [1]
    with Wal(tmp_path / "new", "f") as wal:
        wal.write_record(STEP.topic, {"version": 2, "watermark_ns": 7, "renamed_field": 1},
                         schema_name="fleetloc.step", schema={})
    with pytest.raises(ControlRecordError, match="renamed_field"):
        list(wal_events(tmp_path / "new"))
    with Wal(tmp_path / "q", "f") as wal:
        wal.write_record(QUARANTINE.topic, {"version": 2, "watermark_ns": 1, "why": "w"},
                         schema_name="fleetloc.quarantine", schema={})
    with pytest.raises(ControlRecordError, match="observations missing"):
        read_sessions(tmp_path / "q")
