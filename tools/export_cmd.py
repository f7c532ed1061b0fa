"""`fleetloc export rosbag2 SOURCE OUT`: any replay source as a rosbag2 folder (MCAP storage) with
exactly the fleetloc ROS 2 convention's topics (docs/ros2.md): `/<robot>/odom` (nav_msgs/Odometry),
`/<robot>/fleetloc/<kind>` (fleetloc_msgs), `/<robot>/ground_truth` (geometry_msgs/PoseStamped).
The source's reference robot, start, start poses and landmarks go in the bag's metadata, so
`fleetloc replay OUT` gives the source's numbers. SOURCE: an MRCLAM directory, sample:mrclam6, a
TIERS .pyfg file, sample:tiers, a sim: team, or a fleetloc server log (.mcap file or log directory:
its accepted observations and logged truth)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fleetloc.factors.errors import FleetlocError
from fleetloc.tools.commands import positive_float, positive_int
from fleetloc.tools.progress import progress_bar
from fleetloc.tools.sources import source_kind


def register(subparsers) -> None:
    """Add `export` (and its `rosbag2` format) to the fleetloc commands."""
    e = subparsers.add_parser("export", help="write a replay source in another format (rosbag2)")
    formats = e.add_subparsers(dest="export_format", required=True)
    p = formats.add_parser("rosbag2", help="any replay source as a rosbag2 MCAP folder of the fleetloc ROS 2 topics",
                           description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                           epilog="example:\n  fleetloc export rosbag2 sample:mrclam6 out/bag && "
                                  "fleetloc replay out/bag --report out/r")
    p.add_argument("source", help="MRCLAM directory, sample:mrclam6, a TIERS .pyfg file, sample:tiers, sim:[OPTIONS] "
                                  "or a fleetloc server log (as `fleetloc replay` takes them)")
    p.add_argument("out", help="the bag folder to create (it must not exist: a bag is never overwritten)")
    p.add_argument("--mode", choices=("relative", "landmarks"), default="relative",
                   help="which observations of a dataset: relative (odometry + robot-robot measurements) or "
                        "landmarks (also the landmark measurements and the landmark map) (default relative; "
                        "not for a server log, which is written as logged)")
    p.add_argument("--time-limit", type=positive_float, default=None, metavar="S",
                   help="only the first S seconds (default: all; not for a server log)")
    p.add_argument("--session", type=positive_int, default=None, metavar="N",
                   help="a server log only: its session N (default the last)")
    p.add_argument("--distro", choices=("foxy", "humble", "jazzy"), default="jazzy",
                   help="the ROS 2 distribution whose message definitions the bag embeds (default jazzy; "
                        "the messages written are the same in all three)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (default: shown on stderr)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fleetloc.transports.ros2.export import ReplayFrame, write_rosbag2

    out = Path(args.out)
    if out.exists():
        raise FleetlocError(f"{out}: exists (a bag is never overwritten: remove it or choose another folder)")
    if not out.parent.is_dir():
        raise FleetlocError(f"{out.parent}: no such folder to create the bag in")
    kind = source_kind(args.source)
    if kind == "g2o":
        raise FleetlocError(f"{args.source}: a .g2o pose graph has no observations to export (only its factors)")
    if kind == "rosbag2":
        raise FleetlocError(f"{args.source}: already a rosbag2 folder")
    if kind == "log":
        if args.time_limit is not None or args.mode != "relative":
            raise FleetlocError("--mode / --time-limit: not for a server log, which is written as logged")
        data = _log_source(args.source, args.session)
    else:
        if args.session is not None:
            raise FleetlocError(f"--session {args.session}: only for a server log")
        from fleetloc.tools.sources import load_source

        data = load_source(args.source, args.mode, args.time_limit)
    landmarks = getattr(data, "landmarks", None) or {}
    frame = ReplayFrame(int(data.start_ns), dict(data.initial_poses), dict(landmarks))
    counts = write_rosbag2(out, data.observations, data.truth, data.reference_robot, args.distro, frame,
                           progress=progress_bar(not args.no_progress, unit="msg"))
    truth = sum(n for t, n in counts.items() if t.endswith("/ground_truth"))
    print(f"{out}: {sum(counts.values())} messages on {len(counts)} topics ({len(data.observations)} observations "
          f"of {args.source}, {truth} truth poses; reference robot {data.reference_robot or 'none: the landmarks'})",
          file=sys.stderr)
    return 0


def _log_source(path: str, session: int | None):
    """A server log's accepted observations and logged truth (transports.log_source)."""
    from fleetloc.transports.log_source import load_log

    try:
        return load_log(path, session=session)
    except (OSError, ValueError) as exc:
        raise FleetlocError(f"{path}: {exc}") from None
