"""The documented secure deployment (deploy/secure/) on loopback: a real router process with TLS,
user/password and the per-robot ACL, and real client sessions built from the shipped templates.

Measured with eclipse-zenoh 1.10: a refused client (no credentials, wrong password, unknown user,
untrusted CA) gets `zenoh.ZError` from `zenoh.open` at once (no session at all); an ACL denial
is silent for the publisher (`put` succeeds) and the sample is dropped at the router.
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors import codec
from fleetloc.factors.odometry import Odometry
from fleetloc.tools.make_certs import make_certs
from fleetloc.tools.secure_router import READY_LINE
from fleetloc.transports.client import RobotClient
from fleetloc.transports.rpc import Responder, RpcError, request
from fleetloc.transports.zenoh_keys import FleetKeys
from fleetloc.transports.server import FleetServer, ServerOptions
from fleetloc.transports.zenoh_config import config_from_dict, fleet_acl, load_config, render_config
from fleetloc.transports.zenoh_session import SessionOptions, free_tcp_endpoint
from live_helpers import wait_until

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "secure"
FLEET = "f"


class Deployment:
    """A running router subprocess plus what a client needs to reach it.

    `mtls=True` applies the README's mTLS edits to the shipped router.json5 (the router asks for a
    client certificate from the deployment CA; each ACL subject also needs the certificate's CN).
    """

    def __init__(self, tmp: Path, mtls: bool = False) -> None:
        users = ("server", "A", "B")
        self.mtls = mtls
        self.secrets = make_certs(tmp / "secrets", clients=users if mtls else (), users=users, days=1)
        self.other = make_certs(tmp / "other", clients=("A",), days=1)  # a CA the deployment does not trust
        self.port = int(free_tcp_endpoint().rsplit(":", 1)[1])
        self.values = {"SECRETS_DIR": str(self.secrets.out_dir), "ROUTER_HOST": "127.0.0.1",
                       "PORT": self.port, "FLEET": FLEET}
        args = ["--config", str(DEPLOY / "router.json5"), *[f"--set={k}={v}" for k, v in self.values.items()]]
        if mtls:
            cfg = load_config(DEPLOY / "router.json5", self.values)
            cfg.insert_json5("transport/link/tls/enable_mtls", "true")
            cfg.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(self.secrets.ca_cert)))
            cfg.insert_json5("access_control", json.dumps(fleet_acl(FLEET, ["A", "B"], bind_certs=True)))
            path = tmp / "router-mtls.json5"
            path.write_text(str(cfg))  # str(zenoh.Config) is the whole config as JSON
            args = ["--config", str(path)]
        self.stderr_path = tmp / "router.stderr"  # a file, not a pipe: a chatty router never blocks on it
        with open(self.stderr_path, "w") as err:
            self.proc = subprocess.Popen([sys.executable, "-m", "fleetloc.tools.secure_router", *args],
                                         stdout=subprocess.PIPE, stderr=err, text=True)
        lines: queue.Queue[str | None] = queue.Queue()

        def pump() -> None:
            for text in self.proc.stdout:
                lines.put(text)
            lines.put(None)  # the router closed its stdout: it exited

        self._pump = threading.Thread(target=pump, daemon=True)
        self._pump.start()
        try:
            line = lines.get(timeout=15)
        except queue.Empty:
            line = "no ready line within 15 s"
        if line is None or not line.startswith(READY_LINE):
            self.stop()
            pytest.fail(f"the router did not start ({line}): {self.stderr_path.read_text()}")

    def client_config(self, user: str | None, password: str | None = None, ca: Path | None = None,
                      cert: tuple[Path, Path] | None = None) -> zenoh.Config:
        """A client config from the shipped templates (robot.json5, or server.json5 for 'server');
        `cert` = (certificate, key) for mTLS."""
        if user == "server":
            cfg = load_config(DEPLOY / "server.json5", {**self.values, "SERVER_PASSWORD": password})
        else:
            cfg = load_config(DEPLOY / "robot.json5", {**self.values, "ROBOT": user or "nobody",
                                                       "ROBOT_PASSWORD": password or ""})
        if user is None:  # the same client without any credentials
            cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": None, "password": None}))
        if ca is not None:
            cfg.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca)))
        if cert is not None:
            cfg.insert_json5("transport/link/tls/enable_mtls", "true")
            cfg.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(cert[0])))
            cfg.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(cert[1])))
        return cfg

    def open(self, user: str, password: str | None = None, cert_of: str | None = None) -> zenoh.Session:
        """A session as `user` (its own password unless given); under mTLS with `cert_of`'s certificate
        (default: the user's own)."""
        pw = self.secrets.passwords[user] if password is None else password
        cert = self.secrets.client_certs[cert_of or user] if self.mtls else None
        return zenoh.open(self.client_config(user, pw, cert=cert))

    def stop(self) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
                return None
            finally:
                self._pump.join(timeout=5)  # it ends at EOF, once the router has exited
                self.proc.stdout.close()
        return self.proc.returncode


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    dep = Deployment(tmp_path_factory.mktemp("secure"))
    yield dep
    assert dep.stop() == 0, "the router did not exit cleanly on SIGTERM"


@pytest.fixture(scope="module")
def mtls_deployment(tmp_path_factory):
    dep = Deployment(tmp_path_factory.mktemp("secure-mtls"), mtls=True)
    yield dep
    assert dep.stop() == 0, "the router did not exit cleanly on SIGTERM"


def test_security_refused_clients_cannot_open(deployment):
    """No credentials, a wrong password, an unknown user: zenoh.open raises; the right password opens."""
    pw_a = deployment.secrets.passwords["A"]
    refused = {
        "no credentials": deployment.client_config(None),
        "wrong password": deployment.client_config("A", pw_a + "x"),
        "B's password for A": deployment.client_config("A", deployment.secrets.passwords["B"]),
        "unknown user": deployment.client_config("mallory", pw_a),
    }
    for why, cfg in refused.items():
        with pytest.raises(zenoh.ZError):
            zenoh.open(cfg).close()
            pytest.fail(f"a client with {why} opened a session")
    plain_tcp = config_from_dict({"mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{deployment.port}"]},
                                  "scouting": {"multicast": {"enabled": False}},
                                  "transport": {"auth": {"usrpwd": {"user": "A", "password": pw_a}}}})
    with pytest.raises(zenoh.ZError):
        zenoh.open(plain_tcp).close()
    deployment.open("A").close()  # positive control: same template, right password


