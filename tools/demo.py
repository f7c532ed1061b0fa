"""`fleetloc demo`: the whole system in one command, on loopback, nothing to install.

Starts a fleetloc server (a Zenoh peer on a free 127.0.0.1 port, write-ahead log in DIR/log), one
RobotClient per simulated robot (each its own Zenoh session), streams the simulated team at --speed,
shows progress, then re-estimates the log and writes the same report.json layout as `fleetloc replay`
(isam2 = the estimates the server published live; batch, EKF and dead reckoning on the same data).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from fleetloc.tools.commands import check_writable_dir, check_writable_file
from fleetloc.tools.simulate import add_scene_args, make_scene


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="server + simulated team on loopback, live progress, accuracy report",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scene_args(p, robots=4, duration_s=60.0, speed=4.0)
    p.add_argument("--report", metavar="DIR", default="out/demo",
                   help="report folder, the server's log in DIR/log (default out/demo)")
    p.add_argument("--rerun", metavar="FILE.rrd", help="also write a rerun recording (estimates, truth; default: none)")
    p.add_argument("--rerun-serve", action="store_true",
                   help="serve the rerun web viewer while the demo runs and print its URL (default: off)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (default: shown on stderr)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fleetloc.estimator.shared_graph import GraphConfig
    from fleetloc.tools.progress import progress_bar
    from fleetloc.tools.replay_log import report_log
    from fleetloc.tools.serve import make_rerun
    from fleetloc.transports.server_status import link_lines
    from fleetloc.transports.client import RobotClient
    from fleetloc.transports.server import FleetServer, ServerOptions
    from fleetloc.transports.streamer import robots_of, stream
    from fleetloc.transports.zenoh_session import SessionOptions, on_free_port

    check_writable_dir("--report", args.report)
    if args.rerun:
        check_writable_file("--rerun", args.rerun)
    scene = make_scene(args)
    out = Path(args.report)
    log_dir = out / "log"
    if log_dir.exists():
        shutil.rmtree(log_dir)
    ref = scene.reference_robot
    graph = GraphConfig(reference_robot=ref, reference_pose=scene.initial_poses[ref])
    rerun = make_rerun(args)
    def start(ep: str) -> FleetServer:
        options = ServerOptions(fleet="demo", session=SessionOptions(listen=(ep,)), graph=graph, log_dir=str(log_dir))
        return FleetServer(options, rerun=rerun).start()

    t0 = time.perf_counter()
    server = on_free_port(start)
    endpoint = server.options.session.listen[0]
    print(f"fleetloc demo: server on {endpoint}, {args.robots} simulated robots, {args.duration_s:g} s of data at "
          f"{args.speed:g}x, log {log_dir}", file=sys.stderr)
    with server:
        clients = {r: RobotClient("demo", r, connect=(endpoint,), estimates_of=None)
                   for r in robots_of(scene.observations)}
        try:
            if rerun is not None:
                for r, tr in scene.truth.items():
                    rerun.log_trajectory(r, tr)
            res = stream(scene.observations, clients, speed=args.speed, truth=scene.truth,
                         progress=progress_bar(not args.no_progress))
            acked = all(c.wait_acked(30.0) for c in clients.values())
            server.wait_idle(30.0)
            for line in link_lines(server.status(), set()):  # what the live server's graph did
                print(f"fleetloc demo: server: {line}", file=sys.stderr)
        finally:
            for c in clients.values():
                c.close()
        counts = dict(server.stats.counts)
    if rerun is not None:
        rerun.close()
    print(f"streamed {res.published} observations in {res.wall_s:.1f} s, all acknowledged: {acked}; server "
          f"counts {counts}", file=sys.stderr)
    report_log(str(log_dir), str(out), progress=progress_bar(not args.no_progress),
               extra={"demo": {"robots": args.robots, "duration_s": args.duration_s, "speed": args.speed,
                               "seed": args.seed, "endpoint": endpoint, "all_acknowledged": acked,
                               "server_counts": counts, "wall_s": time.perf_counter() - t0}})
    return 0 if acked else 1
