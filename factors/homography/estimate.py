"""Relative pose of two stationary robots from the plane homography of a marker track (seed 002).

Maths (docs/architecture.md §6, seed 002 eqs. (1)-(2), sign conventions of OpenCV / Malis & Vargas):
the marker moves on the horizontal plane z = marker_height_m. In camera a's coordinates the plane is
n_a^T X_a = d_a (n_a unit, pointing from the camera to the plane, d_a > 0, both known from the
camera's fixed height and tilt: MountedCamera.plane). With X_b = R X_a + T (b_T_a of the cameras),
    X_b = (R + T n_a^T / d_a) X_a,   so   x_b ~ K_b (R + T n_a^T / d_a) K_a^-1 x_a.
We normalise each camera's pixels with its own K^-1 (the two cameras may differ), estimate the
normalised homography Hn with RANSAC (cv2.findHomography, threshold ransac_px / f, then refined on
the inliers), decompose it with cv2.decomposeHomographyMat(Hn, I) into up to four (R, T/d, n), keep
the solution whose normal is nearest the known n_a (it must be within max_normal_deg), and scale the
translation by the known d_a (the metric scale comes from the marker height). Then
    A_T_B = body_T_cam_a (b_T_a)^-1 (body_T_cam_b)^-1,
projected on the floor: (x, y, yaw). A solution that is not a floor motion (|z| or tilt beyond the
limits) is refused rather than projected. This is the paper's estimator (`refine=False`).

Refinement (default, `refine=True`): the 8-dof homography wastes the known geometry (both cameras'
height and tilt are known, the motion is planar): 1 px noise gives ~4-6 cm from the decomposition
alone at 70 cm baseline. We keep the decomposition as the initial guess and minimise the Sampson
(first-order geometric) error of the inliers over the 3 floor-motion parameters only
(`refine_planar`); inliers are re-classified by the Sampson error. Covariance (GTSAM Pose2 tangent of
A_T_B): s^2 (J^T J)^-1 of that fit (propagated pixel noise, s^2 the residual variance), plus a floor
(cov_floor_sigma); with refine=False, a bootstrap over the inliers (resample with replacement,
least-squares re-fit, decompose and choose; covariance of Log(A_T_B^-1 A_T_B*)).

Degenerate input (too few, collinear, all outliers, no admissible decomposition) raises
HomographyError("cannot estimate ...: reason"); a transform is never returned in those cases.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import gtsam
import numpy as np

from fleetloc.factors.base import as_matrix
from fleetloc.factors.errors import FleetlocError
from fleetloc.factors.homography.camera import MountedCamera, planar_xyt
from fleetloc.factors.relative_pose import RelativePose

Xyt = tuple[float, float, float]


class HomographyError(FleetlocError):
    """The correspondences cannot give a relative pose; the message says why."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(f"cannot estimate the relative pose: {reason}")


@dataclass(frozen=True)
class HomographyConfig:
    """ransac_px: cv2 RANSAC reprojection threshold [px];  inlier_px: Sampson-error inlier gate [px]
    (4 px: the 0.9997 quantile of chi(2) at the stated 1 px pixel noise);  min_points / min_inliers / min_inlier_fraction:
    refusal limits;  min_spread_px: the points must leave a line by at least this RMS distance [px]
    in both images;  max_normal_deg: the chosen normal's angle to the known one;  max_off_plane_m,
    max_tilt_deg: the decomposed camera motion must be a floor motion (3x looser as the refinement's
    start);  max_rms_px: the refined floor motion's Sampson RMS error on the inliers;  max_sigma_m,
    max_sigma_rad: its standard deviations (a barely non-collinear track gives a loose, unreliable fit);  n_bootstrap: resamples for the
    covariance (0: no covariance);  cov_floor_sigma: (m, m, rad) added to the covariance."""

    ransac_px: float = 4.0
    inlier_px: float = 4.0
    min_points: int = 8
    min_inliers: int = 8
    min_inlier_fraction: float = 0.3
    min_spread_px: float = 5.0
    max_normal_deg: float = 15.0
    max_off_plane_m: float = 0.10
    max_rms_px: float = 2.5
    max_sigma_m: float = 0.05
    max_sigma_rad: float = math.radians(2.0)
    max_tilt_deg: float = 10.0
    refine: bool = True
    n_bootstrap: int = 64
    cov_floor_sigma: Xyt = (0.0001, 0.0001, 0.0001)
    ransac_iters: int = 2000
    confidence: float = 0.999


