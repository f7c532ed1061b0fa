"""ROS 2 topic maps (`--ros2-map MAP.yaml`): which topics of a bag or a live ROS 2 system carry what
for fleetloc, because real robots and bags have their own names. Without a map the fleetloc
convention applies (CONVENTION: `/<robot>/odom`, `/<robot>/fleetloc/<kind>`, `/<robot>/ground_truth`).

    distro: foxy                    # standard definitions for a bag that embeds none (foxy|humble|jazzy)
    reference_robot: turtle01       # optional: the robot whose start the graph is given
    uwb_nodes:                      # what carries each UWB node: a robot, or a fixed anchor
      "7": {robot: turtle01}
      "1": {position: [4.07, 9.24], sigma_m: 0.1}   # anchor: reference-frame position [m], its sd [m]
    topics:                         # first match wins; a {name} matches one topic chunk or part of it
      - {topic: "/cali/turtle{n}/odom", kind: odometry, robot: "turtle{n}", density: [0.02, 0.02, 0.02]}
      - {topic: "/uwb/tof/n_{a}/n_{b}/distance", kind: uwb_range, nodes: ["{a}", "{b}"], sigma_m: 0.15}
      - {topic: "/vrpn_client_node/turtlebot{n}_cap/pose", kind: truth, robot: "turtle0{n}"}
      - {topic: "/turtle02/odom", kind: ignore}

kinds: `odometry` (nav_msgs/Odometry; `density` [m/sqrt(s), m/sqrt(s), rad/sqrt(s)] where its twist
covariance is zero, `max_gap_s`, `heading: pose|twist`: the heading from the pose's orientation
(default) or integrated from twist.angular.z, for a driver whose orientation is frozen while the
robot turns), `truth` (geometry_msgs/PoseStamped or nav_msgs/Odometry),
`uwb_range` (sensor_msgs/Range between the things carrying UWB nodes `nodes`; `sigma_m`, which
Range does not carry before Jazzy), `measurement` (fleetloc_msgs, observer `robot`), `ignore` (known
and deliberately unused: counted apart from topics the map does not name). Every rule may set
`stamp: header|bag` (the header stamp, or the bag's receive time where headers are empty) and
`clock_offset_s` (added to that stamp: a topic whose clock disagrees with the others').

Parsed with ruamel.yaml's safe loader; a bad map is one ValueError naming the field and the value.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleetloc.transports.ros2.odometry import MAX_ODOMETRY_GAP_S, NOMINAL_ODOMETRY_DENSITY, OdometryIncrements
from fleetloc.transports.ros2.interfaces import DISTROS

KINDS = ("odometry", "truth", "uwb_range", "measurement", "ignore")
STAMPS = ("header", "bag")
HEADINGS = ("pose", "twist")
_PLACEHOLDER = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)\}")


@dataclass(frozen=True)
class TopicRule:
    """One `topics:` entry. robot and nodes are templates over the pattern's placeholders."""

    topic: str
    kind: str
    robot: str | None = None
    nodes: tuple[str, str] = ("{a}", "{b}")
    sigma_m: float | None = None
    density: tuple[float, float, float] | None = None
    max_gap_s: float | None = None
    stamp: str = "header"
    clock_offset_ns: int = 0
    heading: str = "pose"

    def odometry_increments(self) -> OdometryIncrements:
        """The reader of one odometry topic this rule names (a bag's topic, a live publisher's)."""
        return OdometryIncrements(self.density or NOMINAL_ODOMETRY_DENSITY, self.max_gap_s or MAX_ODOMETRY_GAP_S,
                                  heading_from_twist=self.heading == "twist")

    def match(self, topic: str) -> dict[str, str] | None:
        """The placeholders' values when `topic` matches the pattern, else None."""
        m = _compile(self.topic).fullmatch(topic)
        return None if m is None else m.groupdict()

    def robot_of(self, groups: dict[str, str]) -> str | None:
        return None if self.robot is None else self.robot.format(**groups)

    def nodes_of(self, groups: dict[str, str]) -> tuple[str, str]:
        return self.nodes[0].format(**groups), self.nodes[1].format(**groups)


@dataclass(frozen=True)
class UwbNode:
    """What carries a UWB node: a robot (`robot`) or a fixed anchor at `position` (x, y [m] in the
    reference frame) known to `sigma_m` [m] per axis."""

    robot: str | None = None
    position: tuple[float, float] | None = None
    sigma_m: float = 0.01

    def landmark(self, node: str) -> str:
        """The landmark id an anchor node gets in fleetloc."""
        return f"uwb{node}"


