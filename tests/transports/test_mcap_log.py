"""The MCAP write-ahead log: round trip of every kind, roll-over, kill -9, torn tails, corruption."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader
from mcap.records import Footer
from mcap.stream_reader import StreamReader

from fleetloc.factors import codec
from fleetloc.factors.base import diag
from fleetloc.factors.bearing import Bearing
from fleetloc.factors.errors import DecodeError, FleetlocError, ValidationError
from fleetloc.factors.landmark_position import LandmarkPosition
from fleetloc.factors.odometry import Odometry
from fleetloc.factors.range import Range
from fleetloc.factors.range_bearing import RangeBearing
from fleetloc.factors.relative_pose import RelativePose
from fleetloc.factors.relative_position import RelativePosition
from fleetloc.transports.mcap_log import LogClosedError, McapLog, ReadStats, log_files, read_log, read_observations


def make_obs(kind: str, i: int, robot: str = "r1"):
    """A valid observation of `kind`, different for each i."""
    c = dict(robot=robot, stamp_ns=1_000_000 * (i + 1), seq=i, boot_id="b7")
    t = dict(target="r2", target_kind="robot")
    x = 0.01 * i
    if kind == "odometry":
        start = c["stamp_ns"] - 500
        if i % 2:
            return Odometry(**c, start_ns=start, twist=(0.3 + x, 0.0, -0.1), twist_psd_3x3=diag(0.1, 0.01, 0.2))
        return Odometry(**c, start_ns=start, delta_xyt=(x, -x, 0.05), delta_cov_3x3=diag(0.01, 0.02, 0.03))
    if kind == "range":
        return Range(**c, **t, range_m=2.0 + x, sigma_m=0.1)
    if kind == "bearing":
        return Bearing(**c, target="L3", target_kind="landmark", bearing_rad=-0.5 + x, sigma_rad=0.02)
    if kind == "range_bearing":
        return RangeBearing(**c, **t, range_m=1.5 + x, bearing_rad=0.25, sigma_range_m=0.05, sigma_bearing_rad=0.01)
    if kind == "relative_pose":
        return RelativePose(**c, **t, pose_xyt=(1.0, x, 0.3), cov_3x3=((0.02, 0.001, 0.0), (0.001, 0.03, 0.0),
                                                                       (0.0, 0.0, 0.01)))
    if kind == "relative_position":
        return RelativePosition(**c, **t, xy_m=(x, 2.0), cov_2x2=((0.01, 0.002), (0.002, 0.02)))
    if kind == "landmark_position":
        return LandmarkPosition(**c, landmark=f"L{i}", xy_m=(x, 1.0), cov_2x2=diag(0.001, 0.002))
    raise KeyError(kind)


def all_kinds(n: int) -> list:
    return [make_obs(k, i) for i in range(n) for k in sorted(codec.KINDS)]


def test_every_kind_round_trips_with_its_schema(tmp_path: Path) -> None:
    written = all_kinds(6)
    assert {o.KIND for o in written} == set(codec.KINDS)
    with McapLog(tmp_path, "fleetA") as log:
        for j, obs in enumerate(written):
            log.write_observation(obs, log_time_ns=10_000 + j)
    assert list(read_observations(tmp_path)) == written
    assert [r.log_time_ns for r in read_log(tmp_path)] == [10_000 + j for j in range(len(written))]
    # the closed file has a summary; every channel is json with the kind's JSON Schema
    (path,) = log_files(tmp_path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(written)
        by_topic = {ch.topic: (ch, summary.schemas[ch.schema_id]) for ch in summary.channels.values()}
        for kind in codec.KINDS:
            ch, schema = by_topic[f"fleetloc/fleetA/r1/obs/{kind}"]
            assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
            assert schema.name == f"fleetloc.{kind}" and json.loads(schema.data) == codec.json_schema(kind)
        for _, channel, message in reader.iter_messages():
            jsonschema.validate(json.loads(message.data), json.loads(summary.schemas[channel.schema_id].data))


def test_rollover_by_size_keeps_order_and_closes_files(tmp_path: Path) -> None:
    written = all_kinds(30)
    with McapLog(tmp_path, "f", max_bytes=4096) as log:
        for obs in written:
            log.write_observation(obs)
    files = log_files(tmp_path)
    assert len(files) >= 5 and files == log.paths
    assert list(read_observations(tmp_path)) == written
    for p in files:  # each file stands alone: its own schemas and channels, a footer, a bounded data section
        footer = list(StreamReader(str(p)).records)[-1]
        assert isinstance(footer, Footer) and footer.summary_start <= 4096 + 2048
        with open(p, "rb") as f:
            assert make_reader(f).get_summary().statistics.message_count > 0
    # one file read on its own gives a contiguous piece of the stream
    second = list(read_observations(files[1]))
    start = written.index(second[0])
    assert second == written[start:start + len(second)]


def test_rollover_by_age_and_sessions_sort_after_earlier_ones(tmp_path: Path) -> None:
    first = all_kinds(2)
    with McapLog(tmp_path, "f", max_age_s=0.05) as log:
        for obs in first:
            log.write_observation(obs)
            time.sleep(0.02)
    assert len(log.paths) >= 3
    later = [make_obs("range", 100 + i) for i in range(3)]
    with McapLog(tmp_path, "f") as log2:  # a restart: new session, files sort after the first's
        assert log2.start_ns > log.start_ns
        for obs in later:
            log2.write_observation(obs)
    assert list(read_observations(tmp_path)) == first + later


def test_bad_arguments_and_closed_log(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        McapLog(tmp_path, "bad/fleet")
    with pytest.raises(ValidationError):
        McapLog(tmp_path, "f", max_bytes=0)
    with pytest.raises(ValidationError):
        McapLog(tmp_path, "f", max_age_s=-1.0)
    log = McapLog(tmp_path, "f")
    log.close()
    log.close()
    with pytest.raises(LogClosedError):
        log.write_observation(make_obs("range", 0))
    with pytest.raises(FleetlocError):
        list(read_log(tmp_path / "missing"))


CHILD = r"""
import sys
from fleetloc.factors.range import Range
from fleetloc.transports.mcap_log import McapLog
log = McapLog(sys.argv[1], "kill", fsync=False)
print("ready", flush=True)
i = 0
while True:
    log.write_observation(Range(robot="r1", target="r2", stamp_ns=1000 + i, seq=i, range_m=1.0 + i, sigma_m=0.1))
    print(i, flush=True)
    i += 1
