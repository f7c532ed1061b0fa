"""Bad input against a real server on loopback: each kind of bad payload is refused with a reason on
the robot's `rejected` topic, counted, and changes nothing; a hypothesis fuzz sends >= 10,000."""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from live_helpers import FLEET, clients, endpoint_of, final_xyt, scene, server, wait_until
from fleetloc.factors import codec
from fleetloc.transports.streamer import robots_of, stream
from fleetloc.transports.zenoh_keys import FleetKeys
from fleetloc.transports.zenoh_session import SessionOptions, open_session

KEYS = FleetKeys(FLEET)


class Harness:
    """A server that already fused a short stream, a raw publisher session and a rejection listener."""

    def __init__(self, tmp_path) -> None:
        self.sc = scene(n=2, duration_s=4.0)
        self.robots = robots_of(self.sc.observations)
        self.srv = server(tmp_path / "log", self.sc)
        cs = clients(endpoint_of(self.srv), self.robots)
        stream(self.sc.observations, cs, speed=100.0)
        assert all(c.wait_acked(20.0) for c in cs.values()) and self.srv.wait_idle(20.0)
        for c in cs.values():
            c.close()
        self.session = open_session(SessionOptions(mode="client", connect=(endpoint_of(self.srv),)))
        self.rejected: list[tuple[str, dict]] = []
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(f"fleetloc/{FLEET}/*/rejected", self._on_rejected)
        self._pubs: dict[str, zenoh.Publisher] = {}
        self.template = {o.KIND: codec.to_dict(o) for o in self.sc.observations}
        self.template["range"] = {"kind": "range", "schema_version": 1, "robot": "r0", "stamp_ns": self.newest,
                                  "boot_id": "x", "seq": 0, "target": "r1", "target_kind": "robot",
                                  "range_m": 1.0, "sigma_m": 0.05}
        time.sleep(0.3)  # let the subscriber's declaration reach the server

    @property
    def newest(self) -> int:
        return self.sc.observations[-1].stamp_ns

    def _on_rejected(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.rejected.append((str(sample.key_expr), json.loads(sample.payload.to_bytes())))

    def put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        pub.put(payload)

    def state(self):
        assert self.srv.wait_idle(10.0)
        return (dict(self.srv.core.counts), self.srv.core.buffered, final_xyt(self.srv.core, self.robots))

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()
        self.srv.stop()


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    h = Harness(tmp_path_factory.mktemp("bad"))
    yield h
    h.close()


def _msg(h: Harness, template: str = "range", **changes) -> bytes:
    d = dict(h.template[template], **changes)
    return json.dumps({k: v for k, v in d.items() if v is not _DROP}).encode()


_DROP = object()
R0 = KEYS.obs("r0", "range")
NAN_JSON = b'{"kind": "range", "schema_version": 1, "robot": "r0", "stamp_ns": 5, "target": "r1", ' \
           b'"target_kind": "robot", "range_m": NaN, "sigma_m": 0.05}'
CASES = {
    "malformed": (R0, lambda h: b"{not json", "not JSON"),
    "wrong type": (R0, lambda h: _msg(h, range_m="far"), "range_m"),
    "unknown kind": (KEYS.obs("r0", "teleport"), lambda h: _msg(h, kind="teleport"), "unknown kind"),
    "nan": (R0, lambda h: NAN_JSON, "range_m"),
    "inf": (R0, lambda h: _msg(h, sigma_m=math.inf), "sigma_m"),
    "non-spd covariance": (KEYS.obs("r0", "relative_pose"), lambda h: json.dumps({
        "kind": "relative_pose", "schema_version": 1, "robot": "r0", "stamp_ns": h.newest, "target": "r1",
        "target_kind": "robot", "pose_xyt": [1, 0, 0], "cov_3x3": [[1, 2, 0], [2, 1, 0], [0, 0, 1]]}).encode(), "cov_3x3"),
    "empty robot id": (R0, lambda h: _msg(h, robot=""), "robot"),
    "another robot's id": (R0, lambda h: _msg(h, robot="r1", target="r0"), "does not match"),
    "reserved robot id": (KEYS.obs("server", "range"), lambda h: _msg(h, robot="server"), "reserved"),
    "oversized": (R0, lambda h: b" " * (codec.MAX_MESSAGE_BYTES + 1), "larger than"),
    "far future": (R0, lambda h: _msg(h, stamp_ns=time.time_ns() + 3600 * 10**9), "ahead of the server clock"),
    "before the window": (R0, lambda h: _msg(h, stamp_ns=h.newest - 60 * 10**9), "outside the"),
    "missing field": (R0, lambda h: _msg(h, sigma_m=_DROP), "sigma_m"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_refused_with_a_reason_and_changes_nothing(harness, case):
    key, make, reason = CASES[case]
    before = harness.state()
    n = len(harness.rejected)
    harness.put(key, make(harness))
    assert wait_until(lambda: len(harness.rejected) > n, 5.0), f"no rejection for {case}"
    rkey, msg = harness.rejected[-1]
    assert reason in msg["reason"], msg
    assert rkey.startswith(f"fleetloc/{FLEET}/")
    assert harness.srv.wait_idle(5.0)
    counts, buffered, xyt = harness.state()
    assert counts == before[0] and buffered == before[1]
    assert all(np.array_equal(xyt[r], before[2][r]) for r in harness.robots)


def test_server_still_accepts_good_input_after_bad(harness):
    n = harness.srv.core.counts["accepted"]
    harness.put(R0, _msg(harness, seq=10**6, boot_id="after-bad"))
    assert wait_until(lambda: harness.srv.core.counts["accepted"] == n + 1, 5.0)


def test_refused_observation_leaves_the_client_outbox(harness):
    """A refusal is final: a client whose last observation is refused is not left waiting for its ack."""
    from fleetloc.factors.range import Range
    c = clients(endpoint_of(harness.srv), ["r0"])["r0"]
    try:
        future = Range(robot="r0", stamp_ns=time.time_ns() + 3600 * 10**9, target="r1", target_kind="robot",
                       range_m=1.0, sigma_m=0.05)
        sent = c.publish(future)
        assert c.wait_acked(8.0, resend_every_s=100.0), "a refused observation stayed in the outbox"
        assert any(r.get("seq") == sent.seq and r.get("boot_id") == c.boot_id for r in c.rejections)
    finally:
        c.close()


def test_refusal_of_an_undecodable_payload_names_its_seq(harness):
    n = len(harness.rejected)
    harness.put(R0, _msg(harness, range_m="far", boot_id="undecodable", seq=7))
    assert wait_until(lambda: len(harness.rejected) > n, 5.0)
    _, msg = harness.rejected[-1]
    assert (msg["boot_id"], msg["seq"]) == ("undecodable", 7) and "range_m" in msg["reason"]


# ---------------------------------------------------------------------------------------- fuzz
_BAD_VALUES = st.sampled_from([math.nan, math.inf, -math.inf, "x", None, [], {}, [1.0, 2.0], True])
_FIELDS = {"range": ["range_m", "sigma_m", "stamp_ns"], "odometry": ["stamp_ns", "start_ns", "twist"],
           "range_bearing": ["range_m", "bearing_rad", "sigma_range_m", "sigma_bearing_rad", "stamp_ns"]}


@st.composite
def bad_payload(draw) -> tuple[str, bytes]:
    """One payload that must be refused (and the key it is put on)."""
    how = draw(st.sampled_from(["bytes", "field", "kind", "robot", "drop", "future", "nonobject"]))
    kind = draw(st.sampled_from(sorted(_FIELDS)))
    base = dict(_TEMPLATES[kind])
    key = KEYS.obs("r0", kind)
    if how == "bytes":
        raw = draw(st.binary(max_size=120))
        return key, b"\x00" + raw  # a NUL first: never a JSON document
    if how == "nonobject":
        return key, json.dumps(draw(st.one_of(st.integers(), st.text(max_size=20), st.lists(st.integers())))).encode()
    if how == "field":
        base[draw(st.sampled_from(_FIELDS[kind]))] = draw(_BAD_VALUES)
    elif how == "kind":
        base["kind"] = draw(st.text(max_size=12).filter(lambda k: k not in codec.KINDS))
    elif how == "robot":
        base["robot"] = draw(st.from_regex(r"\A[a-z]{1,8}\Z").filter(lambda r: r != "r0"))
    elif how == "drop":
        del base[draw(st.sampled_from(_FIELDS[kind] + ["kind", "robot"]))]
    elif how == "future":
        base["stamp_ns"] = time.time_ns() + draw(st.integers(10**10, 10**17))
    text = json.dumps(base, allow_nan=True).encode()
    return key, text


_TEMPLATES: dict[str, dict] = {}


def test_fuzz_10000_payloads_no_crash_no_state_change(harness):
    # a boot nobody used: a payload that slipped through would be accepted (and fail the test), not
    # silently ignored as a duplicate of the stream's observations
    _TEMPLATES.update({k: dict(v, boot_id="fuzz", seq=0) for k, v in harness.template.items() if k in _FIELDS})
    if "range_bearing" not in _TEMPLATES:
        _TEMPLATES["range_bearing"] = dict(harness.template["range"], kind="range_bearing", bearing_rad=0.1,
                                           sigma_range_m=0.05, sigma_bearing_rad=0.01)
        for k in ("sigma_m",):
            _TEMPLATES["range_bearing"].pop(k)
    before = harness.state()
    sent = [0]
    start_received = harness.srv.stats.counts["received"]
    start_rejected = harness.srv.stats.counts["rejected"]

    @settings(max_examples=500, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
    @given(st.lists(bad_payload(), min_size=20, max_size=20))
    def run(batch):
        for key, payload in batch:
            harness.put(key, payload)
        sent[0] += len(batch)
        assert wait_until(lambda: harness.srv.stats.counts["received"] - start_received >= sent[0], 10.0, 0.002)

    run()
    assert sent[0] >= 10_000
    assert harness.srv.wait_idle(10.0)
    c = harness.srv.stats.counts
    assert c["received"] - start_received == sent[0]
    assert c["rejected"] - start_rejected == sent[0]  # every one refused ...
    assert c["internal_errors"] == 0 and c["callback_errors"] == 0  # ... by validation, not by a crash
    counts, buffered, xyt = harness.state()  # and nothing changed
    assert counts == before[0] and buffered == before[1]
    assert all(np.array_equal(xyt[r], before[2][r]) for r in harness.robots)
