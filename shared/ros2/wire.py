"""rmw_zenoh's wire format (ROS 2 Kilted, and Jazzy from rmw_zenoh 0.2.5: Jazzy's 0.2.3 and older
serialized the attachment differently, a wire-breaking change rmw_zenoh made in 0.2.4).

What a ROS 2 machine running rmw_zenoh expects to see on a Zenoh router, so that the pipeline's
streams appear to it as topics and its operator services as ROS services:

- a topic's data key: ``<domain>/<topic, no leading '/'>/<dds type>/<type hash>``, e.g.
  ``0/sim/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13e...``; a service's
  queryable key is built the same way from the service's name and type;
- discovery is liveliness tokens, one per entity (the node, each publisher, each service server):
  ``@ros2_lv/<domain>/<session zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node>``
  and, for all but a node, ``/<topic>/<dds type>/<type hash>/<qos>``; '/' inside a field
  becomes '%', and an empty field (the root namespace, the default enclave) is '%';
- the QoS field: ``reliability:durability:history,depth:deadline_s,deadline_ns:lifespan_s,
  lifespan_ns:liveliness,lease_s,lease_ns`` with every value equal to rmw_zenoh's default
  (reliable, volatile, keep last 42, infinite durations, automatic liveliness) left empty: a
  ROS 2 publisher's default QoS reads ``::,10:,:,:,,``;
- the payload is CDR (encapsulation header 00 01 00 00, little endian); every put, query and
  reply carries a 33-byte attachment: the sequence number (int64 LE, from 1), the source
  timestamp (int64 LE, ns since the epoch) and the 16-byte source GID as Zenoh's serializer
  writes a byte string (its length, 16, in one byte, then the bytes).

The GID: rmw_zenoh hashes the entity's token into 16 bytes (XXH3-128); a peer only passes it on
(``rmw_take_with_info``'s publisher GID) and compares GIDs for equality, so any 16 bytes unique to
the entity serve. We hash the token with BLAKE2b (the standard library's), which keeps it stable
for one token and unique across entities.
"""

from __future__ import annotations

import enum
import hashlib
import re
import struct
from dataclasses import dataclass

ADMIN_SPACE = "@ros2_lv"
DISTROS = ("kilted", "jazzy")
GID_SIZE = 16
ATTACHMENT = struct.Struct("<qqB16s")  # sequence number, source timestamp [ns], GID length, GID
CDR_HEADER_LE = b"\x00\x01\x00\x00"  # CDR (XCDR1), little endian, no options
SLASH_REPLACEMENT = "%"
# A ROS 2 name's token: letters, digits, underscores, not starting with a digit (rcl's rules).
NAME_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
MAX_DOMAIN_ID = 232  # ROS 2's limit (DDS' port arithmetic; rmw_zenoh keeps it)


class EntityKind(enum.StrEnum):
    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"
    CLIENT = "SC"


# rmw's enum values (rmw/types.h) as rmw_zenoh writes them into the QoS field.
class Reliability(enum.IntEnum):
    SYSTEM_DEFAULT = 0
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(enum.IntEnum):
    SYSTEM_DEFAULT = 0
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(enum.IntEnum):
    SYSTEM_DEFAULT = 0
    KEEP_LAST = 1
    KEEP_ALL = 2


LIVELINESS_AUTOMATIC = 1


