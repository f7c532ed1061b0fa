"""The rmw_zenoh wire format (ROS 2's Zenoh middleware, `RMW_IMPLEMENTATION=rmw_zenoh_cpp`), as pure
functions over frozen values, so fleetloc talks to ROS 2 nodes from plain zenoh-python.

What rmw_zenoh puts on the wire (its docs/design.md, liveliness_utils.cpp, qos.cpp):

- **data key** `<domain_id>/<fully qualified topic, leading and trailing / stripped>/<DDS type
  name>/<type hash>`, e.g. `0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...`; the hash
  is REP-2016's RIHS01 from Iron on, the literal `TypeHashNotSupported` on Humble;
- **payload**: CDR with its 4-byte encapsulation header (rosbags' serialize_cdr, never by hand);
- **attachment** of every sample, which rmw_zenoh subscribers require: zenoh-serialized int64
  sequence number, int64 source timestamp [ns since the Unix epoch], the publisher GID as a byte
  slice (1-byte length 16, then 16 bytes): 33 bytes, integers little-endian;
- **liveliness tokens** (discovery, what `ros2 topic list` and RViz2 read):
  `@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>` for a node and
  `@ros2_lv/<domain>/<zid>/<nid>/<eid>/<MP|MS>/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>`
  for its publishers and subscriptions, every name with `/` mangled to `%` (an unset namespace or
  enclave is `/`, so `%`), QoS in rmw_zenoh's compact form (`qos_keyexpr`).

rmw_zenoh derives a GID from an XXH3-128 hash of the entity's liveliness key; fleetloc only needs
its GIDs unique per publisher (subscribers compare them, never recompute them), so `entity_gid`
takes 16 bytes of BLAKE2b of the same key instead of adding an xxhash dependency.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass

from fleetloc.transports.ros2.interfaces import dds_type_name, ros_type_name

#: the liveliness admin space (a Zenoh hermetic namespace: `**` never matches it)
ADMIN_SPACE = "@ros2_lv"
#: the hash segment Humble's rmw_zenoh writes (its interfaces have no type hashes)
NO_TYPE_HASH = "TypeHashNotSupported"
#: entity kinds in liveliness tokens
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
#: the GID's storage size in rmw (RMW_GID_STORAGE_SIZE)
GID_SIZE = 16
#: <q seq><q source timestamp><B gid length><16s gid>: zenoh-ext's serialization of
#: (int64, int64, bytes): fixed-width little-endian integers, a slice as LEB128 length + bytes
_ATTACHMENT = struct.Struct(f"<qqB{GID_SIZE}s")
ATTACHMENT_SIZE = _ATTACHMENT.size  # 33

#: the largest ROS_DOMAIN_ID ROS 2 accepts
MAX_DOMAIN_ID = 232


@dataclass(frozen=True)
class TopicKey:
    """One topic's data key: domain, fully qualified topic (`/robot1/odom`), ROS type
    (`nav_msgs/msg/Odometry`) and type hash (`RIHS01_<hex>` or NO_TYPE_HASH)."""

    domain: int
    topic: str
    msgtype: str
    type_hash: str

    @property
    def keyexpr(self) -> str:
        return f"{self.domain}/{self.topic.strip('/')}/{dds_type_name(self.msgtype)}/{self.type_hash}"


def topic_key(domain: int, topic: str, msgtype: str, type_hash: str) -> TopicKey:
    """A validated TopicKey; ValueError names what is wrong."""
    _check_domain(domain)
    if not topic.strip("/") or "//" in topic or any(c in topic for c in "*$?#"):
        raise ValueError(f"not a ROS topic name: {topic!r}")
    dds_type_name(msgtype)  # validates the form
    if not type_hash or "/" in type_hash:
        raise ValueError(f"not a type hash: {type_hash!r}")
    return TopicKey(domain, "/" + topic.strip("/"), msgtype, type_hash)


def parse_topic_key(keyexpr: str) -> TopicKey:
    """A data key back to (domain, topic, type, hash): the first chunk is the domain, the last two
    the DDS type name and the hash, everything between the topic (which may hold `/`). ValueError
    for a key that is not of that form."""
    parts = keyexpr.split("/")
    if len(parts) < 4 or not all(parts):
        raise ValueError(f"not an rmw_zenoh data key (<domain>/<topic>/<type>/<hash>): {keyexpr!r}")
    try:
        domain = int(parts[0])
    except ValueError:
        raise ValueError(f"rmw_zenoh key {keyexpr!r}: domain {parts[0]!r} is not an integer") from None
    return topic_key(domain, "/" + "/".join(parts[1:-2]), ros_type_name(parts[-2]), parts[-1])


def topic_subscription(domain: int, topic: str, msgtype: str) -> str:
    """The key expression that matches a topic's samples under any type hash (the subscriber then
    checks the hash it got, to refuse a mismatched definition with a reason instead of never
    matching it)."""
    _check_domain(domain)
    return f"{domain}/{topic.strip('/')}/{dds_type_name(msgtype)}/*"


@dataclass(frozen=True)
class Attachment:
    """What rides with every rmw_zenoh sample: the publisher's sequence number (counts from 1),
    the source timestamp [ns since the Unix epoch] and the publisher's 16-byte GID."""

    seq: int
    source_timestamp_ns: int
    gid: bytes

    def __post_init__(self) -> None:
        if len(self.gid) != GID_SIZE:
            raise ValueError(f"a GID has {GID_SIZE} bytes, not {len(self.gid)}")
        for name in ("seq", "source_timestamp_ns"):
            v = getattr(self, name)
            if not -(2**63) <= v < 2**63:
                raise ValueError(f"{name} {v} is out of int64")

    def encode(self) -> bytes:
        """The 33 attachment bytes."""
        return _ATTACHMENT.pack(self.seq, self.source_timestamp_ns, GID_SIZE, self.gid)


