"""Log integrity: a damaged write-ahead log is found, counted and refused (transports.log_integrity).

One real server on 127.0.0.1 writes a rolling log of a simulated team (module fixture); each test
damages a copy of it as a disk or an operator can (a middle file cut in half, an empty last file, a changed
digit, a deleted file) and restarts a real server, `fleetloc serve` or `fleetloc replay` on it.
"""

from __future__ import annotations

import logging
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from live_helpers import FLEET, clients, endpoint_of, scene, server, wait_until
from test_mcap_log import failing_log_files, make_obs
from fleetloc.estimator.fusion import FusionCore
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors import codec
from fleetloc.tools.cli import main
from fleetloc.transports.log_integrity import DamagedLogError
from fleetloc.transports.mcap_log import McapLog
from fleetloc.transports.mcap_read import ReadStats, log_files, read_log, read_observations
from fleetloc.transports.streamer import robots_of, stream
from fleetloc.transports.wal import replay_wal
from fleetloc.transports.zenoh_session import free_tcp_endpoint

LOG_MAX_BYTES = 60_000  # a few files for the team below


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """(log directory, scene, observations acknowledged): a real server's rolling log, closed cleanly."""
    sc = scene(n=3, duration_s=12.0, seed=2)
    log_dir = tmp_path_factory.mktemp("integrity") / "log"
    with server(log_dir, sc, log_max_bytes=LOG_MAX_BYTES) as srv:
        cs = clients(endpoint_of(srv), robots_of(sc.observations))
        try:
            stream(sc.observations, cs, speed=50.0)
            assert all(c.wait_acked(30.0) for c in cs.values())
            assert srv.wait_idle(20.0)
        finally:
            for c in cs.values():
                c.close()
    files = log_files(log_dir)
    assert len(files) >= 5, files  # rolled over: there are middle files to damage
    assert len(list(read_observations(log_dir))) == len(sc.observations)
    return log_dir, sc, len(sc.observations)


def _copy(pristine, tmp_path: Path) -> tuple[Path, list[Path], list[Path]]:
    """A copy of the pristine log: (directory, its files, the pristine files in the same order)."""
    src = pristine[0]
    dst = tmp_path / "log"
    shutil.copytree(src, dst)
    return dst, log_files(dst), log_files(src)


def _obs_in(path: Path) -> int:
    return len(list(read_observations(path)))


def _refusal(log_dir: Path, sc) -> str:
    """A real server started on the log: refused; the error's text."""
    with pytest.raises(DamagedLogError) as err:
        server(log_dir, sc).stop()
    text = str(err.value)
    assert "\n" not in text and "--accept-damaged-log" in text, text
    return text


