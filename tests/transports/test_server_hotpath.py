"""The server's hot-path shortcuts give what the straightforward code gives: orjson decoding with the json
module's outcome, the estimate encoder, the MCAP log's tracked file size, and estimate publishing
(all puts of a step before any log write)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from fleetloc.estimator.types import RobotEstimate
from fleetloc.factors import codec
from fleetloc.factors.errors import FleetlocError
from fleetloc.factors.odometry import Odometry
from fleetloc.factors.range_bearing import RangeBearing
from fleetloc.transports.mcap_log import McapLog, estimate_json, read_estimates, read_observations
from fleetloc.transports.server import FleetServer, ServerOptions

ODOM = Odometry(robot="r0", stamp_ns=1_700_000_000_050_000_000, boot_id="b", seq=7,
                start_ns=1_700_000_000_000_000_000, twist=(0.3, -0.01, 0.2),
                twist_psd_3x3=((4e-4, 0.0, 0.0), (0.0, 4e-6, 0.0), (0.0, 0.0, 4e-4)))
RB = RangeBearing(robot="r0", stamp_ns=1_700_000_000_050_000_000, boot_id="b", seq=8, target="r1",
                  target_kind="robot", range_m=2.5, bearing_rad=-0.3, sigma_range_m=0.05, sigma_bearing_rad=0.01)


def _stdlib_decode(payload: bytes) -> object:
    """The reference decoding with the json module (json.loads, then from_dict): the observation or the error."""
    try:
        d = json.loads(payload, parse_constant=lambda c: float("nan"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        return f"DecodeError: payload: not JSON ({exc})"
    try:
        return codec.from_dict(d)
    except FleetlocError as exc:
        return f"{type(exc).__name__}: {exc}"


def _outcome(payload: bytes) -> object:
    try:
        return codec.decode(payload)
    except FleetlocError as exc:
        return f"{type(exc).__name__}: {exc}"


def _with(obs, **fields) -> bytes:
    d = codec.to_dict(obs)
    d.update(fields)
    return json.dumps(d, allow_nan=True).encode()


@pytest.mark.parametrize("payload", [
    codec.encode(ODOM), codec.encode(RB),
    _with(RB, range_m=3),                      # an integer in a float field
    _with(RB, range_m=10 ** 30),               # beyond 64 bits in a float field
    _with(RB, seq=2 ** 64),                    # beyond 64 bits in an int field: orjson reads a float,
                                               # json an int (refused with another reason)
    _with(RB, seq=-(2 ** 63) - 1),
    _with(RB, range_m=math.nan),               # NaN token: orjson refuses, json reads nan
    _with(RB, seq=True), _with(RB, robot=5), _with(RB, extra=1),
    codec.encode(RB).decode().encode("utf-16"),  # json.loads detects UTF-16, orjson does not
    b'{"kind": "range_bearing", "robot": "\\ud800"}', b"[1, 2]", b"not json", b"1e400",
])
def test_decode_has_the_json_modules_outcome(payload: bytes) -> None:
    assert _outcome(payload) == _stdlib_decode(payload)


def _estimate(x: float = 1.25) -> RobotEstimate:
    return RobotEstimate.build("r3", 1_700_000_000_000_000_123, [x, -2.5, 0.125], np.eye(3) * 1e-5,
                               [0.1, 0.2, 0.3], np.diag([1e-4, 2e-4, 3e-4]), True, False, 12345)


def test_estimate_json_is_to_dict() -> None:
    est = _estimate()
    assert json.loads(estimate_json(est)) == est.to_dict()
    assert RobotEstimate.from_dict(json.loads(estimate_json(est))) == est


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_estimate_json_keeps_non_finite_numbers_as_json_wrote_them(bad: float) -> None:
    """orjson would write null; the json module's NaN/Infinity tokens decode back to the number."""
    got = json.loads(estimate_json(_estimate(bad)))
    assert got["xyt"][0] == bad or (math.isnan(bad) and math.isnan(got["xyt"][0]))


def test_estimate_json_with_a_huge_covariance_takes_the_exact_path() -> None:
    """Finite terms whose sum overflows: not finite as a sum, encoded by the json module, same JSON."""
    est = RobotEstimate.build("r1", 1, [0.0, 0.0, 0.0], np.eye(3) * 1e308)
    assert json.loads(estimate_json(est)) == est.to_dict()


def test_tracked_file_size_is_the_files_size_and_rolls_over(tmp_path: Path) -> None:
    log = McapLog(tmp_path, "f", max_bytes=4000)
    for seq in range(60):
        log.write_observation(dataclasses.replace(ODOM if seq % 2 else RB, seq=seq))
        assert log._size == log._fh.tell()  # noqa: SLF001 - the tracked size is what this test is about
    log.write_estimate(_estimate())
    assert log._size == log._fh.tell()  # noqa: SLF001
    log.close()
    assert len(log.paths) > 1
    assert all(path.stat().st_size >= 4000 for path in log.paths[:-1])  # rolled once full, not before
    assert [o.seq for o in read_observations(tmp_path)] == list(range(60))
    assert [e for _, e in read_estimates(tmp_path)] == [_estimate()]


class _Recorder:
    """Stands in for the server's publisher and log: records the order of puts and log writes."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str, bytes]] = []

    def put(self, key: str, payload: bytes, *, latest_wins: bool = False) -> None:
        self.calls.append(("put", key, payload))

    def write_estimate(self, est: RobotEstimate, *, payload: bytes | None = None) -> None:
        self.calls.append(("log", est.robot, payload))


def test_a_step_puts_every_estimate_before_it_logs_any() -> None:
    srv = FleetServer(ServerOptions(fleet="f", log_dir=None))
    rec = _Recorder()
    pub = srv.publisher
    pub.put = rec.put  # no Zenoh session in this test
    pub.attach(None, wal=rec)
    estimates = [dataclasses.replace(_estimate(), robot=r) for r in ("r1", "r2", "r3")]
    pub.emit_all(estimates)
    kinds = [c[0] for c in rec.calls]
    assert kinds == ["put"] * 3 + ["log"] * 3
    assert [c[1] for c in rec.calls[:3]] == [srv.keys.estimate(e.robot) for e in estimates]
    assert [json.loads(c[2]) for c in rec.calls[:3]] == [e.to_dict() for e in estimates]
    assert [c[2] for c in rec.calls[3:]] == [c[2] for c in rec.calls[:3]]  # logged as published
    assert srv.stats.counts["estimates"] == 3


def test_key_cache_parses_like_the_keys_and_stays_bounded(monkeypatch) -> None:
    import fleetloc.transports.intake as intake_module

    monkeypatch.setattr(intake_module, "KEY_CACHE_MAX", 8)
    srv = FleetServer(ServerOptions(fleet="f", log_dir=None))
    keys = [srv.keys.obs(f"r{i}", "odometry") for i in range(20)] + ["fleetloc/other/r1/obs/range", "x/y"]
    for key in keys:
        assert srv.intake.key_parts(key) == (srv.keys.robot_of(key) or "_unknown", srv.keys.kind_of(key))
        assert 1 <= srv.intake.cached_keys <= 8
