"""Server-side errors say what is wrong in one line and stop what cannot go on:
`fleetloc serve` refuses bad numbers by name, a server whose estimator thread dies leaves the fleet
and exits non-zero, an unwritable log directory or a busy port is one line before anything starts,
a client with no server fails in bounded time with a one-line message, and a Zenoh config template
with `${...}` left is refused naming the placeholder. Real servers on free 127.0.0.1 ports."""

from __future__ import annotations

import argparse
import errno
import time
from pathlib import Path

import pytest

from live_helpers import FLEET, clients, endpoint_of, scene, server, wait_until
from fleetloc.factors.errors import ValidationError
from fleetloc.tools import serve
from fleetloc.transports import server as server_module
from fleetloc.transports import zenoh_session
from fleetloc.transports.client import RobotClient
from fleetloc.transports.server import FleetServer, ServerError, ServerOptions
from fleetloc.transports.streamer import robots_of, stream
from fleetloc.transports.zenoh_config import ZenohConfigError, load_config, render_config
from fleetloc.transports.zenoh_session import SessionOptions, TransportError, free_tcp_endpoint, open_session

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "secure"
#: what a one-line message must not carry: Zenoh's Rust source paths and our options' repr
RAW = ("/root/.cargo", ".rs:", "SessionOptions(", "Single(", "Json5Err", "Traceback")


def _parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="fleetloc")
    serve.register(p.add_subparsers(dest="command", required=True))
    return p.parse_args(["serve", *argv])


# ------------------------------------------------------------------------------------------ the parser
BAD = [("--rate-hz", "0"), ("--rate-hz", "-1"), ("--rate-hz", "nan"), ("--rate-hz", "inf"), ("--rate-hz", "fast"),
       ("--reorder-ms", "-5"), ("--reorder-ms", "inf"), ("--max-future-s", "-1"), ("--max-future-s", "0"),
       ("--max-future-s", "nan"), ("--lag-s", "-1"), ("--lag-s", "0.5"), ("--duration-s", "0"),
       ("--duration-s", "-3"), ("--status-every-s", "-1"), ("--reference-robot", ""),
       ("--reference-robot", "server"), ("--reference-robot", "a b"), ("--reference-pose", "1,2"),
       ("--reference-pose", "a,b,c"), ("--listen", "foo"), ("--listen", "tcp/127.0.0.1:99999"),
       ("--listen", "tcp/:7447"), ("--connect", "foo"), ("--fleet", "a/b")]


@pytest.mark.parametrize("option,value", BAD, ids=[f"{o}={v}" for o, v in BAD])
def test_serve_refuses_a_bad_value_naming_the_option_and_the_value(option, value, capsys):
    with pytest.raises(SystemExit) as exc:
        _parse(f"{option}={value}")
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("fleetloc serve: error: argument ") and option in err and repr(value) in err, err


def test_serve_accepts_the_documented_edge_values():
    args = _parse("--max-future-s", "inf", "--lag-s", "0", "--reorder-ms", "0", "--status-every-s", "0",
                  "--reference-robot", "landmarks", "--listen", "tcp/[::1]:7447", "--connect", "tcp/10.0.0.5:7447")
    assert (args.max_future_s, args.lag_s, args.reorder_ms, args.status_every_s) == (float("inf"), 0.0, 0.0, 0.0)
    o = serve.server_options(args)
    assert o.graph.lag_s is None and not o.auto_reference and o.session.listen == ("tcp/[::1]:7447",)


@pytest.mark.parametrize("field,value", [("rate_hz", 0.0), ("rate_hz", float("nan")), ("reorder_s", -0.005),
                                         ("max_future_s", 0.0), ("max_failed_steps", 0)])
def test_server_options_refuse_what_would_stop_the_worker(field, value):
    with pytest.raises(ValidationError, match=field):
        ServerOptions(log_dir=None, **{field: value})


