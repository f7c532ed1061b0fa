"""`fleetloc calibrate SOURCE --out calib.json`: the noise models identified from the observations
alone, no motion capture (tools/calibration, docs/calibration.md), written as the JSON
`fleetloc replay|report ... --noise-params` takes.

SOURCE: an MRCLAM directory or `sample:mrclam6` (a NoiseParams file), a TIERS .pyfg file or
`sample:tiers` (a TIERS noise file), or a fleetloc server log (a --log-dir directory or .mcap file
of a range-bearing team: a NoiseParams file for `fleetloc serve --noise-params`; its last session,
in relative mode unless the log holds a landmark map). The truth files are never read: the same observations give the
same bytes whatever the truth says. A parameter the data cannot identify keeps its nominal value and
is named, with why, on stderr; the file is written all the same.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fleetloc.factors.errors import FleetlocError


def register(subparsers) -> None:
    """Add `calibrate` to the fleetloc commands."""
    c = subparsers.add_parser("calibrate", help="identify the noise models from the observations alone (no mocap)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("source", help="MRCLAM directory, sample:mrclam6, a TIERS .pyfg file, sample:tiers, or a fleetloc "
                                     "server log (--log-dir directory or .mcap file)")
    c.add_argument("--out", required=True, type=Path, help="the noise JSON to write (what --noise-params takes)")
    c.add_argument("--mode", choices=("relative", "landmarks"), default="landmarks",
                   help="landmarks (default): with the surveyed landmarks / anchors, which fix the scale; "
                        "relative: robot-to-robot only (the mean range scale then stays nominal: the data "
                        "cannot tell it, docs/calibration.md)")
    c.add_argument("--until-s", type=float, default=None, metavar="S",
                   help="use only the first S seconds of the run (default: all)")
    c.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fleetloc.tools.calibration.engine import calibrate_problem, problem_for
    from fleetloc.tools.commands import check_writable_file

    check_writable_file("--out", args.out)
    if args.until_s is not None and not args.until_s > 0:
        raise FleetlocError(f"--until-s {args.until_s}: must be > 0 seconds")
    cal = calibrate_problem(problem_for(args.source, args.mode, until_s=args.until_s))
    args.out.write_text(json.dumps(cal.to_dict(), indent=1) + "\n")
    unidentified = [e for e in cal.estimates if e.why.startswith("not identified")]
    for e in unidentified:  # what the data could not tell: said one a line (the report has every verdict)
        print(f"fleetloc calibrate: {e.name}: kept at nominal {e.nominal:g}, {e.why}", file=sys.stderr)
    applied = sum(e.applied for e in cal.estimates)
    print(f"fleetloc calibrate: {applied} of {len(cal.estimates)} parameters applied, {len(unidentified)} not "
          f"identified, the rest within their standard error of nominal; {cal.seconds:.1f} s; wrote {args.out} "
          f"(use it with --noise-params)", file=sys.stderr)
    return 0
