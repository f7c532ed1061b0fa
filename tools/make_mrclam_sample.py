"""Write the embedded MRCLAM excerpt: the first N seconds of every file, same format, gzip-compressed.

    python -m fleetloc.tools.make_mrclam_sample [DATASET_DIR] [--seconds 240] [--out datasets/sample/mrclam6]

Rows are kept verbatim while their stamp is <= t0 + seconds, where t0 is the earliest stamp of any
robot file; the '#' headers are kept and a citation line is added. Barcodes.dat and
Landmark_Groundtruth.dat are copied whole. Output files are `<name>.dat.gz` (gzip mtime 0, so the
bytes are reproducible).
"""

from __future__ import annotations

import argparse
import gzip
from decimal import Decimal, InvalidOperation
from pathlib import Path

from fleetloc.tools.commands import DATA_DEFAULT_HELP, MRCLAM_DS6, data_default

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "datasets" / "sample" / "mrclam6"
WHOLE = ("Barcodes.dat", "Landmark_Groundtruth.dat")


def citation(seconds: float) -> str:
    return (f"# EXCERPT (first {seconds:g} s) of UTIAS MRCLAM Dataset 6, K. Y. K. Leung, Y. Halpern, T. D. Barfoot, "
            "H. H. T. Liu, IJRR 30(8):969-974, 2011, doi:10.1177/0278364911398404; "
            "made by fleetloc.tools.make_mrclam_sample\n")


def _stamp(line: str) -> Decimal | None:
    tok = line.split()
    try:
        return Decimal(tok[0]) if tok else None
    except InvalidOperation:
        return None


def make_sample(src: Path, out: Path, seconds: float) -> dict[str, int]:
    """Write the excerpt; returns bytes written per output file."""
    files = sorted(p for p in src.glob("*.dat"))
    robot_files = [p for p in files if p.name not in WHOLE]
    if not robot_files:
        raise FileNotFoundError(f"no Robot*.dat files in {src}")
    firsts = []
    for p in robot_files:
        with p.open() as fh:
            s = next((_stamp(ln) for ln in fh if ln.strip() and not ln.startswith("#")), None)
        if s is not None:
            firsts.append(s)
    cutoff = min(firsts) + Decimal(str(seconds))
    out.mkdir(parents=True, exist_ok=True)
    sizes = {}
    for p in files:
        lines = p.read_text().splitlines(keepends=True)
        head = [ln for ln in lines if ln.startswith("#")]
        body = [ln for ln in lines if not ln.startswith("#")]
        if p.name not in WHOLE:
            body = [ln for ln in body if (s := _stamp(ln)) is None or s <= cutoff]
        data = "".join([head[0] if head else "", citation(seconds), *head[1:], *body]).encode()
        target = out / f"{p.name}.gz"
        with target.open("wb") as fh, gzip.GzipFile(filename="", mode="wb", fileobj=fh, mtime=0, compresslevel=9) as gz:
            gz.write(data)
        sizes[target.name] = target.stat().st_size
    return sizes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset_dir", nargs="?", type=Path, default=None,
                    help=f"the MRCLAM dataset 6 folder (default {MRCLAM_DS6}, {DATA_DEFAULT_HELP})")
    ap.add_argument("--seconds", type=float, default=240.0, help="excerpt length from the first stamp [s]")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    sizes = make_sample(args.dataset_dir or Path(data_default(MRCLAM_DS6)), args.out, args.seconds)
    for name, n in sizes.items():
        print(f"{name:32s} {n / 1024:8.1f} KiB")
    print(f"{'total':32s} {sum(sizes.values()) / 1024:8.1f} KiB -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