# ------------------------------------------------------------------------------------------ a dying worker
@pytest.fixture
def fed_server(tmp_path):
    """A server on loopback that fused a short stream, and one connected robot client."""
    sc = scene(n=2, duration_s=3.0)
    srv = server(tmp_path / "log", sc, max_failed_steps=3)
    cs = clients(endpoint_of(srv), robots_of(sc.observations))
    stream(sc.observations, cs, speed=100.0)
    assert all(c.wait_acked(20.0) for c in cs.values()) and srv.wait_idle(20.0)
    yield sc, srv, cs
    for c in cs.values():
        c.close()
    srv.stop()


def _more(sc, c, n: int = 5) -> None:
    """Publish n more odometry messages (new seqs of the same boot): the server has something to step."""
    last = [o for o in sc.observations if o.robot == c.robot and o.KIND == "odometry"][-1]
    for i in range(1, n + 1):
        c.publish(type(last)(robot=c.robot, stamp_ns=last.stamp_ns + i * 50_000_000,
                             start_ns=last.stamp_ns + (i - 1) * 50_000_000, twist=last.twist,
                             twist_psd_3x3=last.twist_psd_3x3))


def _assert_left_the_fleet(srv, c) -> None:
    """The server says why, and a robot is not left hanging on it: its token is gone, puts return."""
    assert srv.failed.is_set() and srv.error and "\n" not in srv.error
    assert wait_until(lambda: c.server_alive is False, 5.0), "the server's liveliness token is still there"
    assert not srv.wait_idle(5.0)  # returns at once: nothing will ever drain again
    sc_obs = c.unacked
    t0 = time.monotonic()
    c.wait_acked(0.5, resend_every_s=0.1)  # resends go nowhere, without blocking
    assert time.monotonic() - t0 < 2.0 and c.unacked >= sc_obs


def test_a_log_write_failure_in_the_worker_stops_the_server_and_withdraws_it(fed_server, monkeypatch):
    sc, srv, cs = fed_server
    c = cs["r1"]
    assert wait_until(lambda: c.server_alive is True, 5.0)

    def disk_full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(srv.wal, "write_control", disk_full)  # the watermark record written before each step
    _more(sc, c)
    assert wait_until(srv.failed.is_set, 5.0), "the worker's failure went unnoticed"
    assert "OSError" in srv.error and "No space left on device" in srv.error
    _assert_left_the_fleet(srv, c)


def test_estimator_steps_failing_in_a_row_stop_the_server(fed_server, monkeypatch):
    sc, srv, cs = fed_server
    c = cs["r0"]
    steps = []

    def failing_step(*a, **k):
        steps.append(1)
        raise RuntimeError("Indeterminant linear system detected while working near variable 7")

    monkeypatch.setattr(srv.core, "step", failing_step)
    _more(sc, c)
    assert wait_until(srv.failed.is_set, 10.0), "a step that always fails left a zombie server"
    assert len(steps) == 3 and srv.stats.counts["internal_errors"] >= 3
    assert "3 estimator steps failed in a row" in srv.error and "Indeterminant linear system" in srv.error
    _assert_left_the_fleet(srv, c)


def test_fleetloc_serve_exits_non_zero_with_one_line_when_the_worker_dies(monkeypatch, capsys):
    """A worker that dies in its first step (a ZeroDivisionError, as a rate of 0 would raise; the parser
    refuses 0, so the exception is injected): one line, exit status non-zero."""
    def divide_by_zero_rate(self, drain=False):
        return 1.0 / 0.0

    monkeypatch.setattr(server_module.FleetServer, "_tick", divide_by_zero_rate)
    t0 = time.monotonic()
    rc = serve.main(["--no-log", "--listen", free_tcp_endpoint(), "--duration-s", "8", "--status-every-s", "0.2"])
    assert time.monotonic() - t0 < 5.0, "serve kept running with its estimator thread dead"
    assert rc == 1
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert last == ("fleetloc: error: server stopped: the estimator thread stopped: "
                    "ZeroDivisionError: float division by zero"), err
    assert "Traceback" not in err and "Exception in thread" not in err
    assert not [ln for ln in err.splitlines() if ln.startswith("[")], "status lines of a dead server"


