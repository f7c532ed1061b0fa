"""`fleetloc serve`: the live fusion service (transports.server.FleetServer) from the command line."""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time

from fleetloc.transports.zenoh_session import DEFAULT_ENDPOINT

EPILOG = """\
Robots publish to  fleetloc/<fleet>/<robot>/obs/<kind>   (JSON, see `fleetloc schema KIND`)
Estimates on       fleetloc/<fleet>/<robot>/estimate     (pose + covariance in the reference frame,
                                                          ref_T_odom, linked, stale, stamp)
Snapshot query     fleetloc/<fleet>/estimate/all | /<robot>
Refusals on        fleetloc/<fleet>/<robot>/rejected     (with the reason)
Every accepted observation is logged to --log-dir before it is applied; restarting with the same
--log-dir rebuilds the state from it (nothing acknowledged is lost).

examples:
  fleetloc serve                                   # peer on tcp/127.0.0.1:7447, log in ./fleetloc-log
  fleetloc serve --mode router --listen tcp/0.0.0.0:7447   # also the fleet's Zenoh router
  fleetloc serve --zenoh-config deploy/secure/server.json5 # TLS / user-password / ACL, as Zenoh documents
"""


def add_session_args(p: argparse.ArgumentParser, *, listen_default: str | None) -> None:
    """Zenoh options shared by serve and simulate."""
    p.add_argument("--fleet", default="default", help="fleet id: the <fleet> chunk of every key (default 'default')")
    p.add_argument("--mode", choices=("peer", "router", "client"), default=None,
                   help="Zenoh mode (default peer; 'router' makes this process the fleet's router, no daemon needed)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable){f', default {listen_default}' if listen_default else ''}")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint of a router/peer to join (repeatable)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration, passed through untouched")
    p.add_argument("--multicast", action="store_true", help="enable multicast scouting (off by default)")


def session_options(args: argparse.Namespace, *, listen_default: str | None, mode_default: str | None = None):
    from fleetloc.transports.zenoh_session import SessionOptions

    listen = args.listen if args.listen is not None else ([listen_default] if listen_default and not args.zenoh_config else [])
    return SessionOptions(mode=args.mode or (None if args.zenoh_config else mode_default), listen=tuple(listen),
                          connect=tuple(args.connect), config_file=args.zenoh_config, multicast=args.multicast)


def _pose(text: str) -> tuple[float, float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) != 3 or not all(math.isfinite(v) for v in parts):
        raise argparse.ArgumentTypeError(f"expected x,y,theta (three finite numbers), got {text!r}")
    return parts[0], parts[1], parts[2]


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="run the live fusion service robots publish to over Zenoh",
                              description=__doc__, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_session_args(p, listen_default=DEFAULT_ENDPOINT)
    p.add_argument("--log-dir", default="fleetloc-log", help="write-ahead log directory (default ./fleetloc-log)")
    p.add_argument("--no-log", action="store_true", help="no write-ahead log (nothing survives a restart)")
    p.add_argument("--reference-robot", default="auto",
                   help="robot whose odometry frame is the reference frame; 'auto' (default) = the first robot "
                        "whose odometry arrives; 'landmarks' = the frame of the LandmarkPosition priors")
    p.add_argument("--reference-pose", type=_pose, default=(0.0, 0.0, 0.0), metavar="X,Y,THETA",
                   help="the reference robot's start pose (default 0,0,0)")
    p.add_argument("--rate-hz", type=float, default=25.0, help="estimate update/publish rate (default 25)")
    p.add_argument("--reorder-ms", type=float, default=20.0, help="reorder buffer depth in data time (default 20)")
    p.add_argument("--max-future-s", type=float, default=5.0,
                   help="refuse observations stamped further ahead of this clock (default 5; 'inf' for accelerated "
                        "replays of future-stamped data)")
    p.add_argument("--lag-s", type=float, default=60.0,
                   help="bounded-cost mode: the smoother keeps the last LAG_S seconds, older information enters as "
                        "a fixed Gaussian marginal, memory stays flat (default 60; 0 = keep everything, exact)")
    p.add_argument("--rerun", metavar="FILE.rrd", help="also write a rerun recording of the estimates")
    p.add_argument("--rerun-serve", action="store_true", help="serve the rerun web viewer (prints its URL)")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many seconds (default: run until ^C)")
    p.add_argument("--status-every-s", type=float, default=5.0, help="print a status line this often (0: never)")
    p.set_defaults(func=run)


def server_options(args: argparse.Namespace):
    import dataclasses

    from fleetloc.estimator.shared_graph import GraphConfig
    from fleetloc.transports.server import ServerOptions

    graph = GraphConfig(reference_pose=args.reference_pose)
    if args.reference_robot not in ("auto", "landmarks"):
        graph = dataclasses.replace(graph, reference_robot=args.reference_robot)
    if args.lag_s:
        graph = dataclasses.replace(graph, lag_s=args.lag_s)
    return ServerOptions(fleet=args.fleet, session=session_options(args, listen_default=DEFAULT_ENDPOINT),
                         graph=graph, rate_hz=args.rate_hz, reorder_s=args.reorder_ms / 1e3,
                         max_future_s=args.max_future_s, log_dir=None if args.no_log else args.log_dir,
                         auto_reference=args.reference_robot == "auto")


def make_rerun(args: argparse.Namespace):
    if not (getattr(args, "rerun", None) or getattr(args, "rerun_serve", False)):
        return None
    from fleetloc.transports.rerun_sink import RerunSink

    return RerunSink(args.rerun, serve=args.rerun_serve)


def run(args: argparse.Namespace) -> int:
    from fleetloc.transports.server import FleetServer

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    rerun = make_rerun(args)
    server = FleetServer(server_options(args), rerun=rerun).start()
    o = server.options
    print(f"fleetloc serve: fleet {o.fleet!r}, zenoh {o.session.mode or 'peer'} "
          f"{' '.join(o.session.listen) or ''}{' -> ' + ' '.join(o.session.connect) if o.session.connect else ''}, "
          f"log {o.log_dir or 'off'}" + (f", recovered {server.recovered} observations" if server.recovered else ""),
          file=sys.stderr, flush=True)
    t0 = time.monotonic()
    next_status = t0 + args.status_every_s if args.status_every_s > 0 else math.inf
    try:
        while not stop.is_set():
            if args.duration_s is not None and time.monotonic() - t0 >= args.duration_s:
                break
            stop.wait(0.2)
            if time.monotonic() >= next_status:
                c = server.stats.counts
                print(f"[{time.monotonic() - t0:7.1f} s] received {c['received']} accepted {server.core.counts['accepted']} "
                      f"rejected {c['rejected']} duplicate {c['duplicate']} robots {len(server.core.robots)} "
                      f"stale {len(server.stale)} buffered {server.core.buffered}", file=sys.stderr, flush=True)
                next_status += args.status_every_s
    finally:
        server.stop()
        if rerun is not None:
            rerun.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fleetloc")
    register(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(["serve", *(sys.argv[1:] if argv is None else argv)])
    logging.basicConfig(level=logging.WARNING)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