def decode_attachment(raw: bytes | bytearray | memoryview | None) -> Attachment:
    """The 33 bytes back; ValueError for a missing attachment, a wrong size or GID length."""
    if raw is None:
        raise ValueError("no attachment (rmw_zenoh publishers always send one)")
    raw = bytes(raw)
    if len(raw) != ATTACHMENT_SIZE:
        raise ValueError(f"attachment has {len(raw)} bytes, expected {ATTACHMENT_SIZE}")
    seq, stamp, n, gid = _ATTACHMENT.unpack(raw)
    if n != GID_SIZE:
        raise ValueError(f"attachment GID length {n}, expected {GID_SIZE}")
    return Attachment(seq, stamp, gid)


@dataclass(frozen=True)
class QoS:
    """The QoS a liveliness token announces, with rmw_zenoh's defaults (qos.cpp): RELIABLE (1),
    VOLATILE (2), KEEP_LAST (1) depth 42, infinite deadline, lifespan and lease, AUTOMATIC."""

    reliability: int = 1
    durability: int = 2
    history: int = 1
    depth: int = 42

    def keyexpr(self) -> str:
        """rmw_zenoh's `qos_to_keyexpr`: each field only where it differs from the default;
        `<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:
        <liveliness>,<lease s>,<lease ns>` (the last three groups always default here)."""
        d = QoS()

        def v(name: str) -> str:
            x = getattr(self, name)
            return "" if x == getattr(d, name) else str(x)

        return f"{v('reliability')}:{v('durability')}:{v('history')},{v('depth')}:,:,:,,"


def mangle(name: str) -> str:
    """`/` -> `%` (a liveliness key chunk cannot hold `/`; an empty or root name becomes `%`)."""
    return (name or "/").replace("/", "%")


def demangle(chunk: str) -> str:
    return chunk.replace("%", "/")


