"""rerun visualization of a fleet: estimates, covariance ellipses, truth, inter-robot measurements.

Everything is drawn in the reference frame, planar data at z = 0 in a right-handed z-up 3D space
(`world`), on one time line (`stamp`, the observations' stamp_ns: a timestamp for Unix-epoch stamps,
a duration for simulated time from 0; see `time_kind`). Entity paths (robot ids are safe path parts):

    world/estimate/<robot>/pose           Points3D: the estimate, labelled (grey while stale)
    world/estimate/<robot>/trajectory/<k> LineStrips3D: the trail, in pieces of `trail_chunk` points
    world/estimate/<robot>/covariance     LineStrips3D: the `ellipse_p` position confidence ellipse
    world/estimate/<robot>/frame          Arrows3D: body x (red) and y (green) axes
    world/estimate/<robot>/odom_frame     Arrows3D: the robot's odometry frame (ref_T_odom) axes
    world/truth/<robot>/...               pose, trajectory, frame of the ground truth
    world/<source>/<robot>/track          a whole Trajectory (log_trajectory): time-indexed points
    world/<source>/<robot>/full_track     ... and the static line of all of it
    world/measurements/<robot>/<target>   LineStrips3D: the latest measurement line (log_observation: to
                                          where the measurement puts the target)
    plots/<robot>/sigma_xy_m              Scalars: sqrt(trace) of the position covariance [m]

Trails are split into pieces so each log call sends at most `trail_chunk` points (a growing single
line strip would make the recording quadratic in its length); a piece logged at time t does not
exist before t, so scrubbing back shows the trail as it was.

Covariance: GTSAM's Pose2 covariance is in body tangent coordinates (dx_body, dy_body, dtheta),
pose = pose * Exp(delta). To first order the world-frame position error is R(theta) [dx, dy]^T, so
the position covariance in the reference frame is R S_xy R^T (S_xy the upper-left 2x2 block). The
ellipse is {p : (p - mu)^T C^-1 (p - mu) = k^2} with k^2 = -2 ln(1 - p), the chi-square(2) quantile.

Unlinked robots (estimate in their own odometry frame) are not drawn in `world` (they would be
drawn in the wrong frame); they are counted in `unlinked_skipped`.

Sinks: a `.rrd` file (`recording_path`), and/or `serve=True`: a gRPC server on 127.0.0.1:grpc_port
plus the web viewer on web_port (`open_browser=False`; the URL is logged, printed on stderr and
kept in `viewer_url`). Each sink owns a dedicated `rr.RecordingStream` (never the global one) and
never spawns a native viewer (headless machines).
"""

from __future__ import annotations

import logging
import math
import sys
import threading
from urllib.parse import quote

import numpy as np
import rerun as rr

from fleetloc.estimator.types import RobotEstimate, Trajectory
from fleetloc.factors.base import Observation
from fleetloc.factors.errors import ValidationError
from fleetloc.factors.registry import spec_of

log = logging.getLogger(__name__)

#: tab10 colours, one per robot in order of first appearance
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
STALE_RGB = (160, 160, 160)
#: time_kind "auto": stamps from this on (1973-03-03) are Unix-epoch timestamps, earlier ones durations
AUTO_TIMESTAMP_NS = 10**17
AXIS_X_RGB, AXIS_Y_RGB = (230, 40, 40), (40, 200, 40)


def rot2(theta_rad: float) -> np.ndarray:
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return np.array([[c, -s], [s, c]])


def position_cov_in_ref(xyt, cov_3x3) -> np.ndarray:
    """2x2 position covariance in the reference frame from a Pose2 tangent-space covariance: R S_xy R^T."""
    r = rot2(float(xyt[2]))
    s_xy = np.asarray(cov_3x3, dtype=float).reshape(3, 3)[:2, :2]
    c = r @ s_xy @ r.T
    return 0.5 * (c + c.T)


def ellipse_points(center_xy, cov_2x2, p: float = 0.95, n: int = 48) -> np.ndarray:
    """(n + 1, 2) closed polygon of the p-confidence ellipse of a 2D Gaussian (k^2 = -2 ln(1 - p))."""
    if not 0.0 < p < 1.0:
        raise ValidationError("ellipse_p", p, "must be in (0, 1)")
    vals, vecs = np.linalg.eigh(np.asarray(cov_2x2, dtype=float))
    k = math.sqrt(-2.0 * math.log1p(-p))
    a = np.linspace(0.0, 2.0 * math.pi, n + 1)
    unit = np.stack([np.cos(a), np.sin(a)], axis=1)
    return np.asarray(center_xy, dtype=float) + (unit * (k * np.sqrt(np.clip(vals, 0.0, None)))) @ vecs.T


