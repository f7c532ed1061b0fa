"""The moving robot C under the common-FOV boundary controller, and the two cameras' marker tracks.

Controller (seed 002 section III-B.2): each stationary camera watches C's LED inside its usable
image rectangle (margins as in Fig. 4(a), the far edge cut at max_range_m). The camera maps its
detections and that rectangle onto the marker plane in its own robot frame (it knows its height and
tilt; pixel bands would be tens of cm wide at the far edge). When the LED comes within `warn_m` of
the rectangle's floor outline, that camera estimates C's heading by a batch least-squares line fit
over its last `window` detections and, when C heads outward, commands a turn of `turn_deg` toward the edge's
inward normal (the sign of heading x normal), by the angle that makes C parallel to the edge plus
`turn_deg`; heading along the edge or inward it lets C go on. C takes the larger of the two cameras' commands,
turns in place and goes forward again; no new command until `window` new detections. If a camera
loses C, a camera that still sees it turns it toward the middle of its own footprint. C only uses the
go-forward and turn motions of the robot model (homography_motion.DiffDrive), at 20 cm/s and
45 deg/s.

Cameras: both at `fps` (default 40); camera b exposes at a fixed random phase after camera a and
stamps with its clock off by `sync_error_s`. Detections: exact LED projections + N(0, pixel_sigma_px^2)
per coordinate; with probability `false_blob_rate` a frame's detection is a false blob (debris,
reflection) at a uniformly random pixel instead. Frames where the LED is outside an image give no
detection in that camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetloc.datasets.scenarios.homography_geometry import PairSetup
from fleetloc.datasets.scenarios.homography_motion import DiffDrive, RobotPath, Segment
from fleetloc.factors.homography.camera import MountedCamera
from fleetloc.factors.homography.tracks import MarkerTrack

Xyt = tuple[float, float, float]


@dataclass(frozen=True)
class TrackingConfig:
    fps: float = 40.0
    duration_s: float = 25.0
    pixel_sigma_px: float = 1.0
    false_blob_rate: float = 0.03
    sync_error_s: float = 0.0
    warn_m: float = 0.12
    turn_deg: float = 10.0
    window: int = 24
    turn_rate_deg_s: float = 45.0


@dataclass
class CameraView:
    """One stationary camera at a world pose with its usable image rectangle."""

    cam: MountedCamera
    pose: Xyt
    u0: float
    u1: float
    v0: float
    v1: float
    plane_z: float

    @classmethod
    def of(cls, setup: PairSetup, pose: Xyt) -> "CameraView":
        cam = setup.camera
        d = cam.height_m - setup.marker_height_m
        v_far = cam.cy + cam.fy * math.tan(math.atan2(d, setup.max_range_m - cam.forward_m) - cam.pitch_rad)
        m = setup.margin_px
        return cls(cam, pose, m, cam.width - 1 - m, max(m, v_far), cam.height - 1 - m, setup.marker_height_m)

    def pixel(self, p_w: np.ndarray) -> np.ndarray | None:
        uv, z = self.cam.project(self.pose, p_w[None])
        return uv[0] if z[0] > 0 and self.inside(uv[0]) else None

    def inside(self, uv: np.ndarray) -> bool:
        return self.u0 <= uv[0] <= self.u1 and self.v0 <= uv[1] <= self.v1

    def edge(self, uv: np.ndarray) -> tuple[float, np.ndarray]:
        """(distance to the nearest edge [px], inward image normal of that edge)."""
        d = [(uv[0] - self.u0, (1.0, 0.0)), (self.u1 - uv[0], (-1.0, 0.0)),
             (uv[1] - self.v0, (0.0, 1.0)), (self.v1 - uv[1], (0.0, -1.0))]
        dist, n = min(d, key=lambda e: e[0])
        return dist, np.asarray(n)

    @property
    def floor_polygon(self) -> np.ndarray:
        """The usable image rectangle on the marker plane, in this robot's own frame (counter-clockwise)."""
        corners = np.array([[self.u0, self.v1], [self.u1, self.v1], [self.u1, self.v0], [self.u0, self.v0]])
        poly = self.floor(corners, self.plane_z)
        x, y = poly[:, 0], poly[:, 1]
        return poly if np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) > 0 else poly[::-1].copy()

    def floor(self, uv: np.ndarray, plane_z: float) -> np.ndarray:
        """Floor (marker-plane) points of pixels in this robot's own frame."""
        return self.cam.ray_on_plane((0.0, 0.0, 0.0), np.atleast_2d(uv), plane_z)[:, :2]


def _edge(poly: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray]:
    """(distance [m] of p to the nearest edge of a counter-clockwise polygon, that edge's inward normal)."""
    best = (math.inf, np.zeros(2))
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        e = b - a
        length = float(np.linalg.norm(e))
        if length < 1e-9:
            continue
        inward = np.array([-e[1], e[0]]) / length
        f = min(1.0, max(0.0, float((p - a) @ e) / length**2))
        dist = float(np.linalg.norm(p - (a + f * e)))
        if dist < best[0]:
            best = (dist, inward)
    return best


def _command(view: CameraView, history: list[np.ndarray], plane_z: float, cfg: TrackingConfig) -> float:
    """Signed turn [rad] this camera asks for (0: none)."""
    if len(history) < cfg.window:
        return 0.0
    pts = view.floor(np.asarray(history[-cfg.window:]), plane_z)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < 3:
        return 0.0
    dist, n = _edge(view.floor_polygon, pts[-3:].mean(axis=0))
    if dist > cfg.warn_m:
        return 0.0
    c = pts - pts.mean(axis=0)
    h = np.linalg.svd(c)[2][0]
    if h @ (pts[-1] - pts[0]) < 0:
        h = -h
    if h @ n > -0.05:  # heading inward or along the edge: keep going (that is following the boundary)
        return 0.0
    side = h[0] * n[1] - h[1] * n[0]
    # turn until parallel to the edge, then turn_deg further inward
    amount = math.asin(min(1.0, -float(h @ n))) + math.radians(cfg.turn_deg)
    return math.copysign(amount, side if side != 0 else 1.0)


