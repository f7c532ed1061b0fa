"""`fleetloc serve`: the live fusion service (transports.server.FleetServer) from the command line."""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

from fleetloc.factors.base import check_id
from fleetloc.factors.errors import FleetlocError, ValidationError
from fleetloc.tools.options import noise_params
from fleetloc.tools.commands import Parser, non_negative_float, number, positive_float, run_parsed
from fleetloc.transports.server_status import link_lines, status_line
from fleetloc.transports.zenoh_keys import check_robot_id
from fleetloc.transports.zenoh_session import DEFAULT_ENDPOINT

#: what serve's Zenoh session is when neither an option nor --zenoh-config says (add_session_args)
SESSION_DEFAULTS = {"mode_default": "peer", "listen_default": DEFAULT_ENDPOINT, "connect_default": None}
#: protocols whose address is HOST:PORT (checked here; others go to Zenoh as given)
_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")

EPILOG = """\
Robots publish to  fleetloc/<fleet>/<robot>/obs/<kind>   (JSON, see `fleetloc schema KIND`)
Estimates on       fleetloc/<fleet>/<robot>/estimate     (pose + covariance in the reference frame,
                                                          ref_T_odom, linked, stale, stamp)
Snapshot query     fleetloc/<fleet>/estimate/all | /<robot>
Refusals on        fleetloc/<fleet>/<robot>/rejected     (with the reason)
Every accepted observation is logged to --log-dir before it is applied; restarting with the same
--log-dir rebuilds the state from it (nothing acknowledged is lost). A log that lost acknowledged data
(a middle file cut, emptied or missing, a record whose checksum fails) is refused with one line saying
which file and how many records were lost; --accept-damaged-log starts on what is intact.
While it runs it prints a status line every --status-every-s, and a line as each robot joins the
reference frame: `[  3.8 s] robot r2 joined the reference frame (point alignment) at data time 2.5 s`
(the bracket: wall time since the start; data time: s of the robots' clock since the reference
robot's first odometry; by what: relative pose, point alignment or range alignment).

examples:
  fleetloc serve                                   # peer on tcp/127.0.0.1:7447, log in ./fleetloc-log
  fleetloc serve --mode router --listen tcp/0.0.0.0:7447   # also the fleet's Zenoh router
  fleetloc serve --standby --mode client --connect tcp/router:7447   # a replicated server: the primary if
                                                           # none answers, else its hot standby (docs/site.md)
  fleetloc serve --zenoh-config server.json5              # TLS / user-password / ACL, as Zenoh documents:
                                                           # server.json5 rendered from the template
                                                           # deploy/secure/server.json5 (its README, step 4)
A bad option value, an unwritable --log-dir, a busy port or an unrendered config is one `error:` line
before anything starts (exit 2). If the estimator thread stops on its own (e.g. the log's disk is full),
the server leaves the fleet and exits 1 with one line saying why (`fleetloc -v serve`: the traceback).
"""


def checked_id(check, expected: str, text: str) -> str:
    """argparse type body: `text` if `check` (factors.base.check_id, zenoh_keys.check_robot_id)
    accepts it, else ArgumentTypeError with what was expected, the value and the check's reason."""
    try:
        check(expected, text)
    except ValidationError as exc:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}: {exc.reason}") from None
    return text


def fleet_id(text: str) -> str:
    """argparse type: a fleet id (the <fleet> chunk of every key)."""
    return checked_id(check_id, "a fleet id", text)


def endpoint(text: str) -> str:
    """argparse type: a Zenoh endpoint <protocol>/<address>, e.g. tcp/127.0.0.1:7447 (HOST:PORT checked
    for tcp, udp, tls, quic and ws; Zenoh checks the rest when the session opens)."""
    proto, sep, address = text.partition("/")
    address = address.split("?", 1)[0].split("#", 1)[0]
    if not sep or not proto or not address or not proto.replace("-", "").isalnum():
        raise argparse.ArgumentTypeError(f"expected <protocol>/<address>, e.g. {DEFAULT_ENDPOINT}, got {text!r}")
    if proto in _HOST_PORT_PROTOCOLS:
        host, colon, port = address.rpartition(":")
        if not colon or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise argparse.ArgumentTypeError(f"expected {proto}/HOST:PORT with a port in 0..65535, e.g. "
                                             f"{DEFAULT_ENDPOINT}, got {text!r}")
    return text