@dataclass(frozen=True)
class HomographyResult:
    """a_T_b_xyt: robot b in robot a's body frame (x [m], y [m], yaw [rad]);  cov_3x3: its
    covariance (GTSAM Pose2 tangent) or None;  H: the pixel homography x_b ~ H x_a;  R, T: b_T_a of
    the cameras (T metric [m]);  normal: the chosen plane normal in camera a;  inliers: RANSAC mask."""

    a_T_b_xyt: Xyt
    cov_3x3: np.ndarray | None
    H: np.ndarray
    R: np.ndarray
    T: np.ndarray
    normal: np.ndarray
    inliers: np.ndarray
    off_plane_m: float
    tilt_deg: float

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))

    def observation(self, robot: str, target: str, stamp_ns: int, seq: int = 0, boot_id: str = "0") -> RelativePose:
        """The RelativePose observation robot -> target at stamp_ns (needs a covariance)."""
        if self.cov_3x3 is None:
            raise HomographyError("no covariance was computed (n_bootstrap=0)")
        return RelativePose(robot=robot, target=target, stamp_ns=stamp_ns, seq=seq, boot_id=boot_id,
                            pose_xyt=tuple(float(v) for v in self.a_T_b_xyt), cov_3x3=as_matrix(self.cov_3x3))


