"""A rosbag2 folder (MCAP or sqlite3) as a fleetloc replay source: observations plus truth
Trajectories, the same RecordedDataset the MRCLAM and TIERS loaders give.

    data = load_rosbag2("../shared/data/tiers_ros2_shortbag", load_topic_map("datasets/ros2_maps/tiers_shortbag.yaml"))

Which topic carries what is the topic map's (datasets.ros2_topic_map; default: the fleetloc
convention, which transports.ros2.export writes). Types: the bag's embedded definitions where it
has them (MCAP, rosbag2 from Iron on), else the map's distro's standard messages plus fleetloc_msgs
(a Foxy-era sqlite3 bag embeds none). Conversion: transports.ros2.convert, and for odometry
transports.ros2.odometry (increments between consecutive messages of a topic, in stamp order).

Never fatal, always counted in stats: topics the map does not name (`unmapped_topics`), topics it
ignores (`ignored_topics`), types with no definition (`undefined_types`), messages that do not
decode or do not make a valid observation (`rejected`, with the first reasons), UWB ranges between
two anchors or two nodes on one robot, odometry messages that give no increment. A measurement
outside its robots' odometry spans is kept, as the MRCLAM loader keeps it: the graph decides.

The source: observations sorted and numbered as datasets.recorded.sequenced does (stamp, then
landmark map, odometry, measurements, then robot, then bag order; seq per robot from 0, boot "0":
a bag keeps no boot ids); truth per robot from its truth topic; each anchor UWB node one
LandmarkPosition (sender "map") at the first stamp; initial_poses = truth at each robot's first
odometry stamp (or the nearest sample within 0.5 s); reference_robot the map's, else the bag's custom_data `fleetloc.reference_robot`,
else None (the landmarks' frame) when there are landmarks, else the first robot with truth. A bag
fleetloc exported (custom_data `fleetloc.replay_frame`, transports.ros2.export.ReplayFrame) gives
its source's start, start poses and landmarks instead, so its replay is the source's.
"""

from __future__ import annotations

import logging
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from fleetloc.datasets.recorded import Record, RecordedDataset, sequenced
from fleetloc.datasets.ros2_topic_map import CONVENTION, TopicMap, TopicRule
from fleetloc.estimator.types import Trajectory
from fleetloc.factors.base import diag
from fleetloc.factors.errors import FleetlocError
from fleetloc.factors.landmark_position import LandmarkPosition
from fleetloc.factors.odometry import Odometry
from fleetloc.factors.range import Range
from fleetloc.transports.ros2 import convert, interfaces as ifc
from fleetloc.transports.ros2.export import REFERENCE_ROBOT_KEY, REPLAY_FRAME_KEY, ReplayFrame

log = logging.getLogger(__name__)

MAP_SENDER = "map"
#: kind rank in the stream at equal stamps (datasets.recorded): the map first, then odometry, then
#: measurements, so a measurement finds its robots' poses
RANK_MAP, RANK_ODOMETRY, RANK_MEASUREMENT = 0, 1, 2
#: definitions for a bag without embedded ones and a map without `distro`: Foxy and Humble share
#: every standard message fleetloc reads (Jazzy's Range has one more field)
DEFAULT_BAG_DISTRO = "humble"
#: the rejection reasons kept verbatim in stats (the rest are counted)
QUOTED_REJECTIONS = 5
#: a truth topic's samples further apart than this are not interpolated across (initial poses)
TRUTH_MAX_GAP_NS = 500_000_000


def is_rosbag2(path: str | Path) -> bool:
    """A rosbag2 folder: metadata.yaml beside .mcap or .db3 files."""
    p = Path(path)
    return p.is_dir() and (p / "metadata.yaml").is_file()


def load_rosbag2(path: str | Path, topic_map: TopicMap | None = None, time_limit_s: float | None = None
                 ) -> RecordedDataset:
    """The bag as a replay source (module docstring); FleetlocError for a folder that is not a bag.
    `time_limit_s`: only the observations and truth of the first that many seconds from the start
    (stamps <= start + limit, as the MRCLAM loader cuts)."""
    from rosbags.highlevel import AnyReader

    path = Path(path)
    if not is_rosbag2(path):
        raise FleetlocError(f"{path}: not a rosbag2 folder (no metadata.yaml)")
    tmap = topic_map or CONVENTION
    stats: dict[str, Any] = {"unmapped_topics": {}, "ignored_topics": {}, "undefined_types": {},
                             "rejected": Counter(), "rejected_examples": [], "skipped": Counter()}
    store = ifc.typestore(tmap.distro or DEFAULT_BAG_DISTRO)
    per_topic: dict[str, list[tuple[int, Any]]] = defaultdict(list)  # decoded messages, bag order
    with AnyReader([path], default_typestore=store) as reader:
        wanted = {}
        for conn in reader.connections:
            found = tmap.rule_for(conn.topic)
            if found is None:
                stats["unmapped_topics"][conn.topic] = conn.msgcount
            elif found[0].kind == "ignore":
                stats["ignored_topics"][conn.topic] = conn.msgcount
            elif conn.msgtype not in reader.typestore.types:
                stats["undefined_types"][conn.topic] = conn.msgtype
            else:
                wanted[conn.id] = (conn, *found)
        for conn, bag_ns, raw in reader.messages(connections=[w[0] for w in wanted.values()]):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:  # a damaged or mis-typed payload: counted, never fatal
                _reject(stats, conn.topic, f"does not decode as {conn.msgtype} ({type(exc).__name__})")
                continue
            per_topic[conn.topic].append((bag_ns, msg))
        topics = {w[0].topic: w for w in wanted.values()}
    custom = _custom_data(path)
    frame = ReplayFrame.from_json(custom[REPLAY_FRAME_KEY]) if REPLAY_FRAME_KEY in custom else None
    data = _build(path, tmap, topics, per_topic, stats, tmap.reference_robot or custom.get(REFERENCE_ROBOT_KEY))
    if frame is not None:  # a fleetloc export: its source's own start, start poses and landmarks
        data.start_ns = min(frame.start_ns, data.start_ns)
        data.duration_s = (data.end_ns - data.start_ns) * 1e-9
        data.initial_poses = dict(frame.initial_poses)
        data.landmarks = {**frame.landmarks, **data.landmarks}
    return data if time_limit_s is None else _cut(data, data.start_ns + round(time_limit_s * 1e9))