def test_security_wrong_ca_cannot_connect(deployment):
    """A TLS client trusting another CA fails the handshake; trusting the deployment's CA works."""
    pw = deployment.secrets.passwords["A"]
    with pytest.raises(zenoh.ZError):
        zenoh.open(deployment.client_config("A", pw, ca=deployment.other.ca_cert)).close()
    zenoh.open(deployment.client_config("A", pw, ca=deployment.secrets.ca_cert)).close()


def test_security_robot_cannot_publish_as_another(deployment):
    """A authenticated as A: its puts on B's keys never reach the server; its own and B's own do."""
    got: list[str] = []
    lock = threading.Lock()

    def on_obs(sample: zenoh.Sample) -> None:
        with lock:
            got.append(f"{sample.key_expr}={sample.payload.to_string()}")

    server, a, b = deployment.open("server"), deployment.open("A"), deployment.open("B")
    try:
        server.declare_subscriber(f"fleetloc/{FLEET}/*/obs/*", on_obs)
        alive: list[str] = []
        server.liveliness().declare_subscriber(f"fleetloc/{FLEET}/*/alive",
                                               lambda s: alive.append(str(s.key_expr)), history=True)
        block = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        own_a = a.declare_publisher(f"fleetloc/{FLEET}/A/obs/odometry", **block)
        as_b = a.declare_publisher(f"fleetloc/{FLEET}/B/obs/odometry", **block)
        own_b = b.declare_publisher(f"fleetloc/{FLEET}/B/obs/odometry", **block)
        # Wait until the route A -> server exists (declarations propagate asynchronously).
        assert wait_until(lambda: (own_a.put("warmup") or True) and any(g.endswith("=warmup") for g in got)), got
        tokens = [a.liveliness().declare_token(f"fleetloc/{FLEET}/A/alive"),
                  a.liveliness().declare_token(f"fleetloc/{FLEET}/B/alive")]  # the second is a forgery
        for i in range(20):
            as_b.put(f"forged-{i}")
            a.put(f"fleetloc/{FLEET}/B/obs/range", f"forged-put-{i}")
            own_a.put(f"a-{i}")
            own_b.put(f"b-{i}")
        assert wait_until(lambda: sum("=a-" in g for g in got) == 20 and sum("=b-" in g for g in got) == 20), got
        assert wait_until(lambda: f"fleetloc/{FLEET}/A/alive" in alive), alive
        time.sleep(0.5)  # give any forged sample time to arrive, were the router to let it through
        with lock:
            forged = [g for g in got if "forged" in g]
            from_b = [g for g in got if g.startswith(f"fleetloc/{FLEET}/B/obs/odometry=")]
        assert forged == [], forged
        assert from_b == [f"fleetloc/{FLEET}/B/obs/odometry=b-{i}" for i in range(20)]
        assert alive == [f"fleetloc/{FLEET}/A/alive"], alive
        assert len(tokens) == 2  # both declared: the forgery is refused silently, not raised
    finally:
        for s in (a, b, server):
            s.close()


