"""`fleetloc simulate`: publish a simulated team (or a dataset) into a running fleetloc server."""

from __future__ import annotations

import argparse
import sys
import time

from fleetloc.tools.commands import non_negative_float, non_negative_int, positive_float, positive_int, team_size
from fleetloc.tools.serve import add_session_args, session_options
from fleetloc.transports.zenoh_session import DEFAULT_ENDPOINT

EPILOG = """\
The simulated team (datasets/sim_team.py): differential-drive robots r0..rN-1 on smooth random paths;
odometry = commanded twist + white noise (sigma_v 0.02 m/s sqrt(s), sigma_w 0.02 rad/s sqrt(s)),
range-bearing between robots within 8 m and a 180 deg field of view (sigma 5 cm, 0.01 rad).
Stamps are placed so the whole run lies in the past of the wall clock (accepted at any --speed).
Ground truth is published on fleetloc/<fleet>/<robot>/truth; the server logs it for scoring:
  fleetloc replay fleetloc-log --report out/live

examples:
  fleetloc serve &  fleetloc simulate --robots 5 --duration-s 120 --speed 4
  fleetloc simulate --source sample:mrclam6 --speed 10    # stream the embedded MRCLAM excerpt
"""


#: each robot's session is a client of the server `fleetloc serve` starts by default
SESSION_DEFAULTS = {"mode_default": "client", "listen_default": None, "connect_default": DEFAULT_ENDPOINT}


def add_scene_args(p: argparse.ArgumentParser, *, robots: int = 4, duration_s: float = 60.0,
                   speed: float = 1.0) -> None:
    p.add_argument("--robots", type=team_size, default=robots, help=f"simulated robots, at least 2 (default {robots})")
    p.add_argument("--duration-s", type=positive_float, default=duration_s,
                   help=f"simulated seconds (default {duration_s:g})")
    p.add_argument("--odom-hz", type=positive_float, default=20.0, help="odometry rate per robot in Hz (default 20)")
    p.add_argument("--meas-hz", type=positive_float, default=2.0,
                   help="inter-robot measurement rate per robot in Hz (default 2)")
    p.add_argument("--max-targets", type=positive_int, default=None,
                   help="robots each robot measures per tick, the nearest (default: all in view)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="simulation seed (default 0)")
    p.add_argument("--speed", type=positive_float, default=speed,
                   help=f"time scale: 4 = four times faster than real time (default {speed:g})")


def make_scene(args: argparse.Namespace):
    """The simulated team, stamped so that it ends now (all stamps in the wall clock's past)."""
    from fleetloc.datasets.sim_team import simulate_team

    start = time.time_ns() - int(args.duration_s * 1e9) - 1_000_000_000
    return simulate_team(args.robots, args.duration_s, odom_hz=args.odom_hz, meas_hz=args.meas_hz, seed=args.seed,
                         start_ns=start, max_targets=args.max_targets)


def register(subparsers) -> None:
    p = subparsers.add_parser("simulate", help="publish a simulated team or a dataset into a running server",
                              description=__doc__, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_session_args(p, **SESSION_DEFAULTS)
    add_scene_args(p)
    p.add_argument("--source", default=None,
                   help="stream a dataset instead of simulating a team (MRCLAM directory, sample:mrclam6 or a TIERS "
                        ".pyfg file; a sim: source too), at --speed (default: simulate)")
    p.add_argument("--dataset-mode", choices=("relative", "landmarks"), default="relative",
                   help="which dataset measurements to stream: relative = robot-robot only, landmarks = also those "
                        "to landmarks and the landmark map (default relative)")
    p.add_argument("--no-truth", action="store_true", help="do not publish ground truth (default: published)")
    p.add_argument("--ack-timeout-s", type=non_negative_float, default=30.0,
                   help="wait this long in seconds for the server's acks after the last observation (default 30)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (default: shown on stderr)")
    p.set_defaults(func=run)


def open_clients(fleet: str, robots: list[str], session) -> dict:
    from fleetloc.transports.client import RobotClient

    clients: dict = {}
    try:
        for r in robots:
            clients[r] = RobotClient(fleet, r, session=session, estimates_of=None)
    except BaseException:
        for c in clients.values():
            c.close()
        raise
    return clients


def run(args: argparse.Namespace) -> int:
    from fleetloc.tools.progress import progress_bar
    from fleetloc.tools.sources import load_source
    from fleetloc.transports.streamer import robots_of, stream

    if args.source:
        data = load_source(args.source, args.dataset_mode)
        observations, truth = data.observations, data.truth
    else:
        scene = make_scene(args)
        observations, truth = scene.observations, scene.truth
    session = session_options(args, **SESSION_DEFAULTS)
    clients = open_clients(args.fleet, robots_of(observations), session)
    try:
        res = stream(observations, clients, speed=args.speed, truth=None if args.no_truth else truth,
                     progress=progress_bar(not args.no_progress))
        ok = all(c.wait_acked(args.ack_timeout_s) for c in clients.values())
        print(f"fleetloc simulate: published {res.published} observations from {len(clients)} robots in "
              f"{res.wall_s:.1f} s; {'all acknowledged' if ok else 'NOT all acknowledged: is the server running?'}",
              file=sys.stderr)
        return 0 if ok else 1
    finally:
        for c in clients.values():
            c.close()