def _cut(data: RecordedDataset, limit_ns: int) -> RecordedDataset:
    """`data` up to stamp limit_ns (its observations and truth samples)."""
    data.observations = [o for o in data.observations if o.stamp_ns <= limit_ns]
    if not data.observations:
        raise FleetlocError(f"{data.source}: no observations in the time limit")
    data.truth = {r: Trajectory(t.stamps_ns[t.stamps_ns <= limit_ns], t.xyt[t.stamps_ns <= limit_ns])
                  for r, t in data.truth.items()}
    data.end_ns = max(o.stamp_ns for o in data.observations)
    data.duration_s = (data.end_ns - data.start_ns) * 1e-9
    return data


def _custom_data(path: Path) -> dict[str, str]:
    """The bag's metadata custom_data (rosbag2 from Humble on; {} when it has none)."""
    from ruamel.yaml import YAML

    doc = YAML(typ="safe", pure=True).load((path / "metadata.yaml").read_text(encoding="utf-8"))
    return dict((doc or {}).get("rosbag2_bagfile_information", {}).get("custom_data") or {})


def _stamp(rule: TopicRule, bag_ns: int, msg: Any) -> int:
    base = bag_ns if rule.stamp == "bag" else convert.time_to_ns(msg.header.stamp)
    return base + rule.clock_offset_ns


def _reject(stats: dict, topic: str, reason: str) -> None:
    stats["rejected"][topic] += 1
    if len(stats["rejected_examples"]) < QUOTED_REJECTIONS:
        stats["rejected_examples"].append(f"{topic}: {reason}")


def _build(path: Path, tmap: TopicMap, topics: dict, per_topic: dict[str, list[tuple[int, Any]]],
           stats: dict, reference: str | None) -> RecordedDataset:
    recs: list[Record] = []
    rec_topics: list[str] = []  # the topic of each record (rejections name it)
    truth_rows: dict[str, list[tuple[int, tuple[float, float, float]]]] = defaultdict(list)
    spans: dict[str, list[int]] = {}  # robot -> [first odometry start, last odometry stamp]
    order = 0

    def add(rec: Record, topic: str) -> None:
        nonlocal order
        recs.append(rec)
        rec_topics.append(topic)
        order += 1

    for topic, (conn, rule, groups) in sorted(topics.items()):
        msgs = sorted(((_stamp(rule, b, m), m) for b, m in per_topic.get(topic, [])), key=lambda r: r[0])
        robot = rule.robot_of(groups)
        if rule.kind == "odometry":
            inc = rule.odometry_increments()
            for ns, msg in msgs:
                step = inc.feed(ns, msg)
                if step is not None:
                    add((step.stamp_ns, RANK_ODOMETRY, robot, order, Odometry, step.fields()), topic)
                    span = spans.setdefault(robot, [step.start_ns, step.stamp_ns])
                    span[0], span[1] = min(span[0], step.start_ns), max(span[1], step.stamp_ns)
            for why, n in inc.skipped.items():
                stats["skipped"][f"odometry_{why}"] += n
        elif rule.kind == "truth":
            truth_rows[robot] += [(ns, convert.truth_xyt(conn.msgtype, msg)) for ns, msg in msgs]
        elif rule.kind == "uwb_range":
            ends = _uwb_ends(tmap, rule, groups, stats, len(msgs))
            for ns, msg in msgs if ends is not None else ():
                observer, target, kind = ends
                kw = {"target": target, "target_kind": kind, "range_m": float(msg.range), "sigma_m": rule.sigma_m}
                add((ns, RANK_MEASUREMENT, observer, order, Range, kw), topic)
        else:  # measurement: fleetloc_msgs, the observer is the namespace's robot
            for ns, msg in msgs:
                try:
                    cls, kw = convert.measurement_fields(conn.msgtype, msg)
                except (KeyError, ValueError) as exc:
                    _reject(stats, topic, f"not a fleetloc measurement ({exc})")
                    continue
                if cls is LandmarkPosition:
                    add((ns, RANK_MAP, robot, order, cls, kw), topic)
                else:
                    add((ns, RANK_MEASUREMENT, robot, order, cls, kw), topic)
    if not recs:
        raise FleetlocError(f"{path}: no observations on the topics the map names "
                            f"(unmapped topics: {', '.join(sorted(stats['unmapped_topics'])) or 'none'})")
    start_ns = min(r[0] for r in recs)
    for landmark, (xy, sigma) in tmap.anchors().items():
        add((start_ns, RANK_MAP, MAP_SENDER, -1, LandmarkPosition,
             {"landmark": landmark, "xy_m": xy, "cov_2x2": diag(sigma, sigma)}), "uwb_nodes")
    counts: Counter[str] = Counter()
    observations = _observations(recs, rec_topics, counts, stats)
    if not observations:
        raise FleetlocError(f"{path}: no valid observations on the topics the map names ({stats['rejected_examples']})")
    landmarks = {o.landmark: tuple(o.xy_m) for o in observations if isinstance(o, LandmarkPosition)}
    truth = {r: _trajectory(rows) for r, rows in sorted(truth_rows.items())}
    initial = _initial_poses(truth, spans)
    if reference is None and not landmarks:
        reference = next((r for r in sorted(spans) if r in initial), None)
    end_ns = max(o.stamp_ns for o in observations)
    stats["rejected"], stats["skipped"] = dict(stats["rejected"]), dict(stats["skipped"])
    stats.update(counts=dict(counts), robots=sorted(spans))
    return RecordedDataset(observations=observations, truth=truth, initial_poses=initial, reference_robot=reference,
                           landmarks=landmarks, start_ns=start_ns, end_ns=end_ns, duration_s=(end_ns - start_ns) * 1e-9,
                           stats=stats, source=str(path), mode="ros2", noise=None)