"""


def test_sigkill_mid_stream_loses_nothing_acknowledged(tmp_path: Path) -> None:
    for attempt, n_before_kill in enumerate((50, 400)):
        d = tmp_path / f"run{attempt}"
        child = subprocess.Popen([sys.executable, "-c", CHILD, str(d)], stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout.readline().strip() == "ready"
            acked = [int(child.stdout.readline()) for _ in range(n_before_kill)]
            os.kill(child.pid, signal.SIGKILL)
        finally:
            child.kill()
            child.wait(timeout=10)
        stats = ReadStats()
        seqs = [o.seq for o in read_observations(d, stats=stats)]
        assert seqs == list(range(len(seqs)))  # a prefix of what was written, in order
        assert len(seqs) >= acked[-1] + 1
        assert not stats.skipped and stats.files == 1


def test_torn_tail_at_every_cut_reads_a_prefix(tmp_path: Path) -> None:
    written = [make_obs("relative_pose", i) for i in range(8)]
    log = McapLog(tmp_path / "w", "f")
    for obs in written:
        log.write_observation(obs)
    full = log.path.read_bytes()  # the file as a killed writer leaves it: no footer
    log.close()
    cut = tmp_path / "cut.mcap"
    counts = []
    for n in range(0, len(full) + 1, 3):
        cut.write_bytes(full[:n])
        stats = ReadStats()
        got = list(read_observations(cut, stats=stats))
        assert got == written[:len(got)]
        assert not stats.skipped and len(stats.torn) <= 1
        counts.append(len(got))
    assert counts == sorted(counts) and counts[0] == 0 and counts[-1] == len(written) - (len(full) % 3 != 0)


def test_zero_byte_file_and_empty_directory(tmp_path: Path) -> None:
    assert list(read_observations(tmp_path)) == []
    empty = tmp_path / "fleetloc-00000000000000000001-000000.mcap"
    empty.write_bytes(b"")
    stats = ReadStats()
    assert list(read_observations(tmp_path, stats=stats)) == []
    assert stats.files == 1 and stats.torn == [(str(empty), 0)]
    # an empty file from a writer killed at start does not hide the later session's data
    with McapLog(tmp_path, "f") as log:
        log.write_observation(make_obs("bearing", 1))
    assert [o.seq for o in read_observations(tmp_path)] == [1]


def test_corrupt_record_raises_with_file_and_offset_or_is_skipped(tmp_path: Path) -> None:
    good = [make_obs("range", i) for i in range(3)]
    with McapLog(tmp_path, "f") as log:
        log.write_observation(good[0])
        bad = codec.to_dict(make_obs("range", 9)) | {"sigma_m": -1.0}  # refused by validation
        log.write_record("fleetloc/f/r1/obs/range", bad, schema_name="fleetloc.range",
                         schema=codec.json_schema("range"))
        log.write_observation(good[1])
        log.write_record("fleetloc/f/r9/obs/range", codec.to_dict(good[2]), schema_name="fleetloc.range",
                         schema=codec.json_schema("range"))  # topic names another robot
        log.write_record("fleetloc/f/r1/obs/range", b"{not json", schema_name="fleetloc.range", schema={})
        log.write_observation(good[2])
    path = log.path
    with pytest.raises(DecodeError) as err:
        list(read_observations(tmp_path))
    offset = int(str(err.value).split(" at byte ")[1].split(":")[0])
    assert str(path) in str(err.value) and "sigma_m" in str(err.value)
    assert path.read_bytes()[offset] == 0x05  # the offset is the Message record's opcode
    stats = ReadStats()
    assert list(read_observations(tmp_path, strict=False, stats=stats)) == good
    assert len(stats.skipped) == 3
    assert "does not match" in stats.skipped[1][2] and "not JSON" in stats.skipped[2][2]


def test_unreadable_bytes_in_a_file_are_corruption_not_a_torn_tail(tmp_path: Path) -> None:
    with McapLog(tmp_path / "w", "f") as log:
        for i in range(4):
            log.write_observation(make_obs("range", i))
    data = bytearray(log.path.read_bytes())
    first = next(read_log(log.path))
    data[first.offset] = 0x05
    data[first.offset + 1:first.offset + 9] = (2**40).to_bytes(8, "little")  # absurd record length
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(DecodeError, match="unreadable MCAP record"):
        list(read_observations(bad))
    stats = ReadStats()
    assert list(read_observations(bad, strict=False, stats=stats)) == []
    assert len(stats.skipped) == 1
    shutil.rmtree(tmp_path / "w")


class _FailingFile:
    """A file whose next write puts half its bytes on disk, then fails like a full disk."""

    def __init__(self, fh) -> None:
        self._fh, self.fail = fh, False

    def write(self, data: bytes) -> int:
        if self.fail:
            self.fail = False
            self._fh.write(bytes(data)[: len(data) // 2])
            raise OSError(28, "No space left on device")
        return self._fh.write(data)

    def __getattr__(self, name):
        return getattr(self._fh, name)


def failing_log_files(monkeypatch) -> list["_FailingFile"]:
    """Make every file McapLog creates a _FailingFile (its writes can be made to fail); returns them,
    in the order they are created."""
    import fleetloc.transports.mcap_log as mcap_log

    files: list[_FailingFile] = []
    real_open = open

    def failing_open(path, mode="r", *args, **kwargs):
        fh = real_open(path, mode, *args, **kwargs)
        if "x" in mode:
            files.append(_FailingFile(fh))
            return files[-1]
        return fh

    monkeypatch.setattr(mcap_log, "open", failing_open, raising=False)
    return files


def test_a_failed_write_abandons_its_file_so_no_torn_record_sits_mid_file(tmp_path: Path, monkeypatch) -> None:
    files = failing_log_files(monkeypatch)
    written = [make_obs("range", i) for i in range(6)]
    log = McapLog(tmp_path, "f")
    for obs in written[:3]:
        log.write_observation(obs)
    files[-1].fail = True
    with pytest.raises(OSError):
        log.write_observation(make_obs("range", 99))
    for obs in written[3:]:
        log.write_observation(obs)
    log.close()
    monkeypatch.undo()
    assert len(log.paths) == 2
    stats = ReadStats()
    assert list(read_observations(tmp_path, stats=stats)) == written  # the failed one is not there (torn)
    assert not stats.skipped and [p for p, _ in stats.torn] == [str(log.paths[0])]
