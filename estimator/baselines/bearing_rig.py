"""The leap-frog baseline's omnidirectional bearing sensor: six 75-degree cameras on one robot (seed 002
Fig. 18), the LED's bearing from its pixel column by a calibrated quadratic (eq. (7)).

Geometry: camera k sits `radius_m` from the robot centre at body angle yaw_k, looking outward along
yaw_k (pinhole, fx from the 75 deg HFOV over 320 columns). A target at body position q is seen by
camera k when its angle alpha from that camera's axis satisfies |alpha| <= hfov/2 - edge margin and
its range is within [min_range_m, max_range_m]; its LED's column is w = cx - fx x (1 + k1 x^2),
x = tan(alpha) (+ pixel noise): a barrel radial distortion k1 = -0.25, typical of a wide webcam lens
such as the PS3 Eye's (the LED stays near the image's middle row, so r^2 ~ x^2). The default yaws (0, 45, 135, 180, 225, 315) deg leave blind spots of 15 deg at +-90 deg (the
robot's sides), as the paper's rig has blind spots. When several cameras see a target the one nearest
its centre reports.

Calibration (eq. (7)): per camera, 30 pairs (w, theta_true) from targets at random ranges and angles
(truth from the motion capture), w with the same pixel noise; theta = a w^2 + b w + c by least squares
(numpy.polyfit). The quadratic cannot follow the arctangent exactly and the cameras are off-centre
(parallax, ~radius/range: it cannot be calibrated out without the range), so the fitted bearing has a
systematic error besides the pixel noise; `sigma_rad` is the RMS residual of the calibration fit over
all cameras. The calibration targets cover the rig's working range from min_range_m (0.3-3 m): calibrated
at 0.8-3 m only, sigma was ~5 mrad while the hallway's bearings (robots 0.3-1 m apart) erred 8 mrad RMS
(25 mrad at 0.3-0.5 m, 13 mrad at 0.5-0.8 m, 5 mrad beyond 0.8 m), every method over-trusting them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DEFAULT_YAWS_DEG = (0.0, 45.0, 135.0, 180.0, 225.0, 315.0)


def wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@dataclass(frozen=True)
class BearingRig:
    """yaws_rad: camera directions in the body frame;  coeffs: (a, b, c) per camera (theta relative to
    that camera's yaw, radians, w in pixels);  sigma_rad: calibration RMS residual."""

    yaws_rad: tuple[float, ...]
    coeffs: tuple[tuple[float, float, float], ...]
    sigma_rad: float
    radius_m: float = 0.04
    width: int = 320
    hfov_deg: float = 75.0
    edge_px: float = 3.0
    k1: float = -0.25
    min_range_m: float = 0.3
    max_range_m: float = 5.0

    @property
    def fx(self) -> float:
        """Focal length [px] that puts the image edge at hfov / 2 through the distortion."""
        x = math.tan(math.radians(self.hfov_deg) / 2.0)
        return (self.width / 2.0) / (x * (1.0 + self.k1 * x * x))

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2.0

    def column(self, k: int, q: np.ndarray) -> float | None:
        """Exact pixel column of a body-frame point in camera k, or None when camera k does not see it."""
        yaw = self.yaws_rad[k]
        cam = self.radius_m * np.array([math.cos(yaw), math.sin(yaw)])
        d = np.asarray(q, dtype=float) - cam
        r = float(np.hypot(*d))
        if not self.min_range_m <= r <= self.max_range_m:
            return None
        alpha = wrap(math.atan2(d[1], d[0]) - yaw)
        if abs(alpha) > math.radians(self.hfov_deg) / 2.0:  # the distortion folds back beyond the edge
            return None
        x = math.tan(alpha)
        w = self.cx - self.fx * x * (1.0 + self.k1 * x * x)
        if not self.edge_px <= w <= self.width - 1 - self.edge_px:
            return None
        return w

    def observe(self, q: np.ndarray, rng: np.random.Generator | None, pixel_sigma_px: float) -> tuple[int, float] | None:
        """(camera, noisy column) of the camera nearest its image centre that sees body point q."""
        best = None
        for k in range(len(self.yaws_rad)):
            w = self.column(k, q)
            if w is not None and (best is None or abs(w - self.cx) < abs(best[1] - self.cx)):
                best = (k, w)
        if best is None:
            return None
        noise = rng.normal(0.0, pixel_sigma_px) if (rng is not None and pixel_sigma_px > 0) else 0.0
        return best[0], best[1] + noise

    def bearing(self, k: int, w: float) -> float:
        """Eq. (7): theta = a w^2 + b w + c in camera k, plus the camera's yaw: bearing in the body frame."""
        a, b, c = self.coeffs[k]
        return wrap(self.yaws_rad[k] + a * w * w + b * w + c)

    @staticmethod
    def body_point(observer_xyt, target_xy) -> np.ndarray:
        """A world point in the observer's body frame."""
        x, y, th = observer_xyt
        c, s = math.cos(th), math.sin(th)
        dx, dy = target_xy[0] - x, target_xy[1] - y
        return np.array([c * dx + s * dy, -s * dx + c * dy])

    def measure(self, observer_xyt, target_xy, rng: np.random.Generator | None,
                pixel_sigma_px: float) -> float | None:
        """The rig's bearing [rad] (body frame) to a world point, or None in a blind spot / out of range."""
        seen = self.observe(self.body_point(observer_xyt, target_xy), rng, pixel_sigma_px)
        return None if seen is None else self.bearing(*seen)

    def measure_gaussian(self, observer_xyt, target_xy, rng: np.random.Generator | None,
                         sigma_rad: float) -> float | None:
        """The paper's simulated bearing (seed 002 section VI-B: "Gaussian noise with variance of one",
        taken as 1 deg^2): the exact bearing from the robot centre + N(0, sigma_rad^2), where the rig
        sees the target (its blind spots and range limits), else None. No calibration error."""
        q = self.body_point(observer_xyt, target_xy)
        if self.observe(q, None, 0.0) is None:
            return None
        noise = rng.normal(0.0, sigma_rad) if (rng is not None and sigma_rad > 0) else 0.0
        return wrap(math.atan2(q[1], q[0]) + noise)

    @classmethod
    def calibrated(cls, rng: np.random.Generator, n_pairs: int = 30, pixel_sigma_px: float = 1.0,
                   yaws_deg: tuple[float, ...] = DEFAULT_YAWS_DEG, range_m: tuple[float, float] = (0.3, 3.0),
                   **geometry) -> "BearingRig":
        """Fit eq. (7) per camera from n_pairs random (w, theta_true) pairs (module doc)."""
        yaws = tuple(math.radians(y) for y in yaws_deg)
        proto = cls(yaws, ((0.0, 0.0, 0.0),) * len(yaws), 0.0, **geometry)
        half = math.radians(proto.hfov_deg) / 2.0
        coeffs, residuals = [], []
        for k, yaw in enumerate(yaws):
            ws, ths = [], []
            while len(ws) < n_pairs:
                ang = yaw + rng.uniform(-half, half)
                r = rng.uniform(*range_m)
                q = np.array([r * math.cos(ang), r * math.sin(ang)])
                w = proto.column(k, q)
                if w is None:
                    continue
                ws.append(w + rng.normal(0.0, pixel_sigma_px))
                ths.append(wrap(math.atan2(q[1], q[0]) - yaw))
            fit = np.polyfit(np.asarray(ws), np.asarray(ths), 2)
            coeffs.append(tuple(float(v) for v in fit))
            residuals.extend(np.asarray(ths) - np.polyval(fit, np.asarray(ws)))
        sigma = float(np.sqrt(np.mean(np.square(residuals))))
        return cls(yaws, tuple(coeffs), sigma, **geometry)
