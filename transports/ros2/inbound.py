"""ROS 2 samples in: rmw_zenoh data keys of one domain -> fleetloc observations (`fleetloc serve --ros2`).

Per data key `<domain>/<topic>/<DDS type>/<type hash>` (rmw_zenoh, resolved once and cached as a
Route): which rule of the topic map (default the fleetloc convention: the namespace is the robot)
says what the topic carries, whether its type is one that kind is read from, and whether the key's
type hash is the one fleetloc computes for that type (REP-2016 RIHS01 over the distro's definitions;
Humble's `TypeHashNotSupported` is accepted and then read with Humble's definitions, which are Foxy's
for every message used here). Per sample: the attachment (rmw_zenoh: seq, source timestamp, the
publisher's GID), the CDR payload (rosbags), then the observation:

- the observation's `boot_id` is the publisher's GID in hex and its `seq` the publisher's sequence
  number, so the server's duplicate check and its log work as for JSON robots. A restarted ROS
  node is a new Zenoh session, hence a new GID: a new boot, as a rebooted fleetloc robot is;
- odometry (nav_msgs/Odometry) is read as increments between consecutive messages of one publisher
  on one topic (odometry.OdometryIncrements): the first message of a publisher gives none, and its
  chain restarts with a new publisher;
- the stamp is the header stamp, or the attachment's source timestamp for a rule with
  `stamp: bag` (the live twin of a bag's receive time), plus the rule's clock offset [ns].

Bad input never raises: a Rejection says why, for the robot whose namespace (or map rule) the key
names. A type that is not the rule's, a type hash that does not match, a type with no definition,
a missing or malformed attachment, a payload that does not decode, a message that does not make a
valid observation: refused. A topic no rule names (subscribed because it is under a robot's
`fleetloc/` namespace) or a key that is not rmw_zenoh's: ignored, counted, its reason sent once per
key (a publisher at 50 Hz would otherwise get a refusal per message for a topic it never meant for
fleetloc). A map's `ignore` topics are only counted.

Presence: rmw_zenoh announces every publisher with a liveliness token (`@ros2_lv/<domain>/...
/MP/...`, rmw_zenoh.parse_token) that vanishes when the node ends, and with its Zenoh session's
lease when the robot crashes or drops off the network. A robot is present while at least one
publisher of a topic fleetloc reads from it (its Route, as for the data) holds a token, and goes
stale when the last one vanishes, as a JSON robot does when its client's token goes
(`liveliness`). A robot whose publishers announce no tokens (a bare Zenoh publisher) is never
marked either way.
"""

from __future__ import annotations

import functools
import hashlib
from collections import OrderedDict
from dataclasses import dataclass

import zenoh

from fleetloc.datasets.ros2_topic_map import CONVENTION, TopicMap, TopicRule
from fleetloc.estimator.fusion import Refusal
from fleetloc.factors.base import ROBOT_ID_RE, Observation, diag
from fleetloc.factors.landmark_position import LandmarkPosition
from fleetloc.factors.odometry import Odometry
from fleetloc.factors.range import Range
from fleetloc.transports import refusals
from fleetloc.transports.ros2 import convert, interfaces as ifc
from fleetloc.transports.ros2.odometry import OdometryIncrements
from fleetloc.transports.ros2.rmw_zenoh import (ADMIN_SPACE, NO_TYPE_HASH, PUBLISHER, decode_attachment,
                                                parse_token, parse_topic_key)
from fleetloc.transports.zenoh_keys import RESERVED_IDS

#: data keys whose Route is kept (a fleet has a few topics per robot; cleared past this)
ROUTE_CACHE_MAX = 4096
#: odometry chains (one per publisher and topic) kept; the least recently fed is dropped past this
MAX_CHAINS = 4096
#: where a key names no robot
UNKNOWN_ROBOT = "_unknown"
#: the sender of the map's anchor positions (as datasets.rosbag2 names it)
MAP_SENDER = "map"
#: definitions for keys without a type hash (Humble's rmw_zenoh)
HASHLESS_DISTRO = "humble"

#: the message types each rule kind is read from
_TYPES = {
    "odometry": frozenset({ifc.ODOMETRY}),
    "truth": frozenset({ifc.POSE_STAMPED, ifc.ODOMETRY}),
    "uwb_range": frozenset({ifc.SENSOR_RANGE}),
    "measurement": frozenset(convert.measurement_types()),
}
#: the kinds a convention topic `/<robot>/fleetloc/<kind>` may name
_KIND_NAMES = tuple(sorted(cls.KIND for cls in convert.measurement_types().values()))