def test_fleetloc_serve_says_what_it_holds_and_how_it_stopped(capsys):
    """Status lines count the robots linked into the reference frame (an island is not), and a
    clean stop ends with one line of the final counts."""
    rc = serve.main(["--no-log", "--listen", free_tcp_endpoint(), "--duration-s", "1.5", "--status-every-s", "0.5"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 0
    status = [ln for ln in err if ln.startswith("[")]
    assert status and all(" robots 0 linked 0 stale 0 " in ln for ln in status), err
    assert err[-1].startswith("fleetloc serve: stopped: received 0 accepted 0") and "linked 0" in err[-1], err


# ------------------------------------------------------------------------------------------ before the start
def test_an_unwritable_log_dir_is_one_line_and_nothing_starts(tmp_path, capsys):
    ep = free_tcp_endpoint()
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    for log_dir, why in (("/proc/fleetloc-x/log", "No such file or directory"), (str(blocker), "not a directory")):
        assert serve.main(["--log-dir", log_dir, "--listen", ep, "--duration-s", "5"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and log_dir in err[0] and why in err[0] and "--no-log" in err[0], err
        with pytest.raises(ServerError) as exc:  # the library checks first too (the demo, embedding code)
            FleetServer(ServerOptions(session=SessionOptions(listen=(ep,)), log_dir=log_dir)).start()
        assert str(exc.value) == f"cannot write the log directory {log_dir}: {why}"
    assert not blocker.with_name("fleetloc-log").exists()
    open_session(SessionOptions(listen=(ep,))).close()  # the port was never taken


def test_a_busy_port_is_one_line(capsys):
    ep = free_tcp_endpoint()
    first = open_session(SessionOptions(listen=(ep,)))
    try:
        assert serve.main(["--no-log", "--listen", ep, "--duration-s", "5"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [(f"fleetloc: error: cannot listen on {ep}: address in use "
                        "(another fleetloc serve or Zenoh router there?)")]
        with pytest.raises(TransportError) as exc:  # the library: the same line, Zenoh's text kept aside
            open_session(SessionOptions(listen=(ep,)))
        assert exc.value.reason == "address_in_use" and "Address already in use" in exc.value.detail
    finally:
        first.close()


def test_on_free_port_moves_on_from_a_port_taken_meanwhile(monkeypatch):
    taken = free_tcp_endpoint()
    holder = open_session(SessionOptions(listen=(taken,)))
    try:
        offered = iter([taken, free_tcp_endpoint()])
        monkeypatch.setattr(zenoh_session, "free_tcp_endpoint", lambda: next(offered))
        s = zenoh_session.on_free_port(lambda ep: (ep, open_session(SessionOptions(listen=(ep,)))))
        assert s[0] != taken
        s[1].close()
    finally:
        holder.close()


# ------------------------------------------------------------------------------------------ clients
def test_a_client_with_no_server_fails_in_bounded_time_with_one_line():
    ep = free_tcp_endpoint()  # nothing listens there
    notices: list[str] = []
    t0 = time.monotonic()
    with pytest.raises(TransportError) as exc:
        RobotClient(FLEET, "r0", connect=(ep,), open_retry_s=1.0, on_wait=notices.append)
    assert time.monotonic() - t0 < 4.0
    assert str(exc.value) == f"no fleetloc server at {ep} after 1 s (start one with `fleetloc serve`)"
    assert notices == [f"waiting up to 1 s for a fleetloc server at {ep} (start one with `fleetloc serve`)"]
    assert exc.value.reason == "no_peer" and "Unable to connect" in exc.value.detail


@pytest.mark.parametrize("options,expected", [
    (SessionOptions(mode="client", connect=("foo",)), "invalid Zenoh endpoint 'foo': expected <protocol>/<address>"),
    (SessionOptions(listen=("tcp/127.0.0.1:99999",)), "invalid Zenoh endpoint in tcp/127.0.0.1:99999: invalid port"),
])
def test_a_bad_endpoint_fails_at_once_in_one_line(options, expected):
    t0 = time.monotonic()
    with pytest.raises(TransportError) as exc:
        open_session(options, retry_s=10.0)  # not retried: waiting would not fix it
    assert time.monotonic() - t0 < 2.0
    assert str(exc.value).startswith(expected) and not any(r in str(exc.value) for r in RAW), str(exc.value)


# ------------------------------------------------------------------------------------------ config templates
def test_an_unrendered_template_is_refused_naming_the_placeholder():
    template = DEPLOY / "server.json5"
    with pytest.raises(TransportError) as exc:
        open_session(SessionOptions(config_file=str(template)), retry_s=10.0)
    msg = str(exc.value)
    assert msg.startswith(f"{template}:8: placeholder ${{ROUTER_HOST}} (and ${{PORT}}, ${{SECRETS_DIR}}, "
                          "${SERVER_PASSWORD}) has no value"), msg
    assert "deploy/secure/README.md" in msg and "--render" in msg and "\n" not in msg
    assert not any(r in msg for r in RAW), msg
    with pytest.raises(ZenohConfigError, match=r"placeholder \$\{ROUTER_HOST\}"):
        load_config(template)


def test_a_lower_case_placeholder_is_named_and_a_rendered_config_loads(tmp_path):
    odd = tmp_path / "odd.json5"
    odd.write_text('{\n  mode: "client",\n  connect: { endpoints: ["tcp/${router_host}:7447"] },\n}\n')
    with pytest.raises(TransportError, match=r"odd.json5:3: placeholder \$\{router_host\} has no value"):
        SessionOptions(config_file=str(odd)).config()
    values = {"ROUTER_HOST": "127.0.0.1", "PORT": 7447, "SECRETS_DIR": str(tmp_path), "SERVER_PASSWORD": "pw"}
    rendered = render_config(DEPLOY / "server.json5", values, tmp_path / "server.json5")
    conf = SessionOptions(config_file=str(rendered)).config()  # no placeholder left: handed to Zenoh as is
    assert "tls/127.0.0.1:7447" in conf.get_json("connect/endpoints")


def test_fleetloc_serve_says_when_each_robot_joins_the_reference_frame(capsys):
    """A real `fleetloc serve` on loopback, a simulated team streamed into it: one line per robot as it
    joins (r0 sets the frame, the others join by point alignment), each once, in the order they joined."""
    import threading

    from live_helpers import FLEET, clients, scene
    from fleetloc.transports.streamer import robots_of, stream

    sc = scene(n=3, duration_s=8.0, seed=1)
    endpoint = free_tcp_endpoint()
    x, y, th = sc.initial_poses["r0"]
    acked = []

    def team() -> None:  # the robots, beside the server (which needs the main thread for its signals)
        cs = clients(endpoint, robots_of(sc.observations))
        try:
            stream(sc.observations, cs, speed=4.0, truth=sc.truth)
            acked.append(all(c.wait_acked(10.0) for c in cs.values()))
        finally:
            for c in cs.values():
                c.close()

    t = threading.Thread(target=team)
    t.start()
    rc = serve.main(["--no-log", "--fleet", FLEET, "--listen", endpoint, "--reference-robot", "r0",
                     "--reference-pose", f"{x},{y},{th}", "--duration-s", "8", "--status-every-s", "0"])
    t.join(30.0)
    assert rc == 0 and acked == [True]
    # "[  t s] robot ..." while serving, "fleetloc serve: robot ..." for one that joined in the final drain
    err = capsys.readouterr().err.splitlines()
    assert [ln[ln.index("robot "):] for ln in err if "sets the reference frame" in ln] == [
        "robot r0 sets the reference frame (its start is the reference pose)"], err
    joined = [ln[ln.index("robot "):] for ln in err if "joined the reference frame" in ln]
    assert sorted(ln.split()[1] for ln in joined) == ["r1", "r2"], joined
    for ln in joined:
        assert "(point alignment) at data time" in ln and 0.0 < float(ln.split()[-2]) < 8.0, ln