def measurement_line(obs: Observation, observer_xyt, target_xy=None) -> tuple[np.ndarray, np.ndarray] | None:
    """(from, to) in the reference frame: from the observer's position to where the measurement puts
    the target, observer_xyt being the observer's pose (x [m], y [m], theta [rad]) in that frame.

    The line is the kind's placement's (factors.spec, `drawn_line`): a pose or a point places the target
    itself (p = t + R z_xy); a bearing is drawn as far as `target_xy` (1 m when unknown); a range is drawn
    toward `target_xy` at the measured length (None when the target is unknown). A kind that places
    nothing (odometry, a landmark prior) has no line (None).
    """
    places = spec_of(obs).places
    return None if places is None else places(obs).drawn_line(observer_xyt, target_xy)


def _xyz(xy) -> list[float]:
    return [float(xy[0]), float(xy[1]), 0.0]


class RerunSink:
    """Logs a fleet's estimates, truth and measurements to rerun (see the module docstring).

    recording_path: write a .rrd file there (None: no file)
    serve:          also host a gRPC server and the web viewer (127.0.0.1:grpc_port, web_port)
    time_kind:      "timestamp" (stamp_ns since the Unix epoch), "duration" (stamp_ns from 0, simulated
                    time) or "auto": the first stamp decides (>= AUTO_TIMESTAMP_NS: timestamp)
    ellipse_p:      confidence of the covariance ellipse (0.95: k = 2.45 sigma)
    axis_m:         length of the drawn frame axes [m]
    trail_chunk:    points per trail piece; trail_min_step_m: a new trail point only after this move [m]
    """

    def __init__(self, recording_path: str | None = None, *, serve: bool = False, app_id: str = "fleetloc",
                 recording_id: str | None = None, timeline: str = "stamp", time_kind: str = "auto",
                 grpc_port: int = 9876, web_port: int = 9090, ellipse_p: float = 0.95, axis_m: float = 0.3,
                 trail_chunk: int = 200, trail_min_step_m: float = 0.01) -> None:
        if recording_path is None and not serve:
            raise ValidationError("recording_path", recording_path, "give a .rrd path, serve=True, or both")
        if time_kind not in ("auto", "timestamp", "duration"):
            raise ValidationError("time_kind", time_kind, "must be 'auto', 'timestamp' or 'duration'")
        if trail_chunk < 2:
            raise ValidationError("trail_chunk", trail_chunk, "must be >= 2")
        ellipse_points((0.0, 0.0), np.eye(2), ellipse_p, 4)  # validates ellipse_p
        self.recording_path = recording_path
        self.timeline, self.time_kind = timeline, time_kind
        self.ellipse_p, self.axis_m = float(ellipse_p), float(axis_m)
        self.trail_chunk, self.trail_min_step_m = int(trail_chunk), float(trail_min_step_m)
        self.unlinked_skipped = 0
        self.grpc_url: str | None = None
        self.viewer_url: str | None = None
        self._lock = threading.Lock()
        self._colors: dict[str, tuple[int, int, int]] = {}
        self._trails: dict[tuple[str, str], list] = {}  # (source, robot) -> [piece index, points]
        self._closed = False
        self.rec = rr.RecordingStream(app_id, recording_id=recording_id)
        sinks: list = []
        if recording_path is not None:
            sinks.append(rr.FileSink(str(recording_path)))
        server = None
        if serve:
            server = rr.GrpcServerSink("127.0.0.1", int(grpc_port))
            sinks.append(server)
        self.rec.set_sinks(*sinks)
        if server is not None:
            self.grpc_url = server.uri
            rr.serve_web_viewer(web_port=int(web_port), open_browser=False, connect_to=self.grpc_url)
            self.viewer_url = f"http://127.0.0.1:{int(web_port)}/?url={quote(self.grpc_url, safe='')}"
            log.info("rerun web viewer: %s (gRPC %s)", self.viewer_url, self.grpc_url)
            print(f"rerun web viewer: {self.viewer_url}", file=sys.stderr, flush=True)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # ---------------------------------------------------------------- helpers
    def color(self, robot: str) -> tuple[int, int, int]:
        """A stable colour per robot (palette order of first appearance)."""
        if robot not in self._colors:
            self._colors[robot] = PALETTE[len(self._colors) % len(PALETTE)]
        return self._colors[robot]

    def _kind_for(self, stamp_ns: int) -> str:
        if self.time_kind == "auto":  # decided once, by the first stamp logged
            self.time_kind = "timestamp" if int(stamp_ns) >= AUTO_TIMESTAMP_NS else "duration"
        return self.time_kind

    def _set_time(self, stamp_ns: int) -> None:
        if self._kind_for(stamp_ns) == "timestamp":
            self.rec.set_time(self.timeline, timestamp=np.datetime64(int(stamp_ns), "ns"))
        else:
            self.rec.set_time(self.timeline, duration=np.timedelta64(int(stamp_ns), "ns"))

    def _time_column(self, stamps_ns: np.ndarray) -> rr.TimeColumn:
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        if self._kind_for(int(stamps[0])) == "timestamp":
            return rr.TimeColumn(self.timeline, timestamp=stamps.astype("datetime64[ns]"))
        return rr.TimeColumn(self.timeline, duration=stamps.astype("timedelta64[ns]"))

    def _trail(self, source: str, robot: str, xy, rgb, radius: float) -> None:
        state = self._trails.setdefault((source, robot), [0, []])
        piece, pts = state
        p = _xyz(xy)
        if pts and math.dist(pts[-1][:2], p[:2]) < self.trail_min_step_m:
            return
        pts.append(p)
        self.rec.log(f"world/{source}/{robot}/trajectory/{piece}", rr.LineStrips3D([pts], colors=[rgb], radii=radius))
        if len(pts) >= self.trail_chunk:  # start the next piece at this point, so pieces join
            state[0], state[1] = piece + 1, [p]

    def _frame(self, path: str, xyt, scale: float = 1.0) -> None:
        r = rot2(float(xyt[2])) * self.axis_m * scale
        origin = _xyz(xyt[:2])
        self.rec.log(path, rr.Arrows3D(origins=[origin, origin], vectors=[_xyz(r[:, 0]), _xyz(r[:, 1])],
                                       colors=[AXIS_X_RGB, AXIS_Y_RGB], radii=0.01 * scale))

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("RerunSink is closed")

    # -------------------------------------------------------------- public API
    def log_estimate(self, est: RobotEstimate) -> None:
        """Pose point, trail, covariance ellipse (if any), body and odometry frame axes at est.stamp_ns."""
        with self._lock:
            self._check_open()
            if not est.linked:
                self.unlinked_skipped += 1
                return
            rgb = STALE_RGB if est.stale else self.color(est.robot)
            base = f"world/estimate/{est.robot}"
            self._set_time(est.stamp_ns)
            self.rec.log(f"{base}/pose", rr.Points3D([_xyz(est.xyt)], colors=[rgb], radii=0.05, labels=[est.robot]))
            self._trail("estimate", est.robot, est.xyt, self.color(est.robot), 0.02)
            self._frame(f"{base}/frame", est.xyt)
            if est.ref_T_odom_xyt is not None:
                self._frame(f"{base}/odom_frame", est.ref_T_odom_xyt, scale=1.5)
            if est.cov_3x3 is not None:
                c = position_cov_in_ref(est.xyt, est.cov_3x3)
                ring = [_xyz(p) for p in ellipse_points(est.xyt[:2], c, self.ellipse_p)]
                self.rec.log(f"{base}/covariance", rr.LineStrips3D([ring], colors=[rgb], radii=0.01))
                self.rec.log(f"plots/{est.robot}/sigma_xy_m", rr.Scalars(math.sqrt(max(float(np.trace(c)), 0.0))))

    def log_truth(self, robot: str, stamp_ns: int, xyt) -> None:
        """Ground-truth pose (x [m], y [m], theta [rad]) in the reference frame at stamp_ns."""
        with self._lock:
            self._check_open()
            rgb = tuple(int(0.5 * v + 0.5 * 255) for v in self.color(robot))  # lighter shade of the robot's
            self._set_time(stamp_ns)
            self.rec.log(f"world/truth/{robot}/pose", rr.Points3D([_xyz(xyt)], colors=[rgb], radii=0.04))
            self._trail("truth", robot, xyt, rgb, 0.015)
            self._frame(f"world/truth/{robot}/frame", xyt, scale=0.6)

    def log_measurement(self, robot: str, target: str, stamp_ns: int, from_xy, to_xy) -> None:
        """An inter-robot (or robot-landmark) measurement drawn as a line from observer to target [m]."""
        with self._lock:
            self._check_open()
            self._set_time(stamp_ns)
            self.rec.log(f"world/measurements/{robot}/{target}",
                         rr.LineStrips3D([[_xyz(from_xy), _xyz(to_xy)]], colors=[self.color(robot)], radii=0.008))

    def log_observation(self, obs: Observation, observer_xyt, target_xy=None) -> bool:
        """Draw an inter-robot or landmark measurement where it puts its target (see `measurement_line`),
        given the observer's pose in the reference frame; returns False when there is nothing to draw."""
        target = getattr(obs, "target", None)
        line = measurement_line(obs, observer_xyt, target_xy) if target is not None else None
        if line is None:
            return False
        self.log_measurement(obs.robot, target, obs.stamp_ns, line[0], line[1])
        return True

    def log_trajectory(self, robot: str, traj: Trajectory, *, source: str = "truth") -> None:
        """A whole trajectory at once (e.g. truth or a replayed method): a time-indexed point per stamp
        on `world/<source>/<robot>/track` and the static line of all of it on `.../full_track`."""
        with self._lock:
            self._check_open()
            if len(traj) == 0:
                return
            pts = np.column_stack([traj.xyt[:, :2], np.zeros(len(traj))])
            self.rec.send_columns(f"world/{source}/{robot}/track", indexes=[self._time_column(traj.stamps_ns)],
                                  columns=rr.Points3D.columns(positions=pts))
            self.rec.log(f"world/{source}/{robot}/full_track",
                         rr.LineStrips3D([pts], colors=[self.color(robot)], radii=0.01), static=True)

    def close(self) -> None:
        """Flush everything and close the sinks (the .rrd file is complete afterwards); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self.rec.flush()
            self.rec.disconnect()

    def __enter__(self) -> "RerunSink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
