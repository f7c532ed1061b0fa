"""Physical floors and ceilings of every sigma, covariance and value an observation carries.

Why: a covariance can be symmetric positive definite and still poison the graph. diag(1e-300)
(or 1e-12) on a relative pose between two linked robots gives a square-root information of
1e150 next to odometry's 1e2: iSAM2's elimination finds the system indeterminate, every later
update fails, and the observation is already in the log. No sensor on a ground robot measures a
position to better than 10 um (motion capture: 0.1 mm) or a heading to better than 10 microradians,
and none is so vague
that its sigma exceeds 10 km: anything outside these bands is a unit or encoding error, refused at
admission with the field, the value and the band.

The bands, per unit (sigma = square root of a variance; for a covariance matrix each diagonal
entry is checked, and its correlation matrix must be well conditioned):

| quantity                        | unit          | sigma floor | sigma ceiling |
|---------------------------------|---------------|-------------|---------------|
| length (range, position)        | m             | 1e-5        | 1e4           |
| angle (bearing, heading)        | rad           | 1e-5        | 10            |
| linear rate noise density       | m / sqrt(s)   | 1e-6        | 1e3           |
| angular rate noise density      | rad / sqrt(s) | 1e-7        | 1e2           |

Odometry given as increments (delta_cov_3x3 over start_ns..stamp_ns) is checked as a density, its
sigma over the square root of the interval, against the rate bands: the sigma of one step shrinks
with the step.

Values: lengths |x| <= 1e6 m (a site, not a continent), angles |theta| <= 100 rad (a wrapped angle
carried as a huge number loses its digits), speeds |v| <= 100 m/s and turn rates |w| <= 100 rad/s.
Correlation: the smallest eigenvalue of a covariance's correlation matrix is at least
MIN_CORRELATION_EIGENVALUE (1e-6, a condition number of 1e6): a matrix whose rows are nearly
parallel is as singular as a tiny one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from fleetloc.factors.errors import ValidationError

#: unit name -> (sigma floor, sigma ceiling), see the module docstring
SIGMA_BANDS: dict[str, tuple[float, float]] = {
    "m": (1e-5, 1e4),
    "rad": (1e-5, 10.0),
    "m/sqrt(s)": (1e-6, 1e3),
    "rad/sqrt(s)": (1e-7, 1e2),
}
#: unit name -> the largest magnitude of a value in that unit
VALUE_CEILINGS: dict[str, float] = {"m": 1e6, "rad": 100.0, "m/s": 100.0, "rad/s": 100.0}
MIN_CORRELATION_EIGENVALUE = 1e-6

#: the units of a pose (x, y, theta) and of a position (x, y)
POSE_UNITS = ("m", "m", "rad")
POSITION_UNITS = ("m", "m")
TWIST_UNITS = ("m/s", "m/s", "rad/s")
TWIST_PSD_UNITS = ("m/sqrt(s)", "m/sqrt(s)", "rad/sqrt(s)")

#: covariances already found within their bands (robots send the same few matrices): a dict hit
#: instead of an eigenvalue decomposition; bounded, cleared when full
_CHECKED: dict[tuple, tuple[str, ...]] = {}
_CHECKED_MAX = 4096


def check_sigma(field: str, sigma: float, unit: str) -> None:
    """A standard deviation [unit] inside its band (the caller has checked it is finite and > 0)."""
    lo, hi = SIGMA_BANDS[unit]
    if not lo <= sigma <= hi:
        raise ValidationError(field, sigma, f"sigma must be in [{lo:g}, {hi:g}] {unit}")


def check_values(field: str, values: Sequence[float], units: Sequence[str]) -> None:
    """Each value's magnitude under its unit's ceiling (the caller has checked they are finite)."""
    for i, (v, unit) in enumerate(zip(values, units)):
        limit = VALUE_CEILINGS[unit]
        if abs(v) > limit:
            raise ValidationError(f"{field}[{i}]", v, f"|value| must be <= {limit:g} {unit}")


def check_covariance_bands(field: str, cov: tuple[tuple[float, ...], ...], units: Sequence[str],
                           over_s: float | None = None) -> None:
    """A covariance (already checked symmetric positive definite) whose diagonal sigmas lie in their
    units' bands and whose correlation matrix has no eigenvalue below MIN_CORRELATION_EIGENVALUE.

    over_s: the covariance is of an increment over this many seconds, checked as a noise density
    (sigma / sqrt(over_s) in the `units`, which are then per sqrt(s)): a 10 ms odometry step of a
    good wheel has a sigma of 5e-5 m, a density of 5e-4 m/sqrt(s)."""
    units = tuple(units)
    for i, unit in enumerate(units):
        sigma = math.sqrt(cov[i][i] / over_s) if over_s else math.sqrt(cov[i][i])
        lo, hi = SIGMA_BANDS[unit]
        if not lo <= sigma <= hi:
            per = f" over {over_s:g} s" if over_s else ""
            raise ValidationError(f"{field}[{i}][{i}]", cov[i][i], f"sigma {sigma:.3g} {unit}{per} must be in "
                                                                   f"[{lo:g}, {hi:g}] {unit}")
    if _CHECKED.get(cov) == units:
        return
    m = np.asarray(cov, dtype=float)
    d = 1.0 / np.sqrt(np.diag(m))
    smallest = float(np.linalg.eigvalsh(m * d[:, None] * d[None, :])[0])
    if smallest < MIN_CORRELATION_EIGENVALUE:
        raise ValidationError(field, cov, f"nearly singular: its correlation matrix's smallest eigenvalue "
                                          f"{smallest:.3g} is below {MIN_CORRELATION_EIGENVALUE:g}")
    if len(_CHECKED) >= _CHECKED_MAX:
        _CHECKED.clear()
    _CHECKED[cov] = units