@dataclass(frozen=True)
class Rejection:
    """A sample that gives no observation, and why.

    refusal:      what goes on the robot's rejected key (the boot id and seq once the attachment was read)
    reason_class: the counter key (no values in it)
    ignored:      not meant for fleetloc (a topic no rule names): counted as ignored, not as refused
    tell:         put it on the rejected key (False for an ignored key's repeats and a map's `ignore`)"""

    refusal: Refusal
    reason_class: str
    ignored: bool = False
    tell: bool = True


@dataclass(frozen=True)
class TruthSample:
    """A truth topic's pose (x [m], y [m], theta [rad], reference frame) at stamp_ns: logged, never fused."""

    robot: str
    stamp_ns: int
    xyt: tuple[float, float, float]


@dataclass(frozen=True)
class Route:
    """What one data key carries (module docstring), resolved once.

    robot:   the observer (odometry, measurements, a UWB range's first node's robot) or the robot the
             refusals of the key go to
    owner:   the subscription that handles the key (a sample arrives once per matching subscription)
    decode:  the payload's deserializer (the key's type, with the definitions its hash names)
    problem: set when every sample of the key is rejected, before anything is decoded
    target:  a UWB range's (target, target kind)"""

    key: str
    topic: str
    robot: str
    owner: str
    rule: TopicRule | None = None
    msgtype: str = ""
    decode: convert.CdrReader | None = None
    problem: Rejection | None = None
    target: tuple[str, str] | None = None