@dataclass(frozen=True)
class Qos:
    """The QoS a token announces (deadline, lifespan and lease infinite, liveliness automatic:
    the only ones rmw_zenoh implements)."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 10  # a ROS 2 publisher's default

    def __post_init__(self) -> None:
        if not 0 <= self.depth < 2**31:
            raise ValueError(f"a QoS depth is a non-negative int32, got {self.depth}")


RMW_ZENOH_DEFAULT_QOS = Qos(depth=42)


def qos_field(qos: Qos) -> str:
    """The token's QoS field: values equal to rmw_zenoh's defaults are left empty."""
    d = RMW_ZENOH_DEFAULT_QOS

    def value(v: int, default: int) -> str:
        return "" if v == default else str(int(v))

    reliability = value(qos.reliability, d.reliability)
    durability = value(qos.durability, d.durability)
    history = f"{value(qos.history, d.history)},{value(qos.depth, d.depth)}"
    # deadline, lifespan (s, ns) and liveliness (kind, lease s, ns): the defaults, left empty
    return f"{reliability}:{durability}:{history}:,:,:,,"


def parse_qos_field(text: str) -> Qos:
    """The inverse of :func:`qos_field`; ValueError if it is not one (as rmw_zenoh rejects it)."""
    parts = text.split(":")
    if len(parts) != 6:
        raise ValueError(f"a QoS field has 6 ':'-separated parts, got {text!r}")
    history = parts[2].split(",")
    if len(history) != 2 or len(parts[3].split(",")) != 2 or len(parts[4].split(",")) != 2:
        raise ValueError(f"history, deadline and lifespan are 'a,b' in {text!r}")
    liveliness = parts[5].split(",")
    if len(liveliness) != 3:
        raise ValueError(f"liveliness is 'kind,s,ns' in {text!r}")
    numbers = [parts[0], parts[1], *history, *parts[3].split(","), *parts[4].split(","), *liveliness]
    if any(n and not n.isdigit() for n in numbers):
        raise ValueError(f"a QoS value is a non-negative integer, got {text!r}")
    d = RMW_ZENOH_DEFAULT_QOS
    try:
        return Qos(
            reliability=Reliability(int(parts[0])) if parts[0] else d.reliability,
            durability=Durability(int(parts[1])) if parts[1] else d.durability,
            history=History(int(history[0])) if history[0] else d.history,
            depth=int(history[1]) if history[1] else d.depth,
        )
    except ValueError as error:
        raise ValueError(f"{text!r}: {error}") from None


def mangle(name: str) -> str:
    """A name as a token's field: '/' -> '%', and '%' for an empty one."""
    return name.replace("/", SLASH_REPLACEMENT) or SLASH_REPLACEMENT


def demangle(field: str) -> str:
    return field.replace(SLASH_REPLACEMENT, "/")


def dds_type(ros_type: str) -> str:
    """``sensor_msgs/msg/Image`` -> ``sensor_msgs::msg::dds_::Image_`` (services: ``srv``)."""
    parts = ros_type.split("/")
    if len(parts) != 3 or parts[1] not in ("msg", "srv") or not all(NAME_TOKEN.fullmatch(p) for p in parts):
        raise ValueError(f"a ROS 2 type is 'package/msg/Name' or 'package/srv/Name', got {ros_type!r}")
    package, kind, name = parts
    return f"{package}::{kind}::dds_::{name}_"


def check_name(name: str, what: str = "a name") -> str:
    """A fully qualified ROS 2 name (``/sim/tactile/image``), or ValueError."""
    tokens = name.split("/")
    if not name.startswith("/") or not all(NAME_TOKEN.fullmatch(t) for t in tokens[1:]) or name == "/":
        raise ValueError(
            f"{what} is '/' and tokens of letters, digits and '_' (not starting with a digit), got {name!r}"
        )
    return name


def resolve(name: str, namespace: str) -> str:
    """A topic or service name as ROS resolves it: absolute names as they are, relative ones under
    the node's namespace."""
    if name.startswith("/"):
        return check_name(name, "a topic")
    return check_name(f"{namespace.rstrip('/')}/{name}", "a topic")


def data_key(domain_id: int, name: str, ros_type: str, type_hash: str) -> str:
    """The data (or service queryable) key of a fully qualified name."""
    check_domain(domain_id)
    return f"{domain_id}/{check_name(name).strip('/')}/{dds_type(ros_type)}/{type_hash}"


def check_domain(domain_id: int) -> int:
    if not 0 <= domain_id <= MAX_DOMAIN_ID:
        raise ValueError(f"a ROS domain id is 0 to {MAX_DOMAIN_ID}, got {domain_id}")
    return domain_id


@dataclass(frozen=True)
class Topic:
    """What a publisher's or service's token names: the fully qualified name, type, hash, QoS."""

    name: str
    ros_type: str
    type_hash: str
    qos: Qos = Qos()


