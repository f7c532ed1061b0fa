"""Truth messages are checked before they are logged (transports.wal.truth_of): unit and on a real server."""

from __future__ import annotations

import json

import pytest
import zenoh

from live_helpers import FLEET, endpoint_of, scene, server, wait_until
from fleetloc.factors.errors import DecodeError
from fleetloc.transports.wal import truth_of, truth_records
from fleetloc.transports.zenoh_keys import FleetKeys
from fleetloc.transports.zenoh_session import SessionOptions, open_session

GOOD = {"robot": "r1", "stamp_ns": 10**9, "xyt": [1.0, 2, -0.5]}
BAD = [
    b"[" * 5000 + b"]" * 5000,  # deeper than any parser's limit
    b"not json",
    json.dumps({**GOOD, "robot": "r2"}).encode(),  # another robot's, on r1's key
    json.dumps({**GOOD, "stamp_ns": -1}).encode(),
    json.dumps({**GOOD, "stamp_ns": True}).encode(),
    json.dumps({**GOOD, "xyt": [1.0, 2.0]}).encode(),
    b'{"robot": "r1", "stamp_ns": 1, "xyt": [NaN, 0, 0]}',
    json.dumps({**GOOD, "extra": "x" * 40_000}).encode(),
]


def test_truth_of_takes_the_message_and_refuses_anything_else() -> None:
    assert truth_of(json.dumps(GOOD).encode(), "r1") == {"robot": "r1", "stamp_ns": 10**9, "xyt": [1.0, 2.0, -0.5]}
    for payload in BAD:
        with pytest.raises(DecodeError, match="^truth: "):
            truth_of(payload, "r1")


def test_bad_truth_on_a_live_server_is_counted_not_logged(tmp_path) -> None:
    sc = scene(n=2, duration_s=4.0)
    with server(tmp_path / "log", sc) as srv:
        raw = open_session(SessionOptions(mode="client", connect=(endpoint_of(srv),)))
        try:
            pub = raw.declare_publisher(FleetKeys(FLEET).truth("r1"), congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
            assert wait_until(lambda: pub.matching_status.matching, 5.0)  # else the first puts go nowhere
            for payload in BAD * 3:  # within the truth budget (transports.budget)
                pub.put(payload)
            pub.put(json.dumps(GOOD).encode())
            assert wait_until(lambda: srv.stats.counts["truth_refused"] == len(BAD) * 3, 20.0), srv.stats.counts
            assert wait_until(lambda: srv.wait_idle(1.0), 20.0)
        finally:
            raw.close()
    assert srv.stats.counts["internal_errors"] == 0 and not srv.failed.is_set()
    assert [rec.data for rec in truth_records(tmp_path / "log")] == [truth_of(json.dumps(GOOD).encode(), "r1")]