class Ros2Inbound:
    """The ROS 2 input of one server (module docstring). Worker thread only: not thread-safe."""

    def __init__(self, domain: int, topic_map: TopicMap | None = None, distro: str = ifc.DEFAULT_DISTRO) -> None:
        self.domain = domain
        self.map = topic_map or CONVENTION
        self.distro = distro
        self._hashless = self.map.distro if self.map.distro in ("foxy", "humble") else HASHLESS_DISTRO
        self.subscriptions = subscriptions(domain, self.map)
        self._subs = [zenoh.KeyExpr(k) for k in self.subscriptions]
        self._routes: dict[str, Route] = {}
        self._chains: OrderedDict[tuple[str, str], OdometryIncrements] = OrderedDict()
        self._told: set[str] = set()
        #: robot -> the liveliness keys of its live publishers of topics fleetloc reads
        self._publishers: dict[str, set[str]] = {}
        #: the liveliness tokens of the domain (rmw_zenoh's admin space), for `liveliness`
        self.liveliness_key = f"{ADMIN_SPACE}/{domain}/**"

    # ------------------------------------------------------------------ keys
    def route(self, key: str) -> Route:
        """The key's Route (cached, bounded)."""
        r = self._routes.get(key)
        if r is None:
            if len(self._routes) >= ROUTE_CACHE_MAX:
                self._routes.clear()
                self._told.clear()
            r = self._routes[key] = self._resolve(key)
        return r

    def _owner(self, key: str) -> str:
        k = zenoh.KeyExpr(key)
        return next((str(s) for s in self._subs if s.includes(k)), self.subscriptions[0])

    def _resolve(self, key: str) -> Route:
        owner = self._owner(key)
        try:
            tk = parse_topic_key(key)
        except ValueError as exc:
            return Route(key, "", UNKNOWN_ROBOT, owner,
                         problem=_reject(UNKNOWN_ROBOT, str(exc), "ros2: not an rmw_zenoh data key", ignored=True))
        head = tk.topic.split("/")[1]
        rule, groups = self.map.rule_for(tk.topic) or (None, {})
        if rule is None or (rule.kind == "measurement" and groups.get("kind", _KIND_NAMES[0]) not in _KIND_NAMES):
            # no rule, or `/<robot>/fleetloc/<not a kind>`: a topic fleetloc does not read
            robot = head if _robot_ok(head) else UNKNOWN_ROBOT
            return Route(key, tk.topic, robot, owner, problem=_reject(
                robot, f"{tk.topic}: no topic of this name is read by fleetloc (see docs/ros2.md; a topic map names "
                       "others); ignored", "ros2: unknown topic", ignored=True))
        target = None
        if rule.kind == "uwb_range":
            ends = self.map.uwb_ends(rule, groups)
            if isinstance(ends, str):
                return Route(key, tk.topic, UNKNOWN_ROBOT, owner, rule, problem=_reject(
                    UNKNOWN_ROBOT, f"{tk.topic}: {ends}", "ros2: uwb range without a robot", ignored=True, tell=False))
            robot, target = ends[0], (ends[1], ends[2])
        else:
            robot = rule.robot_of(groups) or head
        if rule.kind == "ignore":
            return Route(key, tk.topic, robot if _robot_ok(robot) else UNKNOWN_ROBOT, owner, rule, problem=_reject(
                UNKNOWN_ROBOT, f"{tk.topic}: ignored by the topic map", "ros2: ignored by the map", ignored=True,
                tell=False))
        if not _robot_ok(robot):
            return Route(key, tk.topic, UNKNOWN_ROBOT, owner, rule, problem=_reject(
                UNKNOWN_ROBOT, f"{tk.topic}: robot {robot!r} is not a robot id (1-64 of A-Za-z0-9_-, not "
                               f"{', '.join(sorted(RESERVED_IDS))})", "ros2: bad robot id"))
        problem = self._type_problem(tk.topic, robot, rule, groups, tk.msgtype, tk.type_hash)
        decode = None
        if problem is None:
            decode = _reader(tk.msgtype, self._hashless if tk.type_hash == NO_TYPE_HASH else self.distro)
        return Route(key, tk.topic, robot, owner, rule, tk.msgtype, decode, problem, target)

    def _type_problem(self, topic: str, robot: str, rule: TopicRule, groups: dict[str, str], msgtype: str,
                      key_hash: str) -> Rejection | None:
        """Why every sample of a key with this type and hash is refused, or None."""
        wanted = _TYPES[rule.kind]
        if msgtype not in wanted:
            return _reject(robot, f"{topic} carries {msgtype}; fleetloc reads {rule.kind} from "
                                  f"{' or '.join(sorted(wanted))}", "ros2: wrong message type")
        kind = groups.get("kind")
        if rule.kind == "measurement" and kind is not None and kind != convert.measurement_types()[msgtype].KIND:
            return _reject(robot, f"{topic} carries {msgtype}, which is a "
                                  f"{convert.measurement_types()[msgtype].KIND}, not a {kind}",
                           "ros2: topic kind does not match the type")
        if key_hash == NO_TYPE_HASH:
            return None
        ours = ifc.type_hash(msgtype, self.distro)
        if key_hash != ours:
            return _reject(robot, f"{topic}: type hash {key_hash} of {msgtype} is not fleetloc's {ours} "
                                  f"({self.distro}): the publisher's definition differs", "ros2: type hash mismatch")
        return None

    # ------------------------------------------------------------------ samples
    def receive(self, route: Route, payload: bytes, attachment: bytes | None
                ) -> Observation | TruthSample | Rejection | None:
        """One sample of a key (its `route`) -> an observation, a truth sample, a Rejection, or None
        (an odometry message that starts a chain: no increment yet)."""
        if route.problem is not None:
            return self._problem(route)
        robot, topic = route.robot, route.topic
        try:
            att = decode_attachment(attachment)
        except ValueError as exc:
            return _reject(robot, f"{topic}: {exc}", "ros2: no or bad attachment")
        boot, seq = att.gid.hex(), att.seq
        try:
            msg = route.decode(payload)
        except Exception as exc:  # noqa: BLE001 - rosbags raises whatever a short or garbled buffer makes
            return _reject(robot, f"{topic}: payload does not decode as {route.msgtype} ({type(exc).__name__})",
                           "ros2: payload does not decode", boot, seq)
        rule = route.rule
        try:
            stamp = (att.source_timestamp_ns if rule.stamp == "bag" else convert.time_to_ns(msg.header.stamp)
                     ) + rule.clock_offset_ns
            if rule.kind == "odometry":
                step = self._chain(route, boot).feed(stamp, msg)
                return None if step is None else Odometry(robot=robot, stamp_ns=step.stamp_ns, seq=seq, boot_id=boot,
                                                          **step.fields())
            if rule.kind == "measurement":
                cls, kw = convert.measurement_fields(route.msgtype, msg)
                return cls(robot=robot, stamp_ns=stamp, seq=seq, boot_id=boot, **kw)
            if rule.kind == "uwb_range":
                target, target_kind = route.target
                return Range(robot=robot, stamp_ns=stamp, seq=seq, boot_id=boot, target=target, target_kind=target_kind,
                             range_m=float(msg.range), sigma_m=rule.sigma_m)
            return TruthSample(robot, stamp, convert.truth_xyt(route.msgtype, msg))
        except (ValueError, TypeError, KeyError, OverflowError) as exc:  # ValidationError is a ValueError
            return _reject(robot, f"{topic}: {exc}", f"ros2: {refusals.reason_class(exc)}", boot, seq)

    def _problem(self, route: Route) -> Rejection:
        p = route.problem
        if p.ignored and p.tell:
            if route.key in self._told:
                return Rejection(p.refusal, p.reason_class, ignored=True, tell=False)
            self._told.add(route.key)
        return p

    def _chain(self, route: Route, boot: str) -> OdometryIncrements:
        """The increments of one publisher (boot) on one key; least recently fed dropped past MAX_CHAINS."""
        k = (route.key, boot)
        chain = self._chains.get(k)
        if chain is None:
            chain = self._chains[k] = route.rule.odometry_increments()
            while len(self._chains) > MAX_CHAINS:
                self._chains.popitem(last=False)
        else:
            self._chains.move_to_end(k)
        return chain

    def liveliness(self, key: str, present: bool) -> tuple[str, bool] | None:
        """A liveliness token of the domain appeared (`present`) or vanished -> (robot, whether it
        now has a live publisher) when that changed, else None (module docstring: a publisher of a
        topic fleetloc reads; nodes, subscriptions, other topics and keys that are not rmw_zenoh's
        change nothing)."""
        try:
            token = parse_token(key)
        except ValueError:
            return None
        if token.kind != PUBLISHER or token.topic is None:
            return None
        route = self.route(token.topic.keyexpr)
        if route.problem is not None:
            return None
        live = self._publishers.get(route.robot)
        was = bool(live)
        if present:
            if live is None:
                if len(self._publishers) >= MAX_CHAINS:  # bounded: the robots without a live publisher go first
                    self._publishers = {r: k for r, k in self._publishers.items() if k}
                live = self._publishers[route.robot] = set()
            live.add(key)
        elif live is not None:
            live.discard(key)
        now = bool(live)
        return (route.robot, now) if now != was else None

    def anchors(self, stamp_ns: int) -> list[LandmarkPosition]:
        """The map's fixed UWB anchors as the landmark map (sender MAP_SENDER) the server admits at
        start. Their boot id is a digest of the anchors, so a restart with the same map sends
        duplicates of what its log already holds, and a changed map a new boot."""
        anchors = self.map.anchors()
        if not anchors:
            return []
        boot = hashlib.blake2b(repr(sorted(anchors.items())).encode(), digest_size=8).hexdigest()
        return [LandmarkPosition(robot=MAP_SENDER, stamp_ns=stamp_ns, seq=i, boot_id=boot, landmark=lm, xy_m=xy,
                                 cov_2x2=diag(sigma, sigma))
                for i, (lm, (xy, sigma)) in enumerate(anchors.items())]


