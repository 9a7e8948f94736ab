"""The wire layout of rmw_zenoh_cpp (ROS 2 Jazzy, 0.2.4 and later): data keys, liveliness
tokens, QoS strings and the attachment every sample carries.

Read from rmw_zenoh_cpp's jazzy branch (``liveliness_utils.cpp``, ``qos.cpp``,
``attachment_helpers.cpp``, ``rmw_publisher_data.cpp``) and checked against tokens and
samples captured from Jazzy's demo nodes (rmw_zenoh_cpp 0.2.13):

* data key: ``<domain>/<topic without leading slash>/<pkg>::msg::dds_::<Type>_/RIHS01_<hex>``
* token:    ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS|SS|SC>/<enclave>/
  <namespace>/<node>[/<topic>/<dds type>/<type hash>/<qos>]``, every ``/`` inside a
  part replaced by ``%`` (the empty namespace ``/`` is ``%``)
* qos:      ``<rel>:<dur>:<hist>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<s>,<ns>``
  with every value equal to rmw_zenoh's default left empty (defaults: reliable, volatile
  since 0.2.3, keep-last 42, infinite durations, automatic liveliness)
* attachment: zenoh-ext serialization of ``(int64 sequence number, int64 source timestamp
  in ns, 16 bytes of publisher GID)``, the GID being XXH3-128 of the publisher's token;
  0.2.0-0.2.3 put a string label before each field and are not supported.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import zenoh
from zenoh.ext import Int64, ZDeserializeError, z_deserialize, z_serialize

from . import xxh3

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT = "NN", "MP", "MS", "SS", "SC"
ENTITY_KINDS = (NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT)
GID_SIZE = 16

# rmw enum values (rmw/types.h)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
AUTOMATIC = 1

_ROS_TYPE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/(msg|srv)/([A-Z][A-Za-z0-9]*)$")
_NAME_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_HASH = re.compile(r"^RIHS01_[0-9a-f]{64}$")


class RmwZenohError(ValueError):
    """A name, token or attachment that does not fit rmw_zenoh's layout."""


@dataclass(frozen=True)
class Qos:
    """The QoS of one endpoint, in rmw's enum values (durations stay at their defaults)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10

    def keyexpr(self) -> str:
        """The QoS part of a liveliness token, as rmw_zenoh_cpp's ``qos_to_keyexpr`` writes it."""
        rel = "" if self.reliability == RELIABLE else str(self.reliability)
        dur = "" if self.durability == VOLATILE else str(self.durability)
        hist = "" if self.history == KEEP_LAST else str(self.history)
        depth = "" if self.depth == 42 else str(self.depth)
        # deadline, lifespan and liveliness lease at their defaults: empty parts
        return f"{rel}:{dur}:{hist},{depth}:,:,:,,"

    @classmethod
    def parse(cls, text: str) -> Qos:
        """Read a token's QoS part back (durations must be the defaults)."""
        parts = text.split(":")
        if len(parts) != 6:
            raise RmwZenohError(f"qos {text!r} must have 6 ':'-separated parts")
        hist = parts[2].split(",")
        if len(hist) != 2 or parts[3:] != [",", ",", ",,"]:
            raise RmwZenohError(f"qos {text!r}: history or durations malformed")
        try:
            return cls(int(parts[0] or RELIABLE), int(parts[1] or VOLATILE),
                       int(hist[0] or KEEP_LAST), int(hist[1] or 42))
        except ValueError:
            raise RmwZenohError(f"qos {text!r} has a non-numeric value") from None


