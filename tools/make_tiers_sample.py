"""Write the embedded TIERS excerpt `sample:tiers`: the first N seconds of the TIERS UWB PyFactorGraph
file, rows verbatim.

    python -m fleetloc.tools.make_tiers_sample [PYFG_FILE] [--seconds 60] [--out datasets/sample/tiers/tiers.pyfg]

A VERTEX_SE2 is kept while its stamp is <= t0 + seconds (t0 the earliest stamp of the file), an
EDGE_SE2 or EDGE_RANGE while its stamp is and both of its vertices are kept; every VERTEX_XY is
kept. '#' lines at the top cite the source (datasets.pyfg skips them).
"""

from __future__ import annotations

import argparse
from decimal import Decimal
from pathlib import Path

from fleetloc.tools.commands import DATA_DEFAULT_HELP, TIERS_PYFG, Parser, data_default, run_parsed

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "datasets" / "sample" / "tiers" / "tiers.pyfg"
CITATION = ("# EXCERPT (first {seconds:g} s) of the TIERS multi-robot UWB dataset in PyFactorGraph text: Yu, Catalano, "
            "Torrico Moron, Salimpour, Westerlund, Pena Queralta, arXiv:2304.06264 (2023), TIERS lab, Univ. of Turku;\n"
            "# converted by Papalia et al., arXiv:2302.11614 (github.com/MarineRoboticsGroup/cora, "
            "examples/data/tiers.pyfg, commit 015dc43340ca3aed07226bee1727ea929536fd01);\n"
            "# made by fleetloc.tools.make_tiers_sample\n")


def excerpt(lines: list[str], seconds: float) -> list[str]:
    """The rows of the first `seconds` (module docstring), in their order."""
    rows = [line.split() for line in lines]
    stamped = [Decimal(r[1]) for r in rows if r and r[0] in ("VERTEX_SE2", "EDGE_SE2", "EDGE_RANGE")]
    cutoff = min(stamped) + Decimal(str(seconds))
    kept = {r[2] for r in rows if r and r[0] == "VERTEX_SE2" and Decimal(r[1]) <= cutoff}
    kept |= {r[1] for r in rows if r and r[0] == "VERTEX_XY"}  # landmarks: no stamp, always kept
    out = []
    for line, r in zip(lines, rows):
        if not r or r[0].startswith("#"):
            continue
        if (r[0] == "VERTEX_XY" or (r[0] == "VERTEX_SE2" and r[2] in kept)
                or (r[0] in ("EDGE_SE2", "EDGE_RANGE") and Decimal(r[1]) <= cutoff and {r[2], r[3]} <= kept)):
            out.append(line if line.endswith("\n") else line + "\n")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = Parser(prog="python -m fleetloc.tools.make_tiers_sample", description=__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pyfg", nargs="?", default=None, help=f"the TIERS .pyfg file (default {TIERS_PYFG}, {DATA_DEFAULT_HELP})")
    ap.add_argument("--seconds", type=float, default=60.0, help="seconds kept from the start (default 60)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output file (default {DEFAULT_OUT})")
    ap.set_defaults(func=_run)
    return run_parsed(ap.parse_args(argv))


def _run(args: argparse.Namespace) -> int:
    src = Path(args.pyfg or data_default(TIERS_PYFG))
    rows = excerpt(src.read_text().splitlines(keepends=True), args.seconds)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(CITATION.format(seconds=args.seconds) + "".join(rows))
    print(f"wrote {args.out}: {len(rows)} rows, {args.out.stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
