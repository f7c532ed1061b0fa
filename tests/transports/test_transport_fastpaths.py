"""The transport's hot-path shortcuts give what the straightforward code gives: the MCAP log's directly written
Message records (byte for byte what mcap's Writer writes), the codec's matrix/vector fast paths and
its construction without the frozen dataclass __init__, the covariance check's cache, and the Zenoh
runtime default of open_session."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from fleetloc.factors import codec
from fleetloc.factors.base import Observation, check_covariance
from fleetloc.factors.errors import DecodeError, ValidationError
from fleetloc.factors.odometry import Odometry
from fleetloc.transports import zenoh_session
from fleetloc.transports.log_integrity import CHECK_OPCODE
from fleetloc.transports.mcap_log import CHECKS_LIBRARY, FILE_END_METADATA, FILE_START_METADATA, McapLog, log_files

from test_mcap_log import all_kinds

ODOM = Odometry(robot="r0", stamp_ns=1_700_000_000_050_000_000, boot_id="b", seq=7,
                start_ns=1_700_000_000_000_000_000, twist=(0.3, -0.01, 0.2),
                twist_psd_3x3=((4e-4, 0.0, 0.0), (0.0, 4e-6, 0.0), (0.0, 0.0, 4e-4)))


# ---------------------------------------------------------------------------------------------- MCAP log
def _reference_file(records: list[tuple[Observation, int]], ours: Path) -> bytes:
    """The same records written with mcap's own Writer.add_message (the reference, byte for byte),
    with the file-start and file-end metadata records `ours` holds (transports.log_integrity's
    counts) written through the same Writer at the same places."""
    with open(ours, "rb") as f:
        metadata = [(m.name, dict(m.metadata)) for m in make_reader(f).iter_metadata()]
    assert [name for name, _ in metadata] == [FILE_START_METADATA, FILE_END_METADATA]
    buf = io.BytesIO()
    w = Writer(buf, use_chunking=False, compression=CompressionType.NONE, enable_data_crcs=False)
    w.start(profile="", library=CHECKS_LIBRARY)
    w.add_metadata(*metadata[0])
    channels: dict[str, int] = {}
    schemas: dict[str, int] = {}
    seqs: dict[int, int] = {}
    for obs, t in records:
        topic = f"fleetloc/f/{obs.robot}/obs/{obs.KIND}"
        if topic not in channels:
            name = f"fleetloc.{obs.KIND}"
            if name not in schemas:
                schemas[name] = w.register_schema(name, SchemaEncoding.JSONSchema, json.dumps(
                    codec.json_schema(obs.KIND), separators=(",", ":")).encode())
            channels[topic] = w.register_channel(topic, MessageEncoding.JSON, schemas[name])
        cid = channels[topic]
        w.add_message(channel_id=cid, log_time=t, data=codec.encode(obs), publish_time=t, sequence=seqs.get(cid, 0))
        seqs[cid] = seqs.get(cid, 0) + 1
    w.add_metadata(*metadata[1])
    w.finish()
    return buf.getvalue()


def _data_section(data: bytes) -> bytes:
    """An MCAP file's magic and data section up to its DataEnd record, less the Check records (opcode
    CHECK_OPCODE, which mcap's Writer cannot write): the rest must be what the Writer writes. (The
    summary after it holds offsets, which the Check records shift; its content is compared through
    mcap's reader.) Framing per the MCAP spec: magic (8), then records of opcode (1) + length (8,
    little-endian) + body."""
    out, i = [data[:8]], 8
    while i < len(data) - 8:
        opcode, length = data[i], int.from_bytes(data[i + 1:i + 9], "little")
        if opcode != CHECK_OPCODE:
            out.append(data[i:i + 9 + length])
        i += 9 + length
        if opcode == 0x0F:  # DataEnd
            break
    return b"".join(out)


def _same_as_mcaps_writer(path: Path, records: list[tuple[Observation, int]]) -> None:
    reference = _reference_file(records, path)
    assert _data_section(path.read_bytes()) == _data_section(reference)
    with open(path, "rb") as f, io.BytesIO(reference) as g:
        ours, theirs = make_reader(f).get_summary(), make_reader(g).get_summary()
    assert ours.statistics == theirs.statistics and ours.channels == theirs.channels
    assert ours.schemas == theirs.schemas


def test_the_log_file_is_byte_for_byte_what_mcaps_writer_writes(tmp_path: Path) -> None:
    """Direct Message records, statistics (count, time range out of order, per channel) and summary."""
    written = all_kinds(5)
    times = [5_000 + 7 * j if j % 3 else 4_000 - j for j in range(len(written))]  # not monotonic
    with McapLog(tmp_path, "f") as log:
        for obs, t in zip(written, times):
            log.write_observation(obs, log_time_ns=t)
    (path,) = log_files(tmp_path)
    _same_as_mcaps_writer(path, list(zip(written, times)))
    with open(path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert (stats.message_count, stats.message_start_time, stats.message_end_time) == (
        len(written), min(times), max(times))


def test_without_mcaps_private_statistics_every_record_goes_through_its_writer(tmp_path: Path) -> None:
    """Another mcap version may not have Writer.__statistics: the log then writes every record with
    Writer.add_message, the same file."""
    written = all_kinds(3)
    times = [9_000 + j for j in range(len(written))]
    with McapLog(tmp_path, "f") as log:
        log._stats = None  # as getattr finds it on such a Writer
        for obs, t in zip(written, times):
            log.write_observation(obs, log_time_ns=t)
    (path,) = log_files(tmp_path)
    _same_as_mcaps_writer(path, list(zip(written, times)))


def test_every_rolled_file_has_its_own_statistics(tmp_path: Path) -> None:
    with McapLog(tmp_path, "f", max_bytes=3000) as log:
        for j, obs in enumerate(all_kinds(20)):
            log.write_observation(obs, log_time_ns=10_000 + j)
    files = log_files(tmp_path)
    assert len(files) > 2
    for path in files:
        with open(path, "rb") as f:
            reader = make_reader(f)
            stats = reader.get_summary().statistics
            messages = [(channel.id, message.log_time) for _, channel, message in reader.iter_messages()]
        per_channel: dict[int, int] = {}
        for cid, _ in messages:
            per_channel[cid] = per_channel.get(cid, 0) + 1
        assert stats.message_count == len(messages)
        assert dict(stats.channel_message_counts) == per_channel
        assert (stats.message_start_time, stats.message_end_time) == (min(t for _, t in messages),
                                                                     max(t for _, t in messages))


# ---------------------------------------------------------------------------------------------- codec
def _wire(**fields) -> dict:
    return dict(codec.to_dict(ODOM), **fields)


def test_integer_entries_become_floats_like_the_generic_conversion() -> None:
    obs = codec.from_dict(_wire(twist=[0, 1, 0.5], twist_psd_3x3=[[1, 0, 0], [0, 2, 0], [0, 0, 3]]))
    assert obs.twist == (0.0, 1.0, 0.5) and all(type(v) is float for v in obs.twist)
    assert obs.twist_psd_3x3 == ((1.0, 0.0, 0.0), (0.0, 2.0, 0.0), (0.0, 0.0, 3.0))
    assert all(type(v) is float for row in obs.twist_psd_3x3 for v in row)


@pytest.mark.parametrize("psd, message", [
    ([[True, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "twist_psd_3x3[0][0]=True: must be a number"),
    ([[1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "twist_psd_3x3[0]=[1.0, 0.0]: must be an array of 3 items"),
    ([[1.0, 0.0, 0.0], "abc", [0.0, 0.0, 1.0]], "twist_psd_3x3[1]='abc': must be an array of 3 items"),
    ([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], "must be an array of 3 items"),
])
def test_malformed_matrices_are_refused_naming_the_entry(psd, message: str) -> None:
    with pytest.raises(DecodeError, match=message.replace("[", r"\[").replace("]", r"\]")):
        codec.from_dict(_wire(twist_psd_3x3=psd))


def test_decoded_observations_are_the_constructed_ones() -> None:
    """Built without the frozen __init__: equal, same type, same attributes, hashable, immutable."""
    for obs in all_kinds(3):
        got = codec.from_dict(json.loads(codec.encode(obs)))
        assert type(got) is type(obs) and got == obs and vars(got) == vars(obs) and hash(got) == hash(obs)
        with pytest.raises(dataclasses.FrozenInstanceError):
            got.seq = 1  # type: ignore[misc]


def test_decoding_still_validates() -> None:
    with pytest.raises(ValidationError, match="start_ns"):
        codec.from_dict(_wire(start_ns=ODOM.stamp_ns))
    with pytest.raises(ValidationError, match="positive definite"):
        codec.from_dict(_wire(twist_psd_3x3=[[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]))


def test_a_kind_with_a_default_factory_is_built_by_its_init() -> None:
    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Tagged(Observation):
        KIND = "tagged"
        tags: tuple = dataclasses.field(default_factory=tuple)

    assert codec._defaults(Tagged) is None  # noqa: SLF001 - the fallback is what this test is about
    assert codec._build(Tagged, {"robot": "r1", "stamp_ns": 5}) == Tagged(robot="r1", stamp_ns=5)  # noqa: SLF001
    assert codec._defaults(Odometry) == {"boot_id": "0", "seq": 0, "twist": None, "twist_psd_3x3": None,  # noqa: SLF001
                                         "delta_xyt": None, "delta_cov_3x3": None}


# ---------------------------------------------------------------------------------------------- covariance check
def test_the_covariance_cache_does_not_let_bools_or_lists_through() -> None:
    eye = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    check_covariance("c", eye, 3)  # cached now
    with pytest.raises(ValidationError, match="must be a number"):
        check_covariance("c", ((True, False, False), (False, True, False), (False, False, True)), 3)
    with pytest.raises(ValidationError, match="must be a tuple of 3 numbers"):
        check_covariance("c", ([1.0, 0.0, 0.0], (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), 3)
    check_covariance("c", ((1, 0, 0), (0, 1, 0), (0, 0, 1)), 3)  # integers: checked in full, accepted
    with pytest.raises(ValidationError, match="must be 2 rows of 2 numbers"):
        check_covariance("c", eye, 2)  # cached for n=3 only


# ---------------------------------------------------------------------------------------------- Zenoh runtime
def test_open_session_sets_the_runtime_default_only_when_unset(monkeypatch) -> None:
    monkeypatch.setattr(zenoh_session.zenoh, "open", lambda conf: "session")
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    assert zenoh_session.open_session(zenoh_session.SessionOptions()) == "session"
    assert os.environ["ZENOH_RUNTIME"] == zenoh_session.DEFAULT_RUNTIME
    monkeypatch.setenv("ZENOH_RUNTIME", "(app: (worker_threads: 2))")
    zenoh_session.open_session(zenoh_session.SessionOptions())
    assert os.environ["ZENOH_RUNTIME"] == "(app: (worker_threads: 2))"


def test_zenoh_accepts_the_default_runtime_and_delivers() -> None:
    """In a fresh process (Zenoh panics on a ZENOH_RUNTIME it cannot parse): a put arrives."""
    code = """
import os, sys, time
from fleetloc.transports.zenoh_session import SessionOptions, free_tcp_endpoint, open_session
import zenoh
ep = free_tcp_endpoint()
a = open_session(SessionOptions(listen=(ep,)))
b = open_session(SessionOptions(mode="client", connect=(ep,)), retry_s=10)
sub = a.declare_subscriber("t/x", zenoh.handlers.FifoChannel(16))
time.sleep(0.5)
b.put("t/x", b"hello")
deadline = time.monotonic() + 10
while (s := sub.try_recv()) is None and time.monotonic() < deadline:
    time.sleep(0.01)
print(os.environ["ZENOH_RUNTIME"], s.payload.to_bytes().decode() if s else None, flush=True)
os._exit(0)
"""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.stdout.split() == [*zenoh_session.DEFAULT_RUNTIME.split(), "hello"], out.stderr