def _toward_centre(view: CameraView, history: list[np.ndarray], plane_z: float, cfg: TrackingConfig) -> float:
    """Turn [rad] that points C (heading estimated from the history) at this camera's footprint centre."""
    pts = view.floor(np.asarray(history[-cfg.window:]), plane_z)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < 3:
        return math.pi
    h = np.linalg.svd(pts - pts.mean(axis=0))[2][0]
    if h @ (pts[-1] - pts[0]) < 0:
        h = -h
    to_c = view.floor_polygon.mean(axis=0) - pts[-1]
    return math.atan2(h[0] * to_c[1] - h[1] * to_c[0], float(h @ to_c))


def drive_boundary(c: RobotPath, views: list[CameraView], plane_z: float, drive: DiffDrive, cfg: TrackingConfig,
                   rng: np.random.Generator) -> dict:
    """Drive C for cfg.duration_s under the boundary controller (appends segments to c); stats."""
    dt_ns = int(round(1e9 / cfg.fps))
    t_end = c.t_ns + int(cfg.duration_s * 1e9)
    hist: list[list[np.ndarray]] = [[] for _ in views]
    stats = {"turns": 0, "lost_frames": 0}
    while c.t_ns < t_end:
        t0, start = c.t_ns, c.pose
        # eq. (4): the robot goes along its heading; the motion's heading noise (alpha2) shows at its end
        heading_err = rng.normal(0.0, drive.noise.heading_sigma_rad)
        direction = start[2]
        k, turn = 0, 0.0
        while c.t_ns + (k + 1) * dt_ns < t_end:  # go forward tick by tick until a camera commands a turn
            k += 1
            s = drive.speed_mps * k * dt_ns * 1e-9
            p = np.array([start[0] + s * math.cos(direction), start[1] + s * math.sin(direction), plane_z])
            cmds, lost = [], False
            for view, h in zip(views, hist):
                uv = view.pixel(p)
                if uv is None:
                    stats["lost_frames"] += 1
                    lost = True
                    continue
                h.append(uv + rng.normal(0.0, cfg.pixel_sigma_px, 2))
                cmds.append(_command(view, h, plane_z, cfg))
            if lost and k > cfg.window:  # a camera lost C: a camera that sees it turns it to its centre
                seeing = [(v, h) for v, h in zip(views, hist) if len(h) >= cfg.window and v.pixel(p) is not None]
                turn = _toward_centre(*seeing[0], plane_z, cfg) if seeing else math.pi
                break
            turn = max(cmds, key=abs, default=0.0)
            if turn != 0.0:
                break
        dist = drive.speed_mps * k * dt_ns * 1e-9
        n = drive.noise
        along = dist + n.forward_bias_m + rng.normal(0.0, n.forward_sigma_m + n.forward_sigma_frac * dist)
        lateral = rng.normal(0.0, n.lateral_sigma_m)
        end = (start[0] + along * math.cos(direction) - lateral * math.sin(direction),
               start[1] + along * math.sin(direction) + lateral * math.cos(direction), direction + heading_err)
        dur = int(round(max(along, 1e-4) / drive.speed_mps * 1e9))
        c.add(Segment(t0, t0 + dur, start, end, *n.forward_odometry(dist)))
        if c.t_ns >= t_end:
            break
        turn = max(-math.pi, min(math.pi, turn))
        drive.turn(c, turn, rng, rate=math.radians(cfg.turn_rate_deg_s))
        stats["turns"] += 1
        for h in hist:
            h.clear()
    return stats


def marker_tracks(c: RobotPath, views: list[CameraView], plane_z: float, t0_ns: int, t1_ns: int,
                  cfg: TrackingConfig, rng: np.random.Generator) -> list[MarkerTrack]:
    """Each camera's detections of C's LED over [t0, t1] (module doc: phase, sync error, noise, blobs).
    Camera 0 exposes at t0 + k / fps; camera j > 0 at a random phase after it, stamped + sync_error_s."""
    dt_ns = int(round(1e9 / cfg.fps))
    base = np.arange(t0_ns, t1_ns, dt_ns, dtype=np.int64)
    out = []
    for j, view in enumerate(views):
        phase = 0 if j == 0 else int(rng.integers(0, dt_ns))
        t_exp = base + phase
        xyt = c.poses_at(t_exp)
        p = np.column_stack([xyt[:, :2], np.full(len(xyt), plane_z)])
        uv, z = view.cam.project(view.pose, p)
        seen = (z > 0) & (uv[:, 0] >= view.u0 - 5) & (uv[:, 0] <= view.u1 + 5) & (uv[:, 1] >= 0) & (uv[:, 1] <= view.v1 + 5)
        uv = uv + rng.normal(0.0, cfg.pixel_sigma_px, uv.shape)
        blob = rng.random(len(uv)) < cfg.false_blob_rate
        uv[blob] = rng.uniform([0.0, 0.0], [view.cam.width - 1, view.cam.height - 1], (int(blob.sum()), 2))
        keep = seen | blob
        stamps = t_exp[keep] + (0 if j == 0 else int(round(cfg.sync_error_s * 1e9)))
        out.append(MarkerTrack(stamps, uv[keep]))
    return out