@dataclass(frozen=True)
class Entity:
    """One entity of the ROS graph, as its liveliness token says."""

    domain_id: int
    zid: str
    node_id: int
    entity_id: int
    kind: EntityKind
    namespace: str  # "/sim"; "/" for the root namespace
    node: str
    enclave: str = "/"
    topic: Topic | None = None  # every kind but a node has one

    def token(self) -> str:
        """The liveliness key expression rmw_zenoh declares for this entity."""
        check_domain(self.domain_id)
        ns = "" if self.namespace == "/" else self.namespace
        enclave = "" if self.enclave == "/" else self.enclave
        parts = [
            ADMIN_SPACE,
            str(self.domain_id),
            self.zid,
            str(self.node_id),
            str(self.entity_id),
            self.kind.value,
            mangle(enclave),
            mangle(ns),
            mangle(self.node),
        ]
        if (self.kind is EntityKind.NODE) != (self.topic is None):
            what = "has no" if self.topic else "needs a"
            raise ValueError(f"a {self.kind.name.lower()} token {what} topic")
        if self.topic is not None:
            t = self.topic
            parts += [mangle(t.name), dds_type(t.ros_type), mangle(t.type_hash), qos_field(t.qos)]
        return "/".join(parts)

    def gid(self) -> bytes:
        """The entity's 16-byte GID (see the module docstring)."""
        return hashlib.blake2b(self.token().encode(), digest_size=GID_SIZE).digest()


def parse_token(key: str) -> Entity:
    """An entity from its liveliness token, by rmw_zenoh's rules (at least the node's nine parts,
    none empty, the admin space, a known kind; all thirteen and a valid QoS for a non-node); a
    ValueError says what is wrong."""
    parts = key.split("/")
    if len(parts) < 9 or any(not p for p in parts):
        raise ValueError(f"a token has at least 9 non-empty '/'-separated parts: {key!r}")
    if parts[0] != ADMIN_SPACE:
        raise ValueError(f"a token starts with {ADMIN_SPACE!r}: {key!r}")
    try:
        kind = EntityKind(parts[5])
    except ValueError:
        raise ValueError(f"unknown entity kind {parts[5]!r} in {key!r}") from None
    if not (parts[1].isdigit() and parts[3].isdigit() and parts[4].isdigit()):
        raise ValueError(f"domain, node id and entity id are numbers in {key!r}")
    topic = None
    if kind is EntityKind.NODE:
        if len(parts) != 9:
            raise ValueError(f"a node's token has 9 parts, got {len(parts)}: {key!r}")
    else:
        if len(parts) != 13:
            raise ValueError(f"a {kind.name.lower()}'s token has 13 parts, got {len(parts)}: {key!r}")
        qos = parse_qos_field(parts[12])
        topic = Topic(demangle(parts[9]), _ros_type(parts[10]), demangle(parts[11]), qos)
    namespace = demangle(parts[7])
    enclave = demangle(parts[6])
    return Entity(
        domain_id=check_domain(int(parts[1])),
        zid=parts[2],
        node_id=int(parts[3]),
        entity_id=int(parts[4]),
        kind=kind,
        namespace="/" if namespace == "/" else namespace,
        node=demangle(parts[8]),
        enclave=enclave,
        topic=topic,
    )


def _ros_type(dds: str) -> str:
    """``sensor_msgs::msg::dds_::Image_`` -> ``sensor_msgs/msg/Image``."""
    parts = dds.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_") or parts[1] not in ("msg", "srv"):
        raise ValueError(f"a DDS type name is 'pkg::msg::dds_::Name_', got {dds!r}")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def attachment(sequence: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment of a put, a query or a reply."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID is {GID_SIZE} bytes, got {len(gid)}")
    return ATTACHMENT.pack(sequence, source_timestamp_ns, GID_SIZE, gid)


@dataclass(frozen=True)
class Attachment:
    sequence: int
    source_timestamp_ns: int
    gid: bytes


def parse_attachment(data: bytes) -> Attachment:
    """The inverse of :func:`attachment`; ValueError for anything else (a request without one,
    a truncated one, a GID that is not 16 bytes)."""
    if len(data) != ATTACHMENT.size:
        raise ValueError(f"an rmw_zenoh attachment is {ATTACHMENT.size} bytes, got {len(data)}")
    sequence, stamp, length, gid = ATTACHMENT.unpack(data)
    if length != GID_SIZE:
        raise ValueError(f"the attachment's GID length is {length}, not {GID_SIZE}")
    return Attachment(sequence, stamp, gid)