def add_session_args(p: argparse.ArgumentParser, *, listen_default: str | None, mode_default: str = "peer",
                     connect_default: str | None = None) -> None:
    """Zenoh options shared by serve and simulate. `mode_default`, `listen_default` and
    `connect_default` are what the command uses when neither the option nor --zenoh-config says (None:
    none); the help states them, and session_options applies them (pass it the same ones)."""
    def default(value: str | None) -> str:
        return f"default {value}, unless --zenoh-config is given" if value else "default: none"

    p.add_argument("--fleet", type=fleet_id, default="default",
                   help="fleet id: the <fleet> chunk of every key (default 'default')")
    p.add_argument("--mode", choices=("peer", "router", "client"), default=None,
                   help=f"Zenoh mode ({default(mode_default)}, then the file's; 'router' makes this process the "
                        "fleet's router, no daemon needed)")
    p.add_argument("--listen", action="append", type=endpoint, default=None, metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; {default(listen_default)}"
                        f"{'; none with --mode client' if listen_default else ''})")
    p.add_argument("--connect", action="append", type=endpoint, default=None, metavar="ENDPOINT",
                   help=f"endpoint of a fleetloc server, router or peer to join (repeatable; {default(connect_default)})")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 configuration, passed through untouched (a template with ${NAME} "
                        "placeholders is refused: render it first, see deploy/secure/README.md)")
    p.add_argument("--multicast", action="store_true", help="enable multicast scouting (off by default)")


def session_options(args: argparse.Namespace, *, listen_default: str | None, mode_default: str | None = None,
                    connect_default: str | None = None):
    """The SessionOptions of add_session_args' options, the defaults given applied where neither an
    option nor --zenoh-config says."""
    from fleetloc.transports.zenoh_session import SessionOptions

    def given_or(values: list[str] | None, default: str | None) -> tuple[str, ...]:
        if values is not None:
            return tuple(values)
        return (default,) if default and not args.zenoh_config else ()

    mode = args.mode or (None if args.zenoh_config else mode_default)
    # a client listens on nothing (it dials its router): several servers of a site share one host
    return SessionOptions(mode=mode, listen=given_or(args.listen, None if mode == "client" else listen_default),
                          connect=given_or(args.connect, connect_default),
                          config_file=args.zenoh_config, multicast=args.multicast)


def _pose(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) != 3 or not all(math.isfinite(v) for v in parts):
        raise argparse.ArgumentTypeError(f"expected x,y,theta (three finite numbers), got {text!r}")
    return parts[0], parts[1], parts[2]


def _reference_robot(text: str) -> str:
    if text in ("auto", "landmarks"):
        return text
    return checked_id(check_robot_id, "auto, landmarks or a robot id", text)


