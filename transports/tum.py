"""TUM trajectory files (`timestamp_s x y z qx qy qz qw` per line), readable by `evo`.

Planar poses are written with z = 0 and the yaw quaternion (0, 0, sin(theta/2), cos(theta/2)).
Timestamps are written from the integer nanoseconds as `<s>.<ns:09d>` so no float rounding occurs.
Covariances are not part of the format and are dropped. numpy only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fleetloc.estimator.types import Trajectory


def _format_stamp(stamp_ns: int) -> str:
    """Integer nanoseconds -> exact seconds string with 9 decimals (e.g. 1.000000005)."""
    sign = "-" if stamp_ns < 0 else ""
    sec, ns = divmod(abs(int(stamp_ns)), 10**9)
    return f"{sign}{sec}.{ns:09d}"


def _parse_stamp(text: str) -> int:
    """Seconds string (any number of decimals, or scientific notation) -> integer nanoseconds."""
    if "e" in text.lower():
        return int(round(float(text) * 1e9))
    sign = -1 if text.startswith("-") else 1
    whole, _, frac = text.lstrip("+-").partition(".")
    frac = (frac + "0" * 9)[:9]
    return sign * (int(whole or "0") * 10**9 + int(frac))


def write_tum(path: str | Path, traj: Trajectory) -> None:
    """Write `traj` as TUM lines: stamp [s], x y z [m], qx qy qz qw (yaw about +z)."""
    half = traj.xyt[:, 2] / 2.0
    qz, qw = np.sin(half), np.cos(half)
    lines = [f"{_format_stamp(s)} {x:.9f} {y:.9f} 0.0 0.0 0.0 {z:.12f} {w:.12f}"
             for s, (x, y, _), z, w in zip(traj.stamps_ns.tolist(), traj.xyt, qz, qw)]
    Path(path).write_text("".join(line + "\n" for line in lines))


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM file into a planar Trajectory: yaw = atan2(2(qw qz + qx qy), 1 - 2(qy^2 + qz^2)).

    Blank lines and lines starting with '#' are skipped; z, roll and pitch are ignored.
    """
    stamps: list[int] = []
    rows: list[list[float]] = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise ValueError(f"{path}:{lineno}: expected 8 columns, got {len(parts)}")
        stamps.append(_parse_stamp(parts[0]))
        rows.append([float(v) for v in parts[1:]])
    data = np.array(rows, dtype=float).reshape(-1, 7)
    x, y, qx, qy, qz, qw = data[:, 0], data[:, 1], data[:, 3], data[:, 4], data[:, 5], data[:, 6]
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy**2 + qz**2))
    return Trajectory(np.array(stamps, dtype=np.int64), np.column_stack([x, y, yaw]))