def test_security_robot_gets_only_its_own_estimate(deployment):
    """The server role publishes estimates and answers snapshot queries; A receives only A's."""
    server, a = deployment.open("server"), deployment.open("A")
    try:
        server.declare_queryable(f"fleetloc/{FLEET}/estimate/**", lambda q: q.reply(q.key_expr, f"snap:{q.key_expr}"))
        est_a = server.declare_publisher(f"fleetloc/{FLEET}/A/estimate")
        est_b = server.declare_publisher(f"fleetloc/{FLEET}/B/estimate")
        seen: list[str] = []
        a.declare_subscriber(f"fleetloc/{FLEET}/A/estimate", lambda s: seen.append(s.payload.to_string()))
        a.declare_subscriber(f"fleetloc/{FLEET}/B/estimate", lambda s: seen.append("B:" + s.payload.to_string()))
        assert wait_until(lambda: (est_a.put("warmup") or True) and "warmup" in seen), seen
        for i in range(10):
            est_a.put(f"est-A-{i}")
            est_b.put(f"est-B-{i}")
        assert wait_until(lambda: "est-A-9" in seen), seen
        querier = a.declare_querier(f"fleetloc/{FLEET}/estimate/A", timeout=2.0)
        own = [r.ok.payload.to_string() for r in querier.get() if r.ok]
        other = list(a.get(f"fleetloc/{FLEET}/estimate/B", timeout=1.0))
        assert own == [f"snap:fleetloc/{FLEET}/estimate/A"]
        assert other == [], [str(r.ok.key_expr) if r.ok else r.err for r in other]
        assert [s for s in seen if s.startswith("est-")] == [f"est-A-{i}" for i in range(10)]
        assert not any(s.startswith("B:") for s in seen), seen
    finally:
        a.close()
        server.close()


