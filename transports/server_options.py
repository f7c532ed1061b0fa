"""What `fleetloc serve` configures (ServerOptions, checked on construction), the per-robot budgets
built from it, and the start checks of the write-ahead log directory (ServerError, one line)."""

from __future__ import annotations

import errno
import math
import os
import tempfile
from dataclasses import dataclass

from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors import codec
from fleetloc.factors.errors import FleetlocError, ValidationError
from fleetloc.transports.budget import DEFAULT_BYTES_PER_S, DEFAULT_FLEET_RATE_HZ, DEFAULT_RATE_HZ, RobotBudget
from fleetloc.transports.sessions import SESSION_GAP_S, SESSION_MODES
from fleetloc.transports.zenoh_session import DEFAULT_ENDPOINT, SessionOptions


class ServerError(FleetlocError):
    """The server cannot start (e.g. its log directory is not writable) or could not go on."""


@dataclass(frozen=True)
class ServerOptions:
    """Everything `fleetloc serve` configures. Times in seconds.

    rate_hz:       step + publish cadence of the estimates
    reorder_s:     the reorder buffer holds observations this long (data time) before applying them
    idle_drain_s:  with no new data for this long (wall time) the buffer is applied completely
    max_future_s:  observations stamped further ahead of the server clock are refused
    frame_every_s: ref_T_odom (and its marginal) is recomputed at most this often per robot
    ack_every_s:   acknowledgements (what is logged: a contiguous floor and runs above it, transports.acks)
                   are sent at most this often per robot
    log_estimates_hz: estimates (and their Foxglove twins) written to the log per robot and second
    log_dir:       write-ahead log directory (None: no log, no recovery)
    auto_reference: with graph.reference_robot None, the first robot whose odometry arrives is the
                   reference (False: the landmarks' frame is the reference)
    max_failed_steps: this many estimator steps failing in a row, and not contained (a failure no
                   observation can be blamed for), stop the server; a single one is counted and the next
                   step retries
    session_mode:  on a log: "continue" its last session, "new", or "auto" (continue when the log was
                   last written at most session_gap_s [s] ago), transports.sessions
    accept_damaged_log: start on the intact part of a log that lost acknowledged observations
    robot_rate_hz, robot_bytes_per_s: each robot's budget in observations [1/s] and payload bytes
                   [B/s] (truth has its own, the same), token buckets checked on the key before any
                   decoding (transports/budget.py: the maths and why the defaults admit MRCLAM replayed
                   at 10x); past it a sample is dropped and the robot told, retryable, at most once per
                   ack period. math.inf: no limit
    fleet_rate_hz: observations per second admitted for the whole fleet while robots ask for more:
                   shared max-min (a robot below its share is never limited, the heavier ones get an
                   equal share of the rest; math.inf: none)
    ros2:          also read ROS 2 robots over rmw_zenoh and publish estimates as ROS 2 topics
                   (transports.ros2.inbound / outbound, docs/ros2.md), beside the JSON keys
    ros2_domain:   the ROS_DOMAIN_ID whose data keys are read and written (0-232)
    ros2_map:      a topic map (datasets.ros2_topic_map) naming what the topics carry; None: the
                   fleetloc convention (the namespace is the robot)
    ros2_frame:    the ROS frame id of the fleet's reference frame (poses' header, /tf's parent)
    ros2_distro:   the definitions estimates are written with and hashed keys are checked against
                   (foxy and humble: keys without type hashes)
    standby:       a replicated server (transports.leadership, docs/site.md): it follows the fleet's
                   primary as a hot standby when there is one (its log stream, transports.standby), takes
                   over when the primary's liveliness token vanishes, and is the primary when it finds none
                   within standby_wait_s [s]; of two primaries the later started steps down (not with
                   ros2: ROS 2 samples are not held for a takeover)
    queue_size:    samples each Zenoh FIFO channel holds before it pushes back. Small on purpose: a
                   robot sending at full speed (congestion control BLOCK) keeps whatever it is full,
                   and everyone's samples wait behind it (queue_size x the ~2 us a refused sample
                   costs) and pin its memory (up to 64 KB each); 2,000 is ~5 ms and <= 128 MB
                   (100,000 holds 800 MB and seconds of samples under a flood)

    Values out of range raise ValidationError naming the field (a rate of 0 would stop the worker).
    """

    fleet: str = "default"
    session: SessionOptions = SessionOptions(listen=(DEFAULT_ENDPOINT,))
    graph: GraphConfig = GraphConfig()
    rate_hz: float = 25.0
    reorder_s: float = 0.02
    idle_drain_s: float = 0.5
    max_future_s: float = 5.0
    frame_every_s: float = 1.0
    log_dir: str | None = "fleetloc-log"
    log_max_bytes: int = 64 * 1024 * 1024
    log_max_age_s: float = 3600.0
    log_estimates_hz: float = 1.0
    ack_every_s: float = 0.2
    queue_size: int = 2_000
    auto_reference: bool = True
    max_failed_steps: int = 10
    session_mode: str = "auto"  # on a log: continue its last session, open a new one, or decide (transports.sessions)
    session_gap_s: float = SESSION_GAP_S
    accept_damaged_log: bool = False
    robot_rate_hz: float = DEFAULT_RATE_HZ
    robot_bytes_per_s: float = DEFAULT_BYTES_PER_S
    fleet_rate_hz: float = DEFAULT_FLEET_RATE_HZ
    ros2: bool = False
    ros2_domain: int = 0
    ros2_map: str | None = None
    ros2_frame: str = "map"
    ros2_distro: str = "jazzy"
    standby: bool = False
    standby_wait_s: float = 1.0

    def __post_init__(self) -> None:
        def number(name: str, *, positive: bool, allow_inf: bool = False) -> None:
            v = getattr(self, name)
            ok = (not isinstance(v, bool) and isinstance(v, (int, float)) and not math.isnan(v)
                  and (allow_inf or math.isfinite(v)) and (v > 0 if positive else v >= 0))
            if not ok:
                raise ValidationError(name, v, f"must be a {'' if allow_inf else 'finite '}number "
                                               f"{'> 0' if positive else '>= 0'}")

        if self.session_mode not in SESSION_MODES:
            raise ValidationError("session_mode", self.session_mode, f"must be one of {', '.join(SESSION_MODES)}")
        number("session_gap_s", positive=True)
        for name in ("rate_hz", "log_estimates_hz", "log_max_age_s", "standby_wait_s"):
            number(name, positive=True)
        for name in ("max_future_s", "robot_rate_hz", "robot_bytes_per_s", "fleet_rate_hz"):
            number(name, positive=True, allow_inf=True)
        for name in ("reorder_s", "idle_drain_s", "frame_every_s", "ack_every_s"):
            number(name, positive=False)
        for name in ("log_max_bytes", "queue_size", "max_failed_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValidationError(name, v, "must be a whole number >= 1")
        d = self.ros2_domain
        if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= 232:
            raise ValidationError("ros2_domain", d, "must be a whole number in [0, 232] (ROS_DOMAIN_ID)")
        if self.ros2_distro not in ("foxy", "humble", "jazzy"):
            raise ValidationError("ros2_distro", self.ros2_distro, "must be one of foxy, humble, jazzy")
        if self.standby and self.ros2:  # a standby would have to decode and hold ROS samples like JSON ones
            raise ValidationError("standby", self.standby, "not with ros2: a hot standby follows JSON robots only")
        if not isinstance(self.ros2_frame, str) or not self.ros2_frame.strip():
            raise ValidationError("ros2_frame", self.ros2_frame, "must be a non-empty frame id")


def probe_writable(path: str | os.PathLike, *, file: bool = False) -> None:
    """Raise OSError (its strerror says why) unless `path` can be written, creating nothing: the
    existing file `path` opens for appending (with `file`), else a new file can be made in `path`
    (without `file`) or beside it (with `file`), or, where that folder does not exist yet, in the
    nearest existing parent it would be created in (which must be a directory)."""
    path = os.path.abspath(path)
    if file and os.path.exists(path):
        with open(path, "ab"):
            return
    folder = os.path.dirname(path) if file else path
    probe = folder
    while not os.path.exists(probe):
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if not os.path.isdir(probe):
        raise NotADirectoryError(errno.ENOTDIR, "not a directory" if probe == folder else f"{probe} is not a directory")
    with tempfile.TemporaryFile(dir=probe):
        pass


def check_log_dir(directory: str) -> None:
    """Make sure the log can be written in `directory` (an existing directory, or one that can be
    created where the nearest existing parent is) without creating anything; ServerError (one line,
    naming the directory) otherwise."""
    try:
        probe_writable(directory)
    except OSError as exc:
        raise ServerError(f"cannot write the log directory {directory}: {exc.strerror or exc}") from exc


def robot_budgets(options: ServerOptions) -> dict[str, RobotBudget]:
    """The per-robot budgets of the observation and truth channels ({} when every limit is inf).
    Notices at most once per ack period (at least one step period, so a 0 ack period is not a
    notice per drain)."""
    def make() -> RobotBudget:
        return RobotBudget(options.robot_rate_hz, options.robot_bytes_per_s, max_bytes=codec.MAX_MESSAGE_BYTES,
                           notice_every_s=max(options.ack_every_s, 1.0 / options.rate_hz),
                           fleet_rate_hz=options.fleet_rate_hz)

    obs = make()
    return {} if obs.unlimited else {"obs": obs, "truth": make()}