# tf2_ros's TransformBroadcaster, rclcpp's default and the sensor-data profile
TF_QOS = Qos(depth=100)
DEFAULT_QOS = Qos(depth=10)
SENSOR_QOS = Qos(reliability=BEST_EFFORT, depth=5)


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/JointState`` -> ``sensor_msgs::msg::dds_::JointState_``."""
    m = _ROS_TYPE.match(ros_type)
    if not m:
        raise RmwZenohError(f"ROS type {ros_type!r} must look like pkg/msg/Type")
    return f"{m[1]}::{m[2]}::dds_::{m[3]}_"


def check_type_hash(type_hash: str) -> str:
    """Return ``type_hash`` if it is a REP-2011 ``RIHS01_<64 hex>`` string."""
    if not isinstance(type_hash, str) or not _HASH.match(type_hash):
        raise RmwZenohError(f"type hash {type_hash!r} must be RIHS01_ and 64 lowercase hex digits")
    return type_hash


def resolve_topic(namespace: str, name: str) -> str:
    """The fully qualified topic name of ``name`` (relative or absolute) in ``namespace``."""
    ns = check_namespace(namespace)
    full = name if name.startswith("/") else ("/" if ns == "/" else ns + "/") + name
    tokens = full[1:].split("/")
    if not all(_NAME_TOKEN.match(t) for t in tokens):
        raise RmwZenohError(f"topic {full!r}: each part must match [A-Za-z_][A-Za-z0-9_]*")
    return full


def check_namespace(namespace: str) -> str:
    """Return a ROS namespace (``/`` or ``/a/b``) or raise."""
    if namespace == "/":
        return namespace
    parts = namespace.split("/")
    if parts[0] != "" or not all(_NAME_TOKEN.match(p) for p in parts[1:]):
        raise RmwZenohError(f"namespace {namespace!r} must be '/' or like '/a/b'")
    return namespace


def check_node_name(name: str) -> str:
    """Return a legal ROS node name or raise."""
    if not _NAME_TOKEN.match(name):
        raise RmwZenohError(f"node name {name!r} must match [A-Za-z_][A-Za-z0-9_]*")
    return name


def topic_key(domain: int, topic: str, ros_type: str, type_hash: str) -> str:
    """The Zenoh key rmw_zenoh publishes ``topic`` (fully qualified) of ``ros_type`` on."""
    if not topic.startswith("/"):
        raise RmwZenohError(f"topic {topic!r} must be fully qualified (start with '/')")
    name = topic.strip("/")
    return f"{int(domain)}/{name}/{dds_type_name(ros_type)}/{check_type_hash(type_hash)}"


def mangle(name: str) -> str:
    """A name as one key chunk: rmw_zenoh replaces every ``/`` with ``%``."""
    return name.replace("/", "%")


@dataclass(frozen=True)
class Node:
    """A ROS node as rmw_zenoh announces it: domain, session id, node id, namespace, name."""

    domain: int
    zid: str
    node_id: int
    namespace: str = "/"
    name: str = "realissim"
    enclave: str = "/"

    def _prefix(self, entity_id: int, kind: str) -> str:
        return "/".join([ADMIN_SPACE, str(int(self.domain)), self.zid, str(self.node_id),
                         str(entity_id), kind, mangle(self.enclave), mangle(self.namespace),
                         self.name])

    def token(self) -> str:
        """The node's own liveliness token (entity id = node id)."""
        return self._prefix(self.node_id, NODE)

    def publisher_token(self, entity_id: int, topic: str, ros_type: str, type_hash: str,
                        qos: Qos) -> str:
        """The liveliness token of a publisher of this node."""
        return "/".join([self._prefix(entity_id, PUBLISHER), mangle(topic), dds_type_name(ros_type),
                         check_type_hash(type_hash), qos.keyexpr()])


def gid_of(token: str) -> bytes:
    """The 16-byte GID rmw_zenoh gives the entity of ``token`` (XXH3-128 of the token)."""
    return xxh3.gid(token)


def encode_attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    """The attachment of one sample: sequence number, source time (ns), publisher GID."""
    if len(gid) != GID_SIZE:
        raise RmwZenohError(f"gid must be {GID_SIZE} bytes, got {len(gid)}")
    return z_serialize((Int64(seq), Int64(stamp_ns), bytes(gid))).to_bytes()


def decode_attachment(data: bytes) -> tuple[int, int, bytes]:
    """``(sequence number, source timestamp ns, gid)`` of an attachment, or raise."""
    try:
        seq, stamp, gid = z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(bytes(data)))
    except ZDeserializeError:
        raise RmwZenohError(f"attachment of {len(data)} bytes does not decode") from None
    if len(gid) != GID_SIZE or encode_attachment(seq, stamp, gid) != bytes(data):
        raise RmwZenohError("attachment has a wrong gid length or trailing bytes")
    return int(seq), int(stamp), gid


@dataclass(frozen=True)
class Token:
    """The parts of a liveliness token (topic fields empty for a node)."""

    domain: int
    zid: str
    node_id: str
    entity_id: str
    kind: str
    enclave: str
    namespace: str
    node: str
    topic: str = ""
    dds_type: str = ""
    type_hash: str = ""
    qos: Qos | None = None


def parse_token(key: str) -> Token:
    """Split a liveliness token the way rmw_zenoh_cpp's ``Entity::make`` does, or raise."""
    parts = str(key).split("/")
    if len(parts) not in (9, 13) or parts[0] != ADMIN_SPACE or not all(parts):
        raise RmwZenohError(f"token {key!r} is not @ros2_lv/ with 9 or 13 non-empty parts")
    if parts[5] not in ENTITY_KINDS or (parts[5] == NODE) != (len(parts) == 9):
        raise RmwZenohError(f"token {key!r}: entity {parts[5]!r} does not fit {len(parts)} parts")
    if not parts[1].isdigit():
        raise RmwZenohError(f"token {key!r}: domain {parts[1]!r} is not a number")
    demangled = [p.replace("%", "/") for p in parts]
    topic = {}
    if len(parts) == 13:
        topic = {"topic": demangled[9], "dds_type": demangled[10], "type_hash": demangled[11],
                 "qos": Qos.parse(parts[12])}
    return Token(int(parts[1]), parts[2], parts[3], parts[4], parts[5], demangled[6],
                 demangled[7], demangled[8], **topic)
