"""Spatio-temporal correspondences: two cameras' marker tracks matched by timestamp (seed 002).

A `MarkerTrack` is one camera's marker detections: stamps_ns (N,) in that robot's clock (clocks are
synchronised, up to an unknown sync error) and pixel centroids uv (N, 2). The two cameras do not
expose at the same instants, so camera b's track is linearly interpolated at camera a's stamps
between the two b detections that bracket it, when both lie within `max_gap_s` of it (otherwise that
a detection has no partner). A sync error delta (b's clock = true + delta) makes the interpolated b
position the marker's position at t - delta: an error of speed x delta on the floor, which is what the
time-sync sweep measures. `sync_offset_s` subtracts a known offset from b's stamps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fleetloc.factors.errors import ValidationError


@dataclass(frozen=True)
class MarkerTrack:
    """stamps_ns: (N,) int64 increasing;  uv: (N, 2) float pixel centroids."""

    stamps_ns: np.ndarray
    uv: np.ndarray

    def __post_init__(self) -> None:
        s = np.asarray(self.stamps_ns, dtype=np.int64)
        uv = np.asarray(self.uv, dtype=float).reshape(-1, 2)
        if len(s) != len(uv):
            raise ValidationError("uv", uv.shape, f"must have one row per stamp ({len(s)})")
        if len(s) > 1 and np.any(np.diff(s) <= 0):
            raise ValidationError("stamps_ns", "not increasing", "detections must be in strictly increasing time")
        object.__setattr__(self, "stamps_ns", s)
        object.__setattr__(self, "uv", uv)

    def __len__(self) -> int:
        return len(self.stamps_ns)


@dataclass(frozen=True)
class Correspondences:
    """uv_a[i] and uv_b[i] image the same marker position at stamps_ns[i] (camera a's stamp)."""

    stamps_ns: np.ndarray
    uv_a: np.ndarray
    uv_b: np.ndarray

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def subsample(self, n: int) -> "Correspondences":
        """At most n correspondences, evenly spread in time."""
        if len(self) <= n:
            return self
        idx = np.round(np.linspace(0, len(self) - 1, n)).astype(int)
        return Correspondences(self.stamps_ns[idx], self.uv_a[idx], self.uv_b[idx])


def match_by_time(a: MarkerTrack, b: MarkerTrack, max_gap_s: float = 0.03,
                  sync_offset_s: float = 0.0) -> Correspondences:
    """Pair every detection of a with b's track interpolated at its stamp (see module doc)."""
    if not max_gap_s > 0:
        raise ValidationError("max_gap_s", max_gap_s, "must be > 0")
    tb = b.stamps_ns - int(round(sync_offset_s * 1e9))
    ta = a.stamps_ns
    if len(ta) == 0 or len(tb) < 2:
        return Correspondences(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)))
    j = np.searchsorted(tb, ta, side="right")  # tb[j-1] <= ta < tb[j]
    ok = (j > 0) & (j < len(tb))
    j0, j1 = np.clip(j - 1, 0, len(tb) - 1), np.clip(j, 0, len(tb) - 1)
    gap = int(round(max_gap_s * 1e9))
    ok &= (ta - tb[j0] <= gap) & (tb[j1] - ta <= gap)
    exact = tb[j0] == ta
    ok |= exact & (j > 0)
    span = np.maximum(tb[j1] - tb[j0], 1)
    w = np.where(exact, 0.0, (ta - tb[j0]) / span)[:, None]
    uv_b = (1.0 - w) * b.uv[j0] + w * b.uv[j1]
    return Correspondences(ta[ok], a.uv[ok], uv_b[ok])