def _normalise(cam: MountedCamera, uv: np.ndarray) -> np.ndarray:
    return np.column_stack([(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy])


def _line_spread_px(uv: np.ndarray) -> float:
    """RMS distance of the points from their best-fitting line [px] (0 for collinear points)."""
    c = uv - uv.mean(axis=0)
    return float(np.linalg.svd(c, compute_uv=False)[-1] / math.sqrt(len(uv)))


def _check_input(uv_a: np.ndarray, uv_b: np.ndarray, cfg: HomographyConfig, what: str) -> None:
    n = len(uv_a)
    need = cfg.min_points if what == "correspondences" else cfg.min_inliers
    if n < need:
        raise HomographyError(f"too few {what}: {n} < {need}")
    for name, uv in (("a", uv_a), ("b", uv_b)):
        spread = _line_spread_px(uv)
        if spread < cfg.min_spread_px:
            raise HomographyError(f"the {what} are collinear in camera {name}'s image "
                                  f"(RMS distance from a line {spread:.2f} px < {cfg.min_spread_px} px)")


def _rotation(axis: tuple[float, float, float], angle_rad: float) -> np.ndarray:
    r, _ = cv2.Rodrigues(np.asarray(axis, dtype=float) / np.linalg.norm(axis) * angle_rad)
    return r


#: A fixed generic rotation for conditioning the decomposition (see PlaneGeometry.solve).
_CONDITION_Q = _rotation((0.3, 0.5, 0.8), 0.7)


class PlaneGeometry:
    """What turns a normalised homography into A_T_B for one camera pair and plane."""

    def __init__(self, cam_a: MountedCamera, cam_b: MountedCamera, marker_height_m: float, cfg: HomographyConfig,
                 slack: float = 1.0):
        self.n_a, self.d_a = cam_a.plane(marker_height_m)
        if self.d_a < 0.02:
            raise HomographyError(f"the marker plane passes {self.d_a:.3f} m from camera a's centre: "
                                  "no metric scale (marker height must differ from the camera height)")
        self.body_T_a, self.b_T_body = cam_a.body_T_cam, np.linalg.inv(cam_b.body_T_cam)
        self.max_normal_deg = min(89.0, slack * cfg.max_normal_deg)
        self.cos_max = math.cos(math.radians(self.max_normal_deg))
        self.cfg = cfg

    def candidates(self, hn: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """cv2's (R, T/d, n) solutions of a normalised homography (finite ones only)."""
        # cv2's decomposition (Malis & Vargas) takes square roots of minors of H^T H - I that are
        # exactly 0 when the plane normal has a zero component, as a floor seen by an un-rolled camera
        # has (n_x = 0): a rounding error then gives NaN for all four solutions. Decompose the
        # homography in rotated coordinates x' = Q x instead (H' = Q H Q^T, n' = Q n, R' = Q R Q^T,
        # T' = Q T) and rotate the solutions back.
        q = _CONDITION_Q
        _, rs, ts, ns = cv2.decomposeHomographyMat(q @ hn @ q.T, np.eye(3))
        out = []
        for r, t, n in zip(rs, ts, ns):
            r, t, n = q.T @ r @ q, q.T @ np.ravel(t), q.T @ np.ravel(n)
            if np.all(np.isfinite(r)) and np.all(np.isfinite(t)) and np.all(np.isfinite(n)):
                out.append((r, t, n))
        return out

    def choose(self, cands: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> int:
        """Index of the solution whose normal is nearest the known plane normal n_a (within
        max_normal_deg), or HomographyError."""
        cos = [float(n @ self.n_a) for _, _, n in cands]
        if not cos:
            raise HomographyError("the homography has no finite decomposition")
        i = int(np.argmax(cos))
        if cos[i] < self.cos_max:
            ang = math.degrees(math.acos(max(-1.0, min(1.0, cos[i]))))
            raise HomographyError(f"no decomposition has the known plane normal (nearest {ang:.1f} deg "
                                  f"> {self.max_normal_deg:g} deg)")
        return i

    def solve(self, hn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A_T_B 4x4, R, T, n) from a normalised homography, or HomographyError."""
        cands = self.candidates(hn)
        r, t_over_d, n = cands[self.choose(cands)]
        return self.compose(r, t_over_d), r, t_over_d * self.d_a, n

    def compose(self, r: np.ndarray, t_over_d: np.ndarray) -> np.ndarray:
        """A_T_B (4x4) of the camera motion X_b = R X_a + d_a (T/d)."""
        b_T_a = np.eye(4)
        b_T_a[:3, :3], b_T_a[:3, 3] = r, t_over_d * self.d_a
        return self.body_T_a @ np.linalg.inv(b_T_a) @ self.b_T_body

    @staticmethod
    def floor_motion(T: np.ndarray) -> tuple[float, float]:
        """(|z| [m], tilt [deg]) of a body-to-body transform: 0, 0 for a pure floor motion."""
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(T[2, 2])))))
        return abs(float(T[2, 3])), tilt


def _xyt_error(a: Xyt, b: Xyt) -> np.ndarray:
    return np.asarray(gtsam.Pose2.Logmap(gtsam.Pose2(*a).between(gtsam.Pose2(*b))), dtype=float)


def estimate_relative_pose(uv_a: np.ndarray, uv_b: np.ndarray, cam_a: MountedCamera, cam_b: MountedCamera,
                           marker_height_m: float, config: HomographyConfig | None = None,
                           rng: np.random.Generator | None = None) -> HomographyResult:
    """Robot b's pose in robot a's body frame from N marker correspondences (uv_a[i] in camera a and
    uv_b[i] in camera b are the same marker position), see the module doc. rng drives the bootstrap."""
    cfg = config or HomographyConfig()
    uv_a = np.asarray(uv_a, dtype=float).reshape(-1, 2)
    uv_b = np.asarray(uv_b, dtype=float).reshape(-1, 2)
    if len(uv_a) != len(uv_b):
        raise HomographyError(f"{len(uv_a)} points in camera a but {len(uv_b)} in camera b")
    finite = np.isfinite(uv_a).all(axis=1) & np.isfinite(uv_b).all(axis=1)
    if not finite.all():
        raise HomographyError(f"{np.count_nonzero(~finite)} correspondences are not finite")
    _check_input(uv_a, uv_b, cfg, "correspondences")
    # the refinement only needs the decomposition as a starting point (then its own fit is checked)
    slack = 4.0 if cfg.refine else 1.0
    geo = PlaneGeometry(cam_a, cam_b, marker_height_m, cfg, slack)
    na, nb = _normalise(cam_a, uv_a), _normalise(cam_b, uv_b)
    f = 0.5 * (cam_b.fx + cam_b.fy)
    cv2.setRNGSeed(int(rng.integers(2**31)) if rng is not None else 0)
    hn, mask = cv2.findHomography(na, nb, cv2.RANSAC, cfg.ransac_px / f, maxIters=cfg.ransac_iters,
                                  confidence=cfg.confidence)
    if hn is None or mask is None:
        raise HomographyError("RANSAC found no homography (all outliers or degenerate)")
    scale = np.array([1.0 / cam_a.fx, 1.0 / cam_b.fx])
    # inliers by the Sampson (first-order geometric, both images' noise) error, not cv2's one-sided
    # transfer error, which drops far points whose camera-a noise the homography magnifies
    inl = _sampson_norm(hn, na, nb, scale) < cfg.inlier_px
    k = int(inl.sum())
    if k < cfg.min_inliers or k < cfg.min_inlier_fraction * len(uv_a):
        raise HomographyError(f"all outliers: only {k} of {len(uv_a)} correspondences fit one plane "
                              f"(need {cfg.min_inliers} and {cfg.min_inlier_fraction:.0%})")
    _check_input(uv_a[inl], uv_b[inl], cfg, "inliers")
    a_T_b, r, t, n = geo.solve(hn)
    off, tilt = geo.floor_motion(a_T_b)
    xyt = planar_xyt(a_T_b)
    cov = None
    if cfg.refine:
        # start from the normal-chosen solution and from the other one facing the plane (both factor H
        # exactly; a noisy H can swap which is nearer the known normal); keep the better floor fit
        starts = [xyt] + [planar_xyt(geo.compose(rr, tt)) for rr, tt, nn in geo.candidates(hn)
                          if nn @ geo.n_a > 0 and not np.allclose(rr, r)]
        fits, why = [], ""
        for s0 in starts:
            try:
                fits.append(refine_planar(na[inl], nb[inl], geo, s0, scale))
            except HomographyError as err:
                why = err.reason
        if not fits:
            raise HomographyError(why)
        xyt, cov, _ = min(fits, key=lambda fit: fit[2])
        for _ in range(3):  # re-classify with the planar homography and refit until the set is stable
            again = _sampson_norm(planar_homography(geo, xyt), na, nb, scale) < cfg.inlier_px
            if np.array_equal(again, inl) or np.count_nonzero(again) < cfg.min_inliers:
                break
            inl = again
            xyt, cov, _ = refine_planar(na[inl], nb[inl], geo, xyt, scale)
        rms = float(np.sqrt(np.mean(_sampson_norm(planar_homography(geo, xyt), na[inl], nb[inl], scale) ** 2)))
        if rms > cfg.max_rms_px:
            raise HomographyError(f"the inliers do not fit a floor motion (Sampson RMS {rms:.2f} px > "
                                  f"{cfg.max_rms_px} px)")
        sig = np.sqrt(np.diag(cov))
        if max(sig[0], sig[1]) > cfg.max_sigma_m or sig[2] > cfg.max_sigma_rad:
            raise HomographyError(f"the track does not constrain the pose (sigma {sig[0]:.3f} m, {sig[1]:.3f} m, "
                                  f"{math.degrees(sig[2]):.2f} deg; limits {cfg.max_sigma_m} m, "
                                  f"{math.degrees(cfg.max_sigma_rad):.1f} deg)")
    else:
        if off > cfg.max_off_plane_m or tilt > cfg.max_tilt_deg:
            raise HomographyError(f"the decomposition is not a floor motion (height offset {off:.3f} m, "
                                  f"tilt {tilt:.1f} deg; limits {cfg.max_off_plane_m} m, {cfg.max_tilt_deg} deg)")
        if cfg.n_bootstrap > 0:
            cov = _bootstrap(na[inl], nb[inl], geo, xyt, cfg, rng)
    if cov is not None:
        cov = cov + np.diag(np.square(cfg.cov_floor_sigma))
    kp, kn = cam_a.K, cam_b.K
    h_px = kn @ hn @ np.linalg.inv(kp)
    return HomographyResult(xyt, cov, h_px / h_px[2, 2], r, t, n, inl, off, tilt)


def _bootstrap(na: np.ndarray, nb: np.ndarray, geo: PlaneGeometry, xyt: Xyt, cfg: HomographyConfig,
               rng: np.random.Generator | None) -> np.ndarray:
    """Covariance of the estimate from least-squares re-fits on inliers resampled with replacement."""
    rng = rng or np.random.default_rng(0)
    errs = []
    for _ in range(cfg.n_bootstrap):
        idx = rng.integers(0, len(na), len(na))
        h, _ = cv2.findHomography(na[idx], nb[idx], 0)
        if h is None:
            continue
        try:
            sample = planar_xyt(geo.solve(h)[0])
        except HomographyError:
            continue
        errs.append(_xyt_error(xyt, sample))
    if len(errs) < max(8, cfg.n_bootstrap // 2):
        raise HomographyError(f"the estimate is unstable: only {len(errs)} of {cfg.n_bootstrap} bootstrap "
                              "re-fits gave an admissible decomposition")
    e = np.asarray(errs)
    return e.T @ e / len(e)  # about the estimate itself (its bias to the resample mean counts)


def planar_homography(geo: PlaneGeometry, xyt: Xyt) -> np.ndarray:
    """Normalised homography Hn = R + T n_a^T / d_a of a floor motion A_T_B = (x, y, yaw)."""
    from fleetloc.factors.homography.camera import planar_T

    b_T_a = geo.b_T_body @ np.linalg.inv(planar_T(xyt)) @ geo.body_T_a
    return b_T_a[:3, :3] + np.outer(b_T_a[:3, 3], geo.n_a) / geo.d_a


def _sampson(h: np.ndarray, na: np.ndarray, nb: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Whitened Sampson residuals (2 per correspondence) of x_b ~ h x_a in normalised coordinates.

    Algebraic residual r = (x_b (h3.X_a) - h1.X_a, y_b (h3.X_a) - h2.X_a), X_a = (x_a, y_a, 1); its
    Jacobian J (2x4) on (x_a, y_a, x_b, y_b); the pixel noise (1 unit) is scale = (1/f_a, 1/f_b) in
    normalised coordinates, so C = J diag(s_a^2, s_a^2, s_b^2, s_b^2) J^T and the residual is
    L^-1 r with L L^T = C: the first-order geometric (ML) error in pixel units."""
    xa = np.column_stack([na, np.ones(len(na))])
    w = xa @ h[2]
    r1 = nb[:, 0] * w - xa @ h[0]
    r2 = nb[:, 1] * w - xa @ h[1]
    sa2, sb2 = scale[0] ** 2, scale[1] ** 2
    j1a = nb[:, :1] * h[2, :2] - h[0, :2]  # (N, 2): d r1 / d (x_a, y_a)
    j2a = nb[:, 1:2] * h[2, :2] - h[1, :2]
    c11 = sa2 * np.einsum("ij,ij->i", j1a, j1a) + sb2 * w * w
    c22 = sa2 * np.einsum("ij,ij->i", j2a, j2a) + sb2 * w * w
    c12 = sa2 * np.einsum("ij,ij->i", j1a, j2a)
    # L^-1 r for the 2x2 Cholesky factor of [[c11, c12], [c12, c22]]
    l11 = np.sqrt(c11)
    l21 = c12 / l11
    l22 = np.sqrt(np.maximum(c22 - l21 * l21, 1e-300))
    z1 = r1 / l11
    z2 = (r2 - l21 * z1) / l22
    return np.column_stack([z1, z2]).ravel()


def _sampson_norm(h: np.ndarray, na: np.ndarray, nb: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Per-correspondence Sampson error [px]."""
    z = _sampson(h, na, nb, scale).reshape(-1, 2)
    return np.hypot(z[:, 0], z[:, 1])


def refine_planar(na: np.ndarray, nb: np.ndarray, geo: PlaneGeometry, xyt: Xyt,
                  scale: np.ndarray) -> tuple[Xyt, np.ndarray, float]:
    """Maximum-likelihood floor motion: minimise the Sampson (first-order geometric) error [px] of
    the inliers over (x, y, yaw) only, H(x, y, yaw) = R + T n_a^T / d_a with both cameras' known
    height and tilt (scipy least_squares, started at the decomposition). Covariance s^2 (J^T J)^-1
    with s^2 the residual variance [px^2], mapped to the Pose2 tangent at the optimum. Returns
    (xyt, covariance, sum of squared residuals [px^2])."""
    from scipy.optimize import least_squares

    def residual(p: np.ndarray) -> np.ndarray:
        return _sampson(planar_homography(geo, (p[0], p[1], p[2])), na, nb, scale)

    sol = least_squares(residual, np.asarray(xyt, dtype=float), method="lm", x_scale=[0.1, 0.1, 0.1])
    if not sol.success or not np.all(np.isfinite(sol.x)):
        raise HomographyError(f"the planar refinement failed ({sol.message})")
    s2 = float(sol.fun @ sol.fun) / max(1, len(sol.fun) - 3)
    try:
        cov_p = s2 * np.linalg.inv(sol.jac.T @ sol.jac)
    except np.linalg.LinAlgError:
        raise HomographyError("the planar refinement is singular (the track does not constrain the pose)") from None
    x, y, th = (float(v) for v in sol.x)
    # (x, y, yaw) parameters -> Pose2 tangent at the optimum: d(x,y) = R(th) d(vx, vy), dth = dw
    c, s = math.cos(th), math.sin(th)
    j = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    cov = j @ cov_p @ j.T
    return (x, y, math.atan2(math.sin(th), math.cos(th))), 0.5 * (cov + cov.T), float(sol.fun @ sol.fun)
