"""DMLS closed form: the Pawn's pose in the Detector's frame from the two handshake positions.

Inputs (docs/architecture.md §6, seed 000 section 4.4, with the paper's typos corrected):
- r_P = (x_P, y_P): the Pawn's centre in the Detector's frame (the Detector's costmap) [m];
- r_D = (x_D, y_D): the Detector's centre in the Pawn's frame (the Pawn's costmap) [m].

With phi the Pawn's heading in the Detector's frame and R(phi) the 2D rotation,
r_D0 = r'_D - r_P = -r_P (the Detector relative to the Pawn, in Detector axes; r'_D = 0 since each
costmap is centred on its robot) and r_D = R(phi)^T r_D0, so

    cos phi = (x_D0 x_D + y_D0 y_D) / |r_D0|^2,   sin phi = (y_D0 x_D - x_D0 y_D) / |r_D0|^2,
    phi = atan2(sin phi, cos phi)

(the paper's Eq. 18 repeats Eq. 17's numerator; atan2 replaces the +-arccos/arcsin disambiguation).
Both numerators share the factor |r_D| |r_D0|, so atan2 is exact even when noise makes |r_D| differ
from |r_P|; that difference is the handshake's consistency check (both are the same distance).

Position: both robots measure the same range, so the Pawn's position is taken along the Detector's
bearing of it at the mean range rho = (|r_P| + |r_D|) / 2 (the bearing of -R(phi) r_D equals that of
r_P by construction of phi, so this is the least-squares combination of the two measurements).

Covariance: each centre is measured with isotropic standard deviation sigma_P (Detector side) and
sigma_D (Pawn side) [m]; the 3x3 covariance of (x, y, phi) is J diag(sigma_P^2 I, sigma_D^2 I) J^T
with J the Jacobian of the closed form (central differences on the exact formula), then expressed in
GTSAM's Pose2 tangent at the estimate (translation in the Pawn's axes: rotate by R(phi)^T), which is
what `RelativePose.cov_3x3` holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetloc.factors.base import Mat3, Vec3, as_matrix
from fleetloc.factors.errors import ValidationError

#: Below this distance [m] the bearing of a robot (and so the heading) is undefined.
MIN_DISTANCE_M = 0.05


def _check_point(field: str, p) -> np.ndarray:
    a = np.asarray(p, dtype=float)
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise ValidationError(field, p, "must be two finite coordinates (x, y) in metres")
    if float(np.hypot(*a)) < MIN_DISTANCE_M:
        raise ValidationError(field, p, f"closer than {MIN_DISTANCE_M} m: the bearing is undefined")
    return a


def relative_heading(r_p: tuple[float, float], r_d: tuple[float, float]) -> float:
    """phi [rad] in (-pi, pi]: the Pawn's heading in the Detector's frame (module docstring)."""
    rp, rd = _check_point("r_p", r_p), _check_point("r_d", r_d)
    x0, y0 = -rp
    xd, yd = rd
    n0 = x0 * x0 + y0 * y0
    return math.atan2((y0 * xd - x0 * yd) / n0, (x0 * xd + y0 * yd) / n0)


def pawn_pose(r_p: tuple[float, float], r_d: tuple[float, float]) -> Vec3:
    """(x, y, phi) of the Pawn in the Detector's frame: bearing from r_P, range averaged, heading."""
    rp, rd = _check_point("r_p", r_p), _check_point("r_d", r_d)
    phi = relative_heading(rp, rd)
    rho = 0.5 * (float(np.hypot(*rp)) + float(np.hypot(*rd)))
    u = rp / float(np.hypot(*rp))
    return float(rho * u[0]), float(rho * u[1]), phi


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@dataclass(frozen=True)
class HandshakePose:
    """Result of the closed form: pose, its covariance (GTSAM Pose2 tangent) and the range check."""

    pose_xyt: Vec3
    cov_3x3: Mat3
    range_detector_m: float  # |r_P|
    range_pawn_m: float  # |r_D|

    @property
    def range_mismatch_m(self) -> float:
        return abs(self.range_detector_m - self.range_pawn_m)


def solve_handshake(r_p: tuple[float, float], r_d: tuple[float, float], sigma_p_m: float, sigma_d_m: float,
                    *, max_range_mismatch_m: float | None = None) -> HandshakePose:
    """Closed-form pose with covariance; raises `ValidationError` if |r_D| and |r_P| disagree.

    `max_range_mismatch_m` defaults to 4 sigma of the difference, sqrt(sigma_p^2 + sigma_d^2) * 4.
    """
    for name, s in (("sigma_p_m", sigma_p_m), ("sigma_d_m", sigma_d_m)):
        if not (math.isfinite(s) and s > 0):
            raise ValidationError(name, s, "must be finite and > 0")
    rp, rd = _check_point("r_p", r_p), _check_point("r_d", r_d)
    np_, nd = float(np.hypot(*rp)), float(np.hypot(*rd))
    tol = max_range_mismatch_m if max_range_mismatch_m is not None else 4.0 * math.hypot(sigma_p_m, sigma_d_m)
    if abs(np_ - nd) > tol:
        raise ValidationError("r_d", tuple(rd), f"|r_D|={nd:.3f} m and |r_P|={np_:.3f} m differ by more than "
                                                 f"{tol:.3f} m: the two robots did not see each other")
    pose = np.asarray(pawn_pose(rp, rd))
    z = np.concatenate([rp, rd])
    jac = np.zeros((3, 4))
    h = 1e-6
    for k in range(4):
        dz = np.zeros(4)
        dz[k] = h
        a, b = np.asarray(pawn_pose(z[:2] + dz[:2], z[2:] + dz[2:])), np.asarray(pawn_pose(z[:2] - dz[:2], z[2:] - dz[2:]))
        diff = a - b
        diff[2] = _wrap(diff[2])
        jac[:, k] = diff / (2 * h)
    cov_in = np.diag([sigma_p_m ** 2] * 2 + [sigma_d_m ** 2] * 2)
    cov_xyt = jac @ cov_in @ jac.T
    c, s = math.cos(pose[2]), math.sin(pose[2])
    to_tangent = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    cov = to_tangent @ cov_xyt @ to_tangent.T
    cov = 0.5 * (cov + cov.T)
    return HandshakePose((float(pose[0]), float(pose[1]), float(pose[2])), as_matrix(cov), np_, nd)