@dataclass(frozen=True)
class TopicMap:
    rules: tuple[TopicRule, ...]
    uwb_nodes: dict[str, UwbNode] = field(default_factory=dict)
    distro: str | None = None
    reference_robot: str | None = None

    def rule_for(self, topic: str) -> tuple[TopicRule, dict[str, str]] | None:
        """The first rule matching the topic, with the placeholders' values."""
        for rule in self.rules:
            groups = rule.match(topic)
            if groups is not None:
                return rule, groups
        return None

    def uwb_ends(self, rule: TopicRule, groups: dict[str, str]) -> tuple[str, str, str] | str:
        """(observer robot, target, target kind) of a `uwb_range` rule's range, or why it has none
        (a short tag: `uwb_unknown_node`, `uwb_anchor_to_anchor`, `uwb_same_robot`). The first node's
        robot observes; a robot-anchor pair is always observed by the robot, the anchor a landmark."""
        a, b = rule.nodes_of(groups)
        na, nb = self.uwb_nodes.get(a), self.uwb_nodes.get(b)
        if na is None or nb is None:
            return "uwb_unknown_node"
        if na.robot is None:
            (a, na), (b, nb) = (b, nb), (a, na)
        if na.robot is None:
            return "uwb_anchor_to_anchor"
        if nb.robot is None:
            return na.robot, nb.landmark(b), "landmark"
        if nb.robot == na.robot:
            return "uwb_same_robot"
        return na.robot, nb.robot, "robot"

    def anchors(self) -> dict[str, tuple[tuple[float, float], float]]:
        """Landmark id -> (position [m], sigma [m]) of every fixed UWB anchor, when a rule uses UWB."""
        if not any(r.kind == "uwb_range" for r in self.rules):
            return {}
        return {node.landmark(k): (node.position, node.sigma_m)
                for k, node in sorted(self.uwb_nodes.items()) if node.position is not None}


#: the fleetloc convention (transports.ros2.export writes it); `/<robot>/fleetloc/pose` is the
#: estimate fleetloc publishes back (transports.ros2.outbound), never an input
CONVENTION = TopicMap(rules=(
    TopicRule("/{robot}/fleetloc/pose", "ignore"),  # what a fleetloc server publishes back
    TopicRule("/{robot}/odom", "odometry", robot="{robot}"),
    TopicRule("/{robot}/ground_truth", "truth", robot="{robot}"),
    TopicRule("/{robot}/fleetloc/{kind}", "measurement", robot="{robot}"),
))


def _compile(pattern: str) -> re.Pattern:
    return _compiled.get(pattern) or _compiled.setdefault(pattern, _build(pattern))


_compiled: dict[str, re.Pattern] = {}


def _build(pattern: str) -> re.Pattern:
    out, pos = [], 0
    for m in _PLACEHOLDER.finditer(pattern):
        out.append(re.escape(pattern[pos:m.start()]))
        out.append(f"(?P<{m.group(1)}>[A-Za-z0-9_-]+?)")
        pos = m.end()
    out.append(re.escape(pattern[pos:]))
    return re.compile("".join(out))


def load_topic_map(path: str | Path) -> TopicMap:
    """Parse MAP.yaml (module docstring); ValueError naming the file, the field and the value."""
    from ruamel.yaml import YAML

    try:
        doc = YAML(typ="safe", pure=True).load(Path(path).read_text(encoding="utf-8"))
    except Exception as exc:  # ruamel's errors have no common base worth naming
        raise ValueError(f"{path}: not YAML ({type(exc).__name__}: {exc})") from None
    try:
        return parse_topic_map(doc)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def parse_topic_map(doc: Any) -> TopicMap:
    """A topic map from its parsed YAML document."""
    if not isinstance(doc, dict):
        raise ValueError("a topic map is a mapping with `topics:`")
    unknown = set(doc) - {"distro", "reference_robot", "uwb_nodes", "topics"}
    if unknown:
        raise ValueError(f"unknown top-level keys {sorted(unknown)}")
    distro = doc.get("distro")
    if distro is not None and distro not in DISTROS:
        raise ValueError(f"distro {distro!r} is not one of {', '.join(DISTROS)}")
    topics = doc.get("topics")
    if not isinstance(topics, list) or not topics:
        raise ValueError("`topics:` must be a non-empty list of rules")
    rules = tuple(_rule(i, r) for i, r in enumerate(topics))
    nodes = {str(k): _node(str(k), v) for k, v in (doc.get("uwb_nodes") or {}).items()}
    for i, rule in enumerate(rules):
        if rule.kind == "uwb_range" and not nodes:
            raise ValueError(f"topics[{i}] is a uwb_range but the map has no uwb_nodes")
    ref = doc.get("reference_robot")
    return TopicMap(rules, nodes, distro, None if ref is None else str(ref))