def test_security_robots_ask_each_other_but_cannot_impersonate(deployment):
    """Robot-to-robot requests (transports.rpc, the DMLS handshake) pass the ACL; B cannot answer
    on A's service key (its queryable declaration is denied at the router)."""
    a, b = deployment.open("A"), deployment.open("B")
    keys = FleetKeys(FLEET)

    def ask(session, key):
        try:
            return request(session, key, b"x", timeout_s=1.0)
        except RpcError as exc:
            return type(exc).__name__

    try:
        served = Responder(a, keys.rpc("A", "ping"), lambda p: b"pong:" + p)
        assert wait_until(lambda: ask(b, keys.rpc("A", "ping")) == b"pong:x", 10.0)
        fake = Responder(b, keys.rpc("A", "whoami"), lambda p: b"B pretending to be A")
        own = Responder(b, keys.rpc("B", "whoami"), lambda p: b"B")
        assert wait_until(lambda: ask(a, keys.rpc("B", "whoami")) == b"B", 10.0)
        assert ask(a, keys.rpc("A", "whoami")) in ("NoResponder", "RpcTimeout")
        for r in (served, fake, own):
            r.close()
    finally:
        a.close()
        b.close()


def _odometry(robot: str, i: int, t0_ns: int, boot_id: str = "0") -> Odometry:
    dt_ns = 100_000_000
    return Odometry(robot=robot, boot_id=boot_id, seq=i, start_ns=t0_ns + i * dt_ns, stamp_ns=t0_ns + (i + 1) * dt_ns,
                    delta_xyt=(0.1, 0.0, 0.01), delta_cov_3x3=((1e-4, 0, 0), (0, 1e-4, 0), (0, 0, 1e-5)))


def test_security_live_service_through_the_secure_router(deployment, tmp_path):
    """fleetloc's own FleetServer and RobotClients on the rendered configs: acks, estimates and
    the robot's own snapshot flow; A's forged observations of B (payload and key B) never reach
    the server, B's real ones do; the fleet-wide snapshot is the server's alone."""
    secrets = deployment.secrets
    server_cfg = render_config(DEPLOY / "server.json5", {**deployment.values, "SERVER_PASSWORD":
                                                         secrets.passwords["server"]}, tmp_path / "server.json5")
    robot_cfg = {r: render_config(DEPLOY / "robot.json5", {**deployment.values, "ROBOT": r, "ROBOT_PASSWORD":
                                                           secrets.passwords[r]}, tmp_path / f"robot-{r}.json5")
                 for r in ("A", "B")}
    options = ServerOptions(fleet=FLEET, session=SessionOptions(config_file=str(server_cfg)), log_dir=None,
                            graph=GraphConfig(reference_robot="A", reference_pose=(0.0, 0.0, 0.0)), max_future_s=60.0)
    n, t0 = 10, time.time_ns() - 5_000_000_000
    with FleetServer(options).start() as srv:
        a = RobotClient(FLEET, "A", session=SessionOptions(config_file=str(robot_cfg["A"])), open_retry_s=5.0)
        b = RobotClient(FLEET, "B", session=SessionOptions(config_file=str(robot_cfg["B"])), open_retry_s=5.0)
        forger = zenoh.open(load_config(robot_cfg["A"]))  # authenticated as A
        try:
            forged = forger.declare_publisher(f"fleetloc/{FLEET}/B/obs/odometry")
            for i in range(n):
                forged.put(codec.encode(_odometry("B", i, t0, boot_id="forged")))
                a.publish(_odometry("A", i, t0))
                b.publish(_odometry("B", i, t0))
            assert a.wait_acked(10.0) and b.wait_acked(10.0), (a.acked_seq, b.acked_seq)
            assert srv.wait_idle(10.0)
            assert wait_until(lambda: "A" in a.estimates, 10.0), a.estimates
            own = a.snapshot("A", timeout_s=2.0)
            fleet_wide = a.snapshot(timeout_s=0.5)
            time.sleep(0.3)
            received = srv.stats.counts["received"]
        finally:
            forger.close()
            a.close()
            b.close()
    assert received == 2 * n, srv.stats.counts  # A's and B's own, none of the forged ones
    assert set(a.estimates) == {"A"} and set(own) == {"A"}
    assert fleet_wide == {}


