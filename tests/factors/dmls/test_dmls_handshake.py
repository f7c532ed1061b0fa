"""The DMLS handshake over two real Zenoh peers on 127.0.0.1 (distinct ports, multicast scouting off):
the Pawn serves its queryable, the Detector runs the single shot against it; explicit negative answers."""

from __future__ import annotations

import functools
import json
import math
import threading
import time

import numpy as np
import pytest

from fleetloc.datasets.scenarios import dmls as S
from fleetloc.factors.dmls.handshake import (HandshakeReply, HandshakeRequest, PawnHandshake, handshake_client,
                                             handshake_key)
from fleetloc.factors.dmls.pipeline import DmlsParams, single_shot
from fleetloc.factors.errors import DecodeError, ValidationError
from fleetloc.transports.rpc import NoResponder, Responder, request


def _served(session, key: str) -> None:
    deadline = time.monotonic() + 10.0
    probe = HandshakeRequest("probe", 0, 1.0, 0.1).encode()
    while True:
        try:
            request(session, key, probe, timeout_s=0.5)
            return
        except NoResponder:
            assert time.monotonic() < deadline, "the Pawn's queryable never reached the Detector"
            time.sleep(0.02)


@pytest.fixture(scope="module")
def case_sensed():
    case = S.scenarios()["1"][5]  # (1.00, 0.25), -90 deg
    rng = np.random.default_rng(11)
    sensed = S.sense(S.world_of(case), (0.0, 0.0, 0.0), case.pawn_xyt, S.Noise(), rng)
    return case, sensed, rng


def test_single_shot_over_zenoh(peers, case_sensed):
    pawn_s, det_s = peers
    case, sensed, rng = case_sensed
    key = handshake_key("test", "pawn1")
    pawn = PawnHandshake("pawn1", lambda stamp: sensed.pawn_costmap, S.DETECTOR_FOOTPRINT)
    with Responder(pawn_s, key, pawn.handle) as resp:
        _served(det_s, key)
        call = handshake_client("pawn1", functools.partial(request, det_s, key, timeout_s=2.0))
        params = DmlsParams(S.PAWN_FOOTPRINT, image_size=(S.IMAGE_W, S.IMAGE_H))
        dets = S.OracleDetector(sensed.render, rng).detect(sensed.render.image)
        res = single_shot(sensed.render.image, dets, sensed.detector_costmap, S.wedge_ros(), call, params,
                          detector_id="detector", stamp_ns=5)
        assert resp.served >= 2 and resp.errors == 0
    assert res.ok, res.reason
    x, y, phi = res.pose_xyt
    assert math.hypot(x - case.pawn_xyt[0], y - case.pawn_xyt[1]) < 0.05
    assert abs(math.degrees(math.remainder(phi - case.pawn_xyt[2], 2 * math.pi))) < 5.0
    # the Pawn's answer is the Detector's centre in its frame: r_D = R(phi)^T (-r_P), |r_D| = |r_P|
    c, s = math.cos(case.pawn_xyt[2]), math.sin(case.pawn_xyt[2])
    true_rd = np.array([[c, s], [-s, c]]) @ -np.asarray(case.pawn_xyt[:2])
    assert np.linalg.norm(np.asarray(res.r_d) - true_rd) < 0.05
    cov = np.asarray(res.cov_3x3)
    assert np.all(np.linalg.eigvalsh(cov) > 0) and 0.005 < math.sqrt(cov[2, 2]) < 0.05


def test_negative_answers_are_explicit(peers, case_sensed):
    pawn_s, det_s = peers
    case, sensed, rng = case_sensed
    key = handshake_key("test", "pawn2")
    blank = S.Costmap(np.zeros_like(sensed.pawn_costmap.cost), sensed.pawn_costmap.resolution_m)
    maps = {"now": sensed.pawn_costmap}
    pawn = PawnHandshake("pawn2", lambda stamp: maps["now"], S.DETECTOR_FOOTPRINT)
    release = threading.Event()

    def handler(p: bytes) -> bytes:
        if HandshakeRequest.decode(p).detector == "slow":
            release.wait(2.0)
        return pawn.handle(p)

    with Responder(pawn_s, key, handler):
        _served(det_s, key)
        call = handshake_client("pawn2", functools.partial(request, det_s, key, timeout_s=0.5))
        # nothing at the requested distance: "not_found", no coordinates
        r = call(HandshakeRequest("detector", 1, 0.4, 0.05))
        assert r.status == "not_found" and r.r_d is None
        maps["now"] = blank
        r = call(HandshakeRequest("detector", 1, 1.0, 0.15))
        assert r.status == "not_found" and "no lethal cell" in r.reason
        # a slow Pawn: "timeout" after the client's timeout, never a guess
        t0 = time.monotonic()
        r = call(HandshakeRequest("slow", 1, 1.0, 0.15))
        assert r.status == "timeout" and 0.4 < time.monotonic() - t0 < 3.0
        release.set()
        # a malformed request: the Pawn's handler refuses it, the client reports "error"
        bad = handshake_client("pawn2", lambda b: request(det_s, key, b"not json", timeout_s=0.5))
        assert bad(HandshakeRequest("detector", 1, 1.0, 0.15)).status == "error"
    time.sleep(0.2)
    gone = handshake_client("pawn2", functools.partial(request, det_s, key, timeout_s=0.5))
    assert gone(HandshakeRequest("detector", 1, 1.0, 0.15)).status == "no_responder"


def test_single_shot_reports_the_failed_handshake(case_sensed):
    case, sensed, rng = case_sensed
    params = DmlsParams(S.PAWN_FOOTPRINT, image_size=(S.IMAGE_W, S.IMAGE_H))
    dets = S.OracleDetector(sensed.render, rng).detect(sensed.render.image)

    def nobody(req):
        return HandshakeReply("pawn", req.stamp_ns, "no_responder", None, "no Pawn")

    res = single_shot(sensed.render.image, dets, sensed.detector_costmap, S.wedge_ros(), nobody, params,
                      detector_id="detector", stamp_ns=1)
    assert res.status == "no_responder" and res.pose_xyt is None and res.r_p is not None


def test_messages_round_trip_and_refuse_bad_payloads():
    req = HandshakeRequest("detector", 7, 1.25, 0.15)
    assert HandshakeRequest.decode(req.encode()) == req
    rep = HandshakeReply("pawn", 7, "ok", (0.1, -1.2))
    assert HandshakeReply.decode(rep.encode()) == rep
    with pytest.raises(DecodeError):
        HandshakeRequest.decode(b"\xff")
    with pytest.raises(DecodeError, match="lacks"):
        HandshakeRequest.decode(json.dumps({"v": 1, "detector": "d"}).encode())
    with pytest.raises(ValidationError, match="distance_m"):
        HandshakeRequest("detector", 7, -1.0, 0.15)
    with pytest.raises(ValidationError, match="r_d"):
        HandshakeReply("pawn", 7, "not_found", (0.0, 1.0))
    with pytest.raises(ValidationError, match="status"):
        HandshakeReply("pawn", 7, "maybe")