def subscriptions(domain: int, tmap: TopicMap) -> tuple[str, ...]:
    """The key expressions that receive every topic the map reads: each rule's pattern with every
    chunk that holds a placeholder made `*`, then `/*/*` for the DDS type and the hash; for the
    convention `<domain>/*/fleetloc/**` instead of its measurement rule, so an unknown topic under a
    robot's fleetloc namespace is seen (and ignored with a reason). Expressions included in another
    are left out; those that only intersect stay (Route.owner picks one of them per key)."""
    out: list[str] = []
    for rule in tmap.rules:
        if rule.kind == "ignore":
            continue
        chunks = ["*" if "{" in c else c for c in rule.topic.strip("/").split("/")]
        out.append("/".join([str(domain), *chunks, "*", "*"]))
    if tmap is CONVENTION:
        out = [k for k in out if "/fleetloc/" not in k] + [f"{domain}/*/fleetloc/**"]
    exprs = [zenoh.KeyExpr(k) for k in dict.fromkeys(out)]
    kept = [e for i, e in enumerate(exprs)
            if not any(j != i and o.includes(e) and not (e.includes(o) and j > i) for j, o in enumerate(exprs))]
    return tuple(str(e) for e in kept)


@functools.cache
def _reader(msgtype: str, distro: str) -> convert.CdrReader:
    """One deserializer per type and distro, shared by every key that carries it."""
    return convert.CdrReader(msgtype, ifc.typestore(distro))


def _robot_ok(robot: str | None) -> bool:
    return bool(robot) and ROBOT_ID_RE.match(robot) is not None and robot not in RESERVED_IDS


def _reject(robot: str, reason: str, reason_class: str, boot_id: str | None = None, seq: int | None = None, *,
            ignored: bool = False, tell: bool = True) -> Rejection:
    """A final refusal (the same sample is refused again) or an ignored sample."""
    return Rejection(Refusal(robot, reason, None, boot_id, seq if seq is not None and seq >= 0 else None),
                     reason_class, ignored, tell)