def test_security_standby_follows_and_takes_over_through_the_secure_router(deployment, tmp_path):
    """A primary and a hot standby (both the server user, `--standby`) behind the router's ACL: the
    standby's tokens, the log stream and its history pass (fleet_acl's replica rules), it takes over
    when the primary stops, and robot A's observations before and after all end in its graph."""
    secrets = deployment.secrets
    server_cfg = render_config(DEPLOY / "server.json5", {**deployment.values, "SERVER_PASSWORD":
                                                         secrets.passwords["server"]}, tmp_path / "server.json5")
    robot_cfg = render_config(DEPLOY / "robot.json5", {**deployment.values, "ROBOT": "A", "ROBOT_PASSWORD":
                                                       secrets.passwords["A"]}, tmp_path / "robot-A.json5")

    def options(name: str) -> ServerOptions:
        return ServerOptions(fleet=FLEET, session=SessionOptions(config_file=str(server_cfg)), max_future_s=60.0,
                             log_dir=str(tmp_path / name), standby=True, standby_wait_s=0.5,
                             graph=GraphConfig(reference_robot="A", reference_pose=(0.0, 0.0, 0.0)))

    n, t0 = 20, time.time_ns() - 5_000_000_000
    primary = FleetServer(options("primary")).start()
    standby = a = None
    try:
        standby = FleetServer(options("standby")).start()
        assert primary.role == "primary" and standby.role == "standby", standby.role_lines
        a = RobotClient(FLEET, "A", session=SessionOptions(config_file=str(robot_cfg)), open_retry_s=5.0)
        for i in range(n // 2):
            a.publish(_odometry("A", i, t0))
        assert a.wait_acked(10.0)
        assert wait_until(lambda: standby.core.counts["accepted"] == n // 2, 10.0), standby.core.counts
        primary.stop()
        assert wait_until(lambda: "took over as the primary" in standby.role_lines[-1], 10.0), standby.role_lines
        for i in range(n // 2, n):
            a.publish(_odometry("A", i, t0))
        assert a.wait_acked(10.0), a.acked_seq
        assert standby.wait_idle(10.0) and standby.core.counts["accepted"] == n
    finally:
        if a is not None:
            a.close()
        for srv in (standby, primary):
            if srv is not None:
                srv.stop()


def test_security_mtls_binds_certificate_and_user(mtls_deployment):
    """mTLS: no client certificate or one from another CA cannot connect; user A holding B's
    certificate connects but gets nothing through, while the real A (certificate CN=A) does."""
    dep = mtls_deployment
    pw_a = dep.secrets.passwords["A"]
    for why, cert in [("no client certificate", None), ("a certificate from another CA", dep.other.client_certs["A"])]:
        cfg = dep.client_config("A", pw_a, cert=cert)
        if cert is None:
            cfg.insert_json5("transport/link/tls/enable_mtls", "true")
        with pytest.raises(zenoh.ZError):
            zenoh.open(cfg).close()
            pytest.fail(f"a client with {why} opened a session")
    got: list[str] = []
    server, a, a_with_b_cert = dep.open("server"), dep.open("A"), dep.open("A", cert_of="B")
    try:
        server.declare_subscriber(f"fleetloc/{FLEET}/*/obs/*", lambda s: got.append(s.payload.to_string()))
        own = a.declare_publisher(f"fleetloc/{FLEET}/A/obs/odometry")
        mixed = a_with_b_cert.declare_publisher(f"fleetloc/{FLEET}/A/obs/odometry")
        assert wait_until(lambda: (own.put("warmup") or True) and "warmup" in got), got
        for i in range(10):
            mixed.put(f"mixed-{i}")
            own.put(f"a-{i}")
        assert wait_until(lambda: "a-9" in got), got
        time.sleep(0.5)
        assert not [g for g in got if g.startswith("mixed")], got
        assert [g for g in got if g.startswith("a-")] == [f"a-{i}" for i in range(10)]
    finally:
        for s in (a_with_b_cert, a, server):
            s.close()