def _rule(i: int, r: Any) -> TopicRule:
    where = f"topics[{i}]"
    if not isinstance(r, dict) or "topic" not in r or "kind" not in r:
        raise ValueError(f"{where}: a rule is a mapping with `topic` and `kind`")
    unknown = set(r) - {"topic", "kind", "robot", "nodes", "sigma_m", "density", "max_gap_s", "stamp", "clock_offset_s",
                       "heading"}
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}")
    kind, topic = str(r["kind"]), str(r["topic"])
    if kind not in KINDS:
        raise ValueError(f"{where}.kind: {kind!r} is not one of {', '.join(KINDS)}")
    if not topic.startswith("/"):
        raise ValueError(f"{where}.topic: {topic!r} must start with /")
    names = set(_PLACEHOLDER.findall(topic))
    robot = None if r.get("robot") is None else str(r["robot"])
    if kind in ("odometry", "truth", "measurement") and robot is None:
        raise ValueError(f"{where}.robot: a {kind} rule names its robot")
    nodes = tuple(str(n) for n in r.get("nodes", ("{a}", "{b}")))
    templates = [("robot", robot)] + ([("nodes", n) for n in nodes] if kind == "uwb_range" else [])
    for label, template in templates:
        missing = set(_PLACEHOLDER.findall(template or "")) - names
        if missing:
            raise ValueError(f"{where}.{label}: {template!r} uses {sorted(missing)}, not in the topic pattern")
    if len(nodes) != 2:
        raise ValueError(f"{where}.nodes: two UWB nodes, not {list(nodes)}")
    sigma = _positive(where, "sigma_m", r.get("sigma_m"))
    if kind == "uwb_range" and sigma is None:
        raise ValueError(f"{where}.sigma_m: a uwb_range rule gives the range sigma [m] (Range carries none)")
    density = r.get("density")
    if density is not None:
        if not isinstance(density, list) or len(density) != 3:
            raise ValueError(f"{where}.density: three densities [m/sqrt(s), m/sqrt(s), rad/sqrt(s)], not {density!r}")
        density = tuple(_positive(where, "density", d) for d in density)
    stamp = str(r.get("stamp", "header"))
    if stamp not in STAMPS:
        raise ValueError(f"{where}.stamp: {stamp!r} is not one of {', '.join(STAMPS)}")
    heading = str(r.get("heading", "pose"))
    if heading not in HEADINGS:
        raise ValueError(f"{where}.heading: {heading!r} is not one of {', '.join(HEADINGS)}")
    if heading != "pose" and kind != "odometry":
        raise ValueError(f"{where}.heading: only for an odometry rule, not a {kind}")
    offset = r.get("clock_offset_s", 0)
    if isinstance(offset, bool) or not isinstance(offset, (int, float)):
        raise ValueError(f"{where}.clock_offset_s: a number of seconds, not {offset!r}")
    return TopicRule(topic, kind, robot, nodes, sigma, density, _positive(where, "max_gap_s", r.get("max_gap_s")),
                     stamp, round(offset * 1e9), heading)


def _node(name: str, v: Any) -> UwbNode:
    where = f"uwb_nodes[{name}]"
    if not isinstance(v, dict) or ("robot" in v) == ("position" in v):
        raise ValueError(f"{where}: give exactly one of `robot` or `position`")
    if "robot" in v:
        return UwbNode(robot=str(v["robot"]))
    pos = v["position"]
    if not isinstance(pos, list) or len(pos) != 2 or not all(isinstance(p, (int, float)) for p in pos):
        raise ValueError(f"{where}.position: [x, y] in metres, not {pos!r}")
    return UwbNode(position=(float(pos[0]), float(pos[1])), sigma_m=_positive(where, "sigma_m", v.get("sigma_m", 0.01)))


def _positive(where: str, name: str, v: Any) -> float | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
        raise ValueError(f"{where}.{name}: a positive number, not {v!r}")
    return float(v)