def _observations(recs: list[Record], topics: list[str], counts: Counter, stats: dict) -> list:
    """sequenced(recs), each record built once; only when one does not make a valid observation (a
    bag's value out of band: rare) are they checked one by one first and the invalid ones rejected
    (so an invalid record takes no seq)."""
    try:
        return sequenced(list(recs), counts)
    except (ValueError, TypeError):
        counts.clear()
        return sequenced([r for r, t in zip(recs, topics) if _valid(r, t, stats)], counts)


def _valid(rec: Record, topic: str, stats: dict) -> bool:
    """Whether the record makes a valid observation (sequenced then builds it with its seq): a value
    out of band or not finite is rejected and counted, not raised."""
    stamp, _, robot, _, cls, kw = rec
    try:
        cls(robot=robot, stamp_ns=stamp, **kw)
        return True
    except (ValueError, TypeError) as exc:
        _reject(stats, topic, str(exc))
        return False


def _uwb_ends(tmap: TopicMap, rule: TopicRule, groups: dict[str, str], stats: dict,
              n: int) -> tuple[str, str, str] | None:
    """TopicMap.uwb_ends, with a range that has no observer counted (its n messages) as None."""
    ends = tmap.uwb_ends(rule, groups)
    if isinstance(ends, str):
        stats["skipped"][ends] += n
        return None
    return ends


def _trajectory(rows: list[tuple[int, tuple[float, float, float]]]) -> Trajectory:
    rows.sort(key=lambda r: r[0])
    kept = [r for i, r in enumerate(rows) if i == 0 or r[0] != rows[i - 1][0]]  # one sample per stamp
    xyt = np.array([r[1] for r in kept], dtype=float).reshape(-1, 3)
    # a quaternion's yaw is wrapped; truth is interpolated between samples (initial poses, scoring),
    # which must not cross the +-pi seam the long way
    xyt[:, 2] = np.unwrap(xyt[:, 2])
    return Trajectory(np.array([r[0] for r in kept], dtype=np.int64), xyt)


def _initial_poses(truth: dict[str, Trajectory], spans: dict[str, list[int]]) -> dict[str, tuple[float, float, float]]:
    """Truth at each robot's first odometry stamp; where that stamp is just outside the truth (a
    motion capture that starts a frame after the odometry), the nearest truth sample within
    TRUTH_MAX_GAP_NS."""
    from fleetloc.datasets.mrclam import interpolate_truth

    out = {}
    for robot, (t0, _) in spans.items():
        traj = truth.get(robot)
        if traj is None or not len(traj):
            continue
        xyt, ok = interpolate_truth(traj, np.array([t0]), TRUTH_MAX_GAP_NS)
        if ok[0]:
            out[robot] = tuple(float(v) for v in xyt[0])
            continue
        k = int(np.argmin(np.abs(traj.stamps_ns - t0)))
        if abs(int(traj.stamps_ns[k]) - t0) <= TRUTH_MAX_GAP_NS:
            out[robot] = tuple(float(v) for v in traj.xyt[k])
    return out