@dataclass(frozen=True)
class Node:
    """A ROS 2 node as rmw_zenoh announces it: domain, the Zenoh session id (hex), the node's id in
    its context, namespace (`/` or `/robot1`), name and SROS enclave."""

    domain: int
    zid: str
    nid: int
    namespace: str
    name: str
    enclave: str = "/"

    def __post_init__(self) -> None:
        _check_domain(self.domain)
        if not self.zid or "/" in self.zid or not self.name or "/" in self.name:
            raise ValueError(f"bad node zid {self.zid!r} or name {self.name!r}")
        if not self.namespace.startswith("/"):
            raise ValueError(f"a namespace starts with '/': {self.namespace!r}")

    def _prefix(self, eid: int, kind: str) -> str:
        return (f"{ADMIN_SPACE}/{self.domain}/{self.zid}/{self.nid}/{eid}/{kind}/{mangle(self.enclave)}/"
                f"{mangle(self.namespace)}/{self.name}")

    def token(self) -> str:
        """The node's liveliness key (entity id = its node id, as rmw_zenoh writes it)."""
        return self._prefix(self.nid, NODE)

    def endpoint_token(self, eid: int, kind: str, key: TopicKey, qos: QoS = QoS()) -> str:
        """A publisher's (PUBLISHER) or subscription's (SUBSCRIPTION) liveliness key; `eid` unique
        within the node."""
        if kind not in (PUBLISHER, SUBSCRIPTION):
            raise ValueError(f"endpoint kind is {PUBLISHER} or {SUBSCRIPTION}, not {kind!r}")
        if key.domain != self.domain:
            raise ValueError(f"topic domain {key.domain} is not the node's {self.domain}")
        return (f"{self._prefix(eid, kind)}/{mangle(key.topic)}/{mangle(dds_type_name(key.msgtype))}/"
                f"{mangle(key.type_hash)}/{qos.keyexpr()}")


@dataclass(frozen=True)
class Token:
    """A parsed liveliness key: the node, the entity id and kind, and for an endpoint its topic
    key and QoS chunk (None for a node)."""

    node: Node
    eid: int
    kind: str
    topic: TopicKey | None = None
    qos: str | None = None


def parse_token(keyexpr: str) -> Token:
    """A liveliness key back into its parts; ValueError for anything else."""
    p = keyexpr.split("/")
    if len(p) not in (9, 13) or p[0] != ADMIN_SPACE:
        raise ValueError(f"not an rmw_zenoh liveliness key: {keyexpr!r}")
    try:
        domain, nid, eid = int(p[1]), int(p[3]), int(p[4])
    except ValueError:
        raise ValueError(f"liveliness key {keyexpr!r}: domain, node and entity ids must be integers") from None
    node = Node(domain, p[2], nid, demangle(p[7]), p[8], demangle(p[6]))
    kind = p[5]
    if len(p) == 9:
        if kind != NODE:
            raise ValueError(f"liveliness key {keyexpr!r}: a key without a topic is a node (NN), not {kind}")
        return Token(node, eid, kind)
    if kind not in (PUBLISHER, SUBSCRIPTION, "SS", "SC"):
        raise ValueError(f"liveliness key {keyexpr!r}: unknown entity kind {kind!r}")
    return Token(node, eid, kind, topic_key(domain, demangle(p[9]), ros_type_name(demangle(p[10])), demangle(p[11])),
                 p[12])


def entity_gid(liveliness_key: str) -> bytes:
    """A 16-byte GID derived from an entity's liveliness key (unique per entity, stable across
    restarts of the same entity)."""
    return hashlib.blake2b(liveliness_key.encode(), digest_size=GID_SIZE).digest()


def _check_domain(domain: int) -> None:
    if isinstance(domain, bool) or not isinstance(domain, int) or not 0 <= domain <= MAX_DOMAIN_ID:
        raise ValueError(f"ROS_DOMAIN_ID must be an integer in [0, {MAX_DOMAIN_ID}], not {domain!r}")