def register(subparsers) -> None:
    from fleetloc.estimator.graph_config import GraphConfig

    least_lag_s = 2 * GraphConfig().keyframe_s  # GraphConfig's lag_s: more than two keyframes
    p = subparsers.add_parser("serve", help="run the live fusion service robots publish to over Zenoh",
                              description=__doc__, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_session_args(p, **SESSION_DEFAULTS)
    p.add_argument("--log-dir", default="fleetloc-log", help="write-ahead log directory (default ./fleetloc-log)")
    p.add_argument("--no-log", action="store_true", help="no write-ahead log (nothing survives a restart)")
    p.add_argument("--accept-damaged-log", action="store_true",
                   help="start even if the --log-dir log lost acknowledged observations (a middle file cut, emptied "
                        "or missing, a checksum mismatch): the intact records are recovered and one warning line says "
                        "what was lost; without it such a log is refused with one line saying which file and how many")
    p.add_argument("--session", dest="session_mode", choices=("auto", "continue", "new"), default="auto",
                   help="on an existing --log-dir log: 'continue' its last session (one graph: a restart after a "
                        "crash), 'new' (the fleet was restarted: a new graph; the old sessions stay in the log "
                        "for replay), 'auto' (default) continues when the log was last written at most "
                        "--session-gap-s ago; one line at start says which")
    p.add_argument("--session-gap-s", type=number(float, gt=0), default=60.0,
                   help="the age of the log past which --session auto opens a new session (default 60)")
    p.add_argument("--reference-robot", type=_reference_robot, default="auto",
                   help="robot whose odometry frame is the reference frame; 'auto' (default) = the first robot "
                        "whose odometry arrives; 'landmarks' = the frame of the LandmarkPosition priors")
    p.add_argument("--reference-pose", type=_pose, default=(0.0, 0.0, 0.0), metavar="X,Y,THETA",
                   help="the reference robot's start pose (default 0,0,0)")
    p.add_argument("--noise-params", type=noise_params, default=None, metavar="FILE.json",
                   help="a noise model (`fleetloc calibrate`'s output) applied to every observation as it enters the "
                        "estimator: its calibration and its sigmas in place of the ones the robots send; logged with "
                        "the configuration, so a replay of the log applies it too (default: none, the robots' own)")
    p.add_argument("--rate-hz", type=positive_float, default=25.0, help="estimate update/publish rate (default 25)")
    p.add_argument("--reorder-ms", type=non_negative_float, default=20.0,
                   help="reorder buffer depth in data time (default 20)")
    p.add_argument("--max-future-s", type=number(float, gt=0, inf=True), default=5.0,
                   help="refuse observations stamped further ahead of this clock (default 5; 'inf' for accelerated "
                        "replays of future-stamped data)")
    p.add_argument("--lag-s", type=number(float, gt=least_lag_s, zero=True), default=60.0,
                   help="bounded-cost mode: the smoother keeps the last LAG_S seconds, older information enters as "
                        "a fixed Gaussian marginal, memory stays flat (default 60; 0 = keep everything, exact; "
                        f"else more than {least_lag_s:g}, twice the graph's keyframe_s)")
    p.add_argument("--rerun", metavar="FILE.rrd", help="also write a rerun recording of the estimates")
    p.add_argument("--rerun-serve", action="store_true", help="serve the rerun web viewer (prints its URL)")
    p.add_argument("--duration-s", type=positive_float, default=None,
                   help="stop after this many seconds (default: run until ^C)")
    p.add_argument("--status-every-s", type=non_negative_float, default=5.0,
                   help="print a status line this often (default 5; 0: never)")
    from fleetloc.transports.budget import DEFAULT_BURST_S, DEFAULT_BYTES_PER_S, DEFAULT_FLEET_RATE_HZ, DEFAULT_RATE_HZ

    p.add_argument("--robot-rate-hz", type=number(float, gt=0, inf=True), default=DEFAULT_RATE_HZ,
                   help=f"each robot's budget in observations per second (default {DEFAULT_RATE_HZ:g}, bursts of "
                        f"{DEFAULT_BURST_S:g} s of it; 'inf': no limit): past it an observation is refused, "
                        "retryable, before decoding, so a flooding robot cannot starve the others")
    p.add_argument("--robot-bytes-per-s", type=number(float, gt=0, inf=True), default=DEFAULT_BYTES_PER_S,
                   help=f"each robot's budget in payload bytes per second (default {DEFAULT_BYTES_PER_S:g}; 'inf': "
                        "no limit)")
    p.add_argument("--fleet-rate-hz", type=number(float, gt=0, inf=True), default=DEFAULT_FLEET_RATE_HZ,
                   help=f"observations per second admitted for all robots together while some ask for more (default "
                        f"{DEFAULT_FLEET_RATE_HZ:g}; 'inf': none): shared max-min, a robot below its share is never "
                        "limited")
    g = p.add_argument_group("hot standby", "replicated servers of one fleet (docs/site.md): start each with --standby")
    g.add_argument("--standby", action="store_true",
                   help="a replicated server: if the fleet has a primary, follow it as a hot standby (its log stream "
                        "applied to this server's own graph and log, nothing published) and take over when its "
                        "liveliness token vanishes; if none answers within --standby-wait-s, be the primary. Of two "
                        "primaries that meet, the one that became primary later steps down (one line says so)")
    g.add_argument("--standby-wait-s", type=positive_float, default=1.0,
                   help="how long a --standby server looks for a primary at start (default 1)")
    add_ros2_args(p)
    p.set_defaults(func=run)


def add_ros2_args(p: argparse.ArgumentParser) -> None:
    """--ros2 and its options (transports.ros2: docs/ros2.md)."""
    g = p.add_argument_group("ROS 2 (rmw_zenoh)", "robots that run ROS 2 with RMW_IMPLEMENTATION=rmw_zenoh_cpp, "
                                                  "read and answered beside the JSON keys (docs/ros2.md)")
    g.add_argument("--ros2", action="store_true",
                   help="also read ROS 2 topics (default: the convention: /<robot>/odom nav_msgs/Odometry, "
                        "/<robot>/fleetloc/<kind> fleetloc_msgs; the namespace is the robot) and publish "
                        "/<robot>/fleetloc/pose and /tf for every linked robot")
    g.add_argument("--ros2-domain", type=ros_domain, default=None, metavar="N",
                   help="the ROS_DOMAIN_ID to read and publish in (default: $ROS_DOMAIN_ID, else 0)")
    g.add_argument("--ros2-map", metavar="MAP.yaml", default=None,
                   help="a topic map saying which topics carry what (datasets/ros2_maps/*.yaml; default the "
                        "convention above)")
    g.add_argument("--ros2-frame", default=None, metavar="FRAME",
                   help="frame id of the fleet's reference frame in the poses and /tf (default map)")
    g.add_argument("--ros2-distro", choices=("foxy", "humble", "jazzy"), default=None,
                   help="the robots' ROS 2 distribution: the definitions estimates are written with; foxy and "
                        "humble keys carry no type hash (default jazzy; inputs of any of the three are read)")


def ros_domain(text: str) -> int:
    """A ROS_DOMAIN_ID: a whole number in [0, 232]."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 232:
        raise argparse.ArgumentTypeError(f"{text!r} is not a ROS_DOMAIN_ID (a whole number in 0..232)")
    return value


def ros2_options(args: argparse.Namespace) -> dict:
    """The ServerOptions fields of the ROS 2 options; FleetlocError for one given without --ros2 or a
    $ROS_DOMAIN_ID that is not a domain id."""
    given = [f for f, v in (("--ros2-domain", args.ros2_domain), ("--ros2-map", args.ros2_map),
                            ("--ros2-frame", args.ros2_frame), ("--ros2-distro", args.ros2_distro)) if v is not None]
    if not args.ros2:
        if given:
            raise FleetlocError(f"{given[0]}: only with --ros2")
        return {}
    domain = args.ros2_domain
    if domain is None:
        env = os.environ.get("ROS_DOMAIN_ID", "").strip()
        try:
            domain = ros_domain(env) if env else 0
        except argparse.ArgumentTypeError as exc:
            raise FleetlocError(f"$ROS_DOMAIN_ID: {exc} (or give --ros2-domain)") from None
    if args.ros2_map and not os.path.isfile(args.ros2_map):
        raise FleetlocError(f"--ros2-map {args.ros2_map}: no such file")
    return {"ros2": True, "ros2_domain": domain, "ros2_map": args.ros2_map, "ros2_frame": args.ros2_frame or "map",
            "ros2_distro": args.ros2_distro or "jazzy"}


def server_options(args: argparse.Namespace):
    import dataclasses

    from fleetloc.estimator.shared_graph import GraphConfig
    from fleetloc.transports.server import ServerOptions

    # a fleet's covariances from the root clique's one joint marginal (GraphConfig.newest_in_root)
    graph = GraphConfig(reference_pose=args.reference_pose, newest_in_root=True)
    if getattr(args, "noise_params", None):
        graph = dataclasses.replace(graph, input_noise=Path(args.noise_params).read_text())
    if args.reference_robot not in ("auto", "landmarks"):
        graph = dataclasses.replace(graph, reference_robot=args.reference_robot)
    if args.lag_s:
        graph = dataclasses.replace(graph, lag_s=args.lag_s)
    return ServerOptions(fleet=args.fleet, session=session_options(args, **SESSION_DEFAULTS),
                         graph=graph, rate_hz=args.rate_hz, reorder_s=args.reorder_ms / 1e3,
                         max_future_s=args.max_future_s, log_dir=None if args.no_log else args.log_dir,
                         auto_reference=args.reference_robot == "auto",
                         robot_rate_hz=args.robot_rate_hz, robot_bytes_per_s=args.robot_bytes_per_s,
                         fleet_rate_hz=args.fleet_rate_hz,
                         session_mode=args.session_mode, session_gap_s=args.session_gap_s,
                         standby=args.standby, standby_wait_s=args.standby_wait_s, **ros2_options(args))


def with_log_flags(options, args: argparse.Namespace):
    """`options` with --accept-damaged-log (ServerOptions.accept_damaged_log, which the server's recovery
    passes on as accept_damaged); set only when given, so the default is the dataclass's (refuse)."""
    import dataclasses

    if getattr(args, "accept_damaged_log", False):
        options = dataclasses.replace(options, accept_damaged_log=True)
    return options


def make_rerun(args: argparse.Namespace):
    if not (getattr(args, "rerun", None) or getattr(args, "rerun_serve", False)):
        return None
    from fleetloc.transports.rerun_sink import RerunSink

    return RerunSink(args.rerun, serve=args.rerun_serve)


def run(args: argparse.Namespace) -> int:
    """Serve until ^C / SIGTERM / --duration-s (0), or until the server stops on its own (1, with one
    `fleetloc: error:` line saying why). Setup errors raise FleetlocError (one line, from the CLI)."""
    from fleetloc.transports.server import FleetServer, ServerError, check_log_dir
    from fleetloc.transports.zenoh_session import TransportError

    # FleetServer.start checks it again (the library guard), but the rerun sink it is handed exists by then:
    # checked here first, so no viewer or .rrd file is started for a log that cannot be written
    if not args.no_log:
        try:
            check_log_dir(args.log_dir)
        except ServerError as exc:
            raise FleetlocError(f"--log-dir: {exc} (choose another directory, or --no-log)") from None
    options = with_log_flags(server_options(args), args)  # a ValidationError names what is wrong
    # recovery's one line about a damaged log (recovery.recover, wal.replay_wal) is a WARNING: said even without -v
    for name in ("fleetloc.transports.recovery", "fleetloc.transports.wal"):
        logging.getLogger(name).setLevel(logging.WARNING)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    rerun = make_rerun(args)
    server = None
    announced: set[str] = set()
    try:
        try:
            server = FleetServer(options, rerun=rerun).start()
        except TransportError as exc:
            if getattr(args, "verbose", False) and exc.detail:
                print(f"fleetloc: zenoh said: {exc.detail}", file=sys.stderr)
            raise
        announced = _serve(server, args, stop)
    finally:
        if server is not None:
            server.stop()
        if rerun is not None:
            rerun.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    o = server.options
    if server.error:
        print(f"fleetloc: error: server stopped: {server.error}"
              + (f" (accepted observations are in {o.log_dir})" if o.log_dir else ""), file=sys.stderr, flush=True)
        return 1
    for line in link_lines(server.status(), announced):  # joined in the last poll or the final drain
        print(f"fleetloc serve: {line}", file=sys.stderr, flush=True)
    print(f"fleetloc serve: stopped: {status_line(server.status())}" + (f"; log in {o.log_dir}" if o.log_dir else ""),
          file=sys.stderr, flush=True)
    return 0


def _serve(server, args: argparse.Namespace, stop: threading.Event) -> set[str]:
    """The banner, then status lines (and a line as each robot joins the reference frame) until stop,
    --duration-s or the server's own failure; returns the robots whose joining was announced."""
    o = server.options
    print(f"fleetloc serve: fleet {o.fleet!r}, zenoh {o.session.mode or 'peer'} "
          f"{' '.join(o.session.listen) or ''}{' -> ' + ' '.join(o.session.connect) if o.session.connect else ''}, "
          f"log {o.log_dir or 'off'}" + (f", noise model {args.noise_params}" if getattr(args, "noise_params", None) else "")
          + (f", recovered {server.recovered} observations" if server.recovered else "")
          + (f", ROS 2 domain {o.ros2_domain} ({o.ros2_map or 'the fleetloc topic convention'}, estimates in frame "
             f"{o.ros2_frame!r})" if o.ros2 else ""),
          file=sys.stderr, flush=True)
    if server.session_line:
        print(f"fleetloc serve: {server.session_line}", file=sys.stderr, flush=True)
    said = 0  # role lines printed (a replicated server: standby, took over, stepped down)
    t0 = time.monotonic()
    next_status = t0 + args.status_every_s if args.status_every_s > 0 else math.inf
    announced: set[str] = set()
    while not stop.is_set() and not server.failed.is_set():
        if args.duration_s is not None and time.monotonic() - t0 >= args.duration_s:
            break
        stop.wait(0.2)
        for line in server.role_lines[said:]:
            print(f"[{time.monotonic() - t0:7.1f} s] {line}", file=sys.stderr, flush=True)
            said += 1
        if server.failed.is_set():
            continue
        for line in link_lines(server.status(), announced):
            print(f"[{time.monotonic() - t0:7.1f} s] {line}", file=sys.stderr, flush=True)
        if time.monotonic() >= next_status:
            print(f"[{time.monotonic() - t0:7.1f} s] {status_line(server.status())}", file=sys.stderr, flush=True)
            next_status += args.status_every_s
    return announced


def main(argv: list[str] | None = None) -> int:
    """`python -m fleetloc.tools.serve [-v] OPTIONS`: as `fleetloc [-v] serve OPTIONS`."""
    argv = list(sys.argv[1:] if argv is None else argv)
    verbose = "-v" in argv or "--verbose" in argv
    argv = [a for a in argv if a not in ("-v", "--verbose")]
    p = Parser(prog="fleetloc")
    register(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(["serve", *argv])
    args.verbose = verbose
    return run_parsed(args)


if __name__ == "__main__":
    sys.exit(main())