def _cut_middle_in_half(files, originals) -> tuple[Path, int]:
    """Cut the log's middle file in half; returns it and how many observations that lost."""
    middle = files[len(files) // 2]
    data = middle.read_bytes()
    middle.write_bytes(data[:len(data) // 2])
    return middle, _obs_in(originals[len(files) // 2]) - _obs_in(middle)


def test_a_middle_file_cut_in_half_is_refused_with_the_number_lost(pristine, tmp_path):
    log_dir, files, originals = _copy(pristine, tmp_path)
    middle, lost = _cut_middle_in_half(files, originals)  # counted by reading, not by the checks
    assert lost > 10
    text = _refusal(log_dir, pristine[1])
    assert middle.name in text and "ends without its footer" in text and f"({lost:,} of them observations)" in text


def test_an_empty_last_file_is_refused_and_said(pristine, tmp_path):
    log_dir, files, _ = _copy(pristine, tmp_path)
    files[-1].write_bytes(b"")
    text = _refusal(log_dir, pristine[1])
    assert files[-1].name in text and "is empty" in text and "unknown number of records lost" in text


def _garble_framing(path: Path, record: int) -> None:
    """Overwrite the opcode and length of the file's `record`-th message: the rest of the file unreadable."""
    offset = [r.offset for r in read_log(path)][record]
    data = bytearray(path.read_bytes())
    data[offset:offset + 9] = b"\xff" * 9
    path.write_bytes(bytes(data))


def test_a_garbled_middle_file_is_refused_with_the_number_lost(pristine, tmp_path):
    log_dir, files, originals = _copy(pristine, tmp_path)
    _garble_framing(files[1], 10)
    lost = _obs_in(originals[1]) - sum("/obs/" in r.topic for r in list(read_log(originals[1]))[:10])
    text = _refusal(log_dir, pristine[1])
    assert files[1].name in text and "unreadable record" in text and f"({lost:,} of them observations)" in text


def test_a_garbled_last_file_is_said_and_counted_from_its_summary(tmp_path, caplog):
    with McapLog(tmp_path / "w", "f", max_bytes=4000) as log:
        i = 0
        while len(log.paths) < 3:  # past two roll-overs (a file holds about ten of these)
            log.write_observation(make_obs("range", i))
            i += 1
        for j in range(6):  # then six more: the last file has seven, its third garbled below
            log.write_observation(make_obs("range", i + j))
    last = log.paths[-1]
    in_last = _obs_in(last)
    _garble_framing(last, 2)  # nothing after it tells the count: the file's footer and summary do
    with pytest.raises(DamagedLogError, match=rf"{last.name}: unreadable record .*: {in_last - 2} records lost"):
        replay_wal(tmp_path / "w", FusionCore(GraphConfig()))
    # a last file of records that are not observations (a server's last estimates): said, not refused
    with McapLog(tmp_path / "e", "f", max_bytes=4000) as log:
        for i in range(30):
            log.write_observation(make_obs("range", i))
        log._finish_current("rolled")  # as a roll-over does, then the last file: estimates only
        log._open_next()
        for i in range(5):
            log.write_record("fleetloc/f/r1/estimate", {"n": i}, schema_name="fleetloc.estimate", schema={})
    _garble_framing(log.paths[-1], 0)
    with caplog.at_level(logging.WARNING, logger="fleetloc.transports.wal"):
        assert replay_wal(tmp_path / "e", FusionCore(GraphConfig())) == 30
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and log.paths[-1].name in warnings[0], warnings
    assert "5 records lost (0 of them observations)" in warnings[0]


def test_a_changed_digit_is_found_by_its_checksum(pristine, tmp_path, capsys):
    log_dir, files, _ = _copy(pristine, tmp_path)
    victim = files[1]
    rec = next(r for r in read_log(victim) if "/obs/" in r.topic)
    data = bytearray(victim.read_bytes())
    at = data.index(b",", data.index(b'"stamp_ns":', rec.offset)) - 1  # the last digit of its stamp
    data[at] = ord("1") if data[at] != ord("1") else ord("2")  # a few ns: still a valid observation
    victim.write_bytes(bytes(data))
    text = _refusal(log_dir, pristine[1])
    assert victim.name in text and f"checksum mismatch in the record at byte {rec.offset}" in text
    assert "1 record lost (1 of them observations)" in text
    assert main(["replay", str(log_dir), "--no-progress"]) == 0  # replay: said, and the rest replayed
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if line.startswith("fleetloc: warning:")]
    assert len(warnings) == 1 and "checksum mismatch" in warnings[0] and "error" not in err, err
    assert f"{pristine[2] - 1} observations" in err


def test_a_deleted_middle_file_and_a_deleted_last_file_are_said(pristine, tmp_path):
    log_dir, files, originals = _copy(pristine, tmp_path)
    files[2].unlink()
    text = _refusal(log_dir, pristine[1])
    assert files[2].name in text and "missing" in text and f"({_obs_in(originals[2]):,} of them observations)" in text
    log_dir, files, _ = _copy(pristine, tmp_path / "last")
    files[-1].unlink()
    text = _refusal(log_dir, pristine[1])
    assert files[-1].name in text and "rolled over to it" in text


def test_accepting_the_damage_recovers_the_intact_records_and_says_so(pristine, tmp_path, caplog):
    log_dir, files, originals = _copy(pristine, tmp_path)
    middle, lost = _cut_middle_in_half(files, originals)
    sc = pristine[1]
    core = FusionCore(GraphConfig(reference_robot="r0", reference_pose=sc.initial_poses["r0"]))
    with caplog.at_level(logging.WARNING, logger="fleetloc.transports.wal"):
        n = replay_wal(log_dir, core, accept_damaged=True)
    assert n == pristine[2] - lost and core.counts["accepted"] == n
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1, warnings
    assert "damaged log" in warnings[0] and f"({lost:,} of them observations)" in warnings[0]
    assert f"replayed the intact {n:,} observations" in warnings[0]


def test_a_server_told_to_accept_the_damage_starts_on_the_intact_records(pristine, tmp_path):
    log_dir, files, originals = _copy(pristine, tmp_path)
    files[2].unlink()
    with server(log_dir, pristine[1], accept_damaged_log=True) as srv:
        assert srv.recovered == pristine[2] - _obs_in(originals[2])
        assert wait_until(lambda: srv.core.counts["accepted"] == srv.recovered)


def test_serve_refuses_a_damaged_log_in_one_error_line(pristine, tmp_path):
    log_dir, files, _ = _copy(pristine, tmp_path)
    files[-1].write_bytes(b"")
    proc = subprocess.run([sys.executable, "-m", "fleetloc.tools.serve", "--fleet", FLEET, "--log-dir", str(log_dir),
                           "--listen", free_tcp_endpoint(), "--duration-s", "5", "--status-every-s", "0"],
                          capture_output=True, text=True, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("fleetloc: error: ") and files[-1].name in lines[0]
    assert "is empty" in lines[0] and "--accept-damaged-log" in lines[0]
    assert len(log_files(log_dir)) == len(files)  # refused before it opened a log file of its own


def test_replay_of_a_damaged_log_says_the_damage_in_one_warning_line(pristine, tmp_path, capsys):
    log_dir, files, originals = _copy(pristine, tmp_path)
    middle, lost = _cut_middle_in_half(files, originals)
    assert main(["replay", str(log_dir), "--no-progress"]) == 0
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if line.startswith("fleetloc: warning:")]
    assert len(warnings) == 1 and "damaged log" in warnings[0], err
    assert middle.name in warnings[0] and f"({lost:,} of them observations)" in warnings[0]
    assert f"{pristine[2] - lost} observations" in err  # the replay ran on what is intact


def test_a_failed_write_or_a_killed_writer_is_not_damage(tmp_path, monkeypatch):
    """A disk-full write abandons its file (a torn middle file); a writer killed after opening its next
    file leaves it without records: nothing acknowledged is lost, so nothing is refused."""
    files = failing_log_files(monkeypatch)
    log = McapLog(tmp_path, "f")
    for i in range(3):
        log.write_observation(make_obs("range", i))
    files[-1].fail = True
    with pytest.raises(OSError):
        log.write_observation(make_obs("range", 99))
    log._open_next()  # what the next write does first; then the writer is killed (never closed)
    monkeypatch.undo()
    assert len(log.paths) == 2
    stats = ReadStats()
    core = FusionCore(GraphConfig())
    assert replay_wal(tmp_path, core, stats=stats) == 3
    assert stats.damage == [] and stats.checked == 3 and len(stats.torn) == 2


def test_a_log_written_before_checksums_replays_with_a_note(tmp_path, caplog):
    obs = [make_obs("range", i) for i in range(5)]
    with open(tmp_path / "fleetloc-00000000000000000001-000000.mcap", "wb") as fh:  # as fleetloc wrote them before
        w = Writer(fh, use_chunking=False, compression=CompressionType.NONE, enable_data_crcs=False)
        w.start(profile="", library="fleetloc")
        sid = w.register_schema("fleetloc.range", SchemaEncoding.JSONSchema, b"{}")
        cid = w.register_channel("fleetloc/f/r1/obs/range", MessageEncoding.JSON, sid)
        for i, o in enumerate(obs):
            w.add_message(channel_id=cid, log_time=i, data=codec.encode(o), publish_time=i, sequence=i)
        w.finish()
    stats = ReadStats()
    with caplog.at_level(logging.INFO, logger="fleetloc.transports.wal"):
        assert replay_wal(tmp_path, FusionCore(GraphConfig()), stats=stats) == 5
    assert stats.damage == [] and stats.checked == 0 and len(stats.unchecked) == 1
    notes = [r.getMessage() for r in caplog.records]
    assert len(notes) == 1 and "no checksums" in notes[0] and caplog.records[0].levelno == logging.INFO
