"""ROS 2 over zenoh with no ROS install: rmw_zenoh_cpp's wire format on a plain zenoh session.

What goes on the wire (ros2/rmw_zenoh ``docs/design.md`` at commit 2feea92; aimed at rmw_zenoh_cpp as released
for ROS 2 Jazzy and later, whose type hashes these are; not run against a ROS 2 install here):

- data key ``<domain>/<fully qualified topic, no leading '/'>/<DDS type>/<type hash>``, e.g.
  ``0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c74...``; the hash is RIHS01 (REP 2011), computed by
  rosbags from the type description;
- payload: the CDR message with its 4-byte encapsulation header (rosbags' ``serialize_cdr``);
- attachment: int64 sequence number, int64 source time (ns since the epoch), both little endian, then the
  publisher GID as one length byte (16) and 16 bytes;
- liveliness tokens make geomdet show up in ``ros2 node list`` / ``ros2 topic list``:
  ``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>`` and
  ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/MP|MS/<enclave>/<namespace>/<node>/<topic>/<DDS type>/<hash>/<qos>``
  with each '/' of a name written '%' and QoS in rmw_zenoh's compact form (``::,10:,:,:,,`` = reliable, volatile,
  keep last 10).

Subscriptions match any type hash (Humble's rmw_zenoh sends ``TypeHashNotSupported``); a hash unlike ours is
counted and reported once, and the message is still decoded with our definition.
"""
from __future__ import annotations

import itertools
import logging
import os
import struct
import threading
import time
import uuid
from dataclasses import dataclass

import zenoh

log = logging.getLogger("geomdet.io.ros2")

ADMIN_SPACE = "@ros2_lv"
QOS_RELIABLE_10 = "::,10:,:,:,,"  # rmw_zenoh_cpp's qos_to_keyexpr: defaults left empty, depth 10


class Ros2Error(ValueError):
    """A ROS 2 name, type or message that cannot be used."""


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/Image`` -> ``sensor_msgs::msg::dds_::Image_`` (the name DDS and rmw_zenoh use)."""
    parts = ros_type.split("/")
    if len(parts) != 3 or not all(parts):
        raise Ros2Error(f"ROS type must look like pkg/msg/Name, got {ros_type!r}")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def qualified(topic: str, namespace: str = "/") -> str:
    """Fully qualified topic name: relative names go under ``namespace``; no trailing '/'."""
    if not topic or "//" in topic or topic.endswith("/") and topic != "/":
        raise Ros2Error(f"invalid ROS topic name {topic!r}")
    if topic.startswith("/"):
        return topic
    return f"{namespace.rstrip('/')}/{topic}"


def topic_key(domain: int, topic: str, ros_type: str, type_hash: str) -> str:
    """rmw_zenoh's data key of a topic."""
    return f"{int(domain)}/{qualified(topic).strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


def mangle(name: str) -> str:
    """A name inside a liveliness token: '/' -> '%'; empty -> '%'."""
    return name.replace("/", "%") if name and name != "/" else "%"


@dataclass(frozen=True)
class Attachment:
    """The per-sample attachment rmw_zenoh writes and requires: sequence number, source time (ns), GID."""

    sequence: int
    stamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        return struct.pack("<qqB", self.sequence, self.stamp_ns, len(self.gid)) + self.gid

    @classmethod
    def decode(cls, data: bytes) -> "Attachment":
        if len(data) < 17 or len(data) < 17 + data[16]:
            raise Ros2Error(f"rmw_zenoh attachment must hold 8 + 8 + 1 + GID bytes, got {len(data)}")
        seq, stamp = struct.unpack_from("<qq", data)
        return cls(seq, stamp, bytes(data[17:17 + data[16]]))


def default_domain() -> int:
    """ROS_DOMAIN_ID from the environment (0 when unset)."""
    value = os.environ.get("ROS_DOMAIN_ID", "0") or "0"
    try:
        return int(value)
    except ValueError:
        raise Ros2Error(f"ROS_DOMAIN_ID must be an integer, got {value!r}") from None


class Publisher:
    """A ROS 2 publisher: a zenoh publisher on the topic key plus its MP liveliness token."""

    def __init__(self, node: "Node", topic: str, ros_type: str, qos: str = QOS_RELIABLE_10):
        self.node, self.ros_type = node, ros_type
        self.topic = qualified(topic, node.namespace)
        self.type_hash = node.typestore.hash_rihs01(ros_type)
        self.key = topic_key(node.domain, self.topic, ros_type, self.type_hash)
        self.gid = uuid.uuid4().bytes
        self._seq = itertools.count(1)
        self._pub = node.session.declare_publisher(self.key)
        self._token = node.declare_token("MP", self.topic, ros_type, self.type_hash, qos)

    def publish(self, msg) -> None:
        """Serialize ``msg`` (a rosbags message of this type) to CDR and put it with the attachment."""
        data = self.node.typestore.serialize_cdr(msg, self.ros_type)
        att = Attachment(next(self._seq), time.time_ns(), self.gid).encode()
        self._pub.put(bytes(data), attachment=att)

    def close(self) -> None:
        for e in (self._token, self._pub):
            try:
                e.undeclare()
            except zenoh.ZError as err:
                log.debug("undeclare: %s", err)


class Subscription:
    """A ROS 2 subscription: a zenoh subscriber on the topic key (any type hash) plus its MS token.
    ``callback(msg, attachment | None)`` runs on zenoh's thread; undecodable samples are counted in ``rejected``."""

    def __init__(self, node: "Node", topic: str, ros_type: str, callback, qos: str = QOS_RELIABLE_10):
        self.node, self.ros_type, self.callback = node, ros_type, callback
        self.topic = qualified(topic, node.namespace)
        self.type_hash = node.typestore.hash_rihs01(ros_type)
        self.key = topic_key(node.domain, self.topic, ros_type, "*")
        self.received = self.rejected = self.foreign_hash = 0
        self._sub = node.session.declare_subscriber(self.key, self._on_sample)
        self._token = node.declare_token("MS", self.topic, ros_type, self.type_hash, qos)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.received += 1
        their_hash = str(sample.key_expr).rsplit("/", 1)[-1]
        if their_hash != self.type_hash:
            self.foreign_hash += 1
            if self.foreign_hash == 1:
                log.warning("%s: publisher's type hash %s differs from ours (%s); decoding with our %s definition",
                            self.topic, their_hash, self.type_hash, self.ros_type)
        try:
            msg = self.node.typestore.deserialize_cdr(sample.payload.to_bytes(), self.ros_type)
            att = Attachment.decode(sample.attachment.to_bytes()) if sample.attachment is not None else None
        except Exception as e:  # rosbags raises several error types for malformed CDR
            self.rejected += 1
            if self.rejected == 1 or self.rejected % 100 == 0:
                log.warning("%s: rejected %d samples; last: %s", self.topic, self.rejected, e)
            return
        try:
            self.callback(msg, att)
        except Exception:  # a bug in the callback must not kill zenoh's thread
            log.exception("%s: callback failed", self.topic)

    def close(self) -> None:
        for e in (self._token, self._sub):
            try:
                e.undeclare()
            except zenoh.ZError as err:
                log.debug("undeclare: %s", err)


class Node:
    """A ROS 2 node on an open zenoh session: its NN liveliness token, publishers and subscriptions.

    typestore: rosbags typestore holding every type used (geomdet.io.ros2_messages.typestore()).
    """

    def __init__(self, session: zenoh.Session, typestore, name: str = "geomdet", namespace: str = "/",
                 domain: int = 0, node_id: int = 0):
        if not name or "/" in name:
            raise Ros2Error(f"node name must be a non-empty name without '/', got {name!r}")
        if not namespace.startswith("/"):
            raise Ros2Error(f"namespace must start with '/', got {namespace!r}")
        if not 0 <= int(domain) <= 232:
            raise Ros2Error(f"ROS domain id must be in 0..232, got {domain}")
        self.session, self.typestore = session, typestore
        self.name, self.namespace, self.domain = name, namespace, int(domain)
        self.zid = str(session.zid())
        self.node_id = node_id
        self._ids = itertools.count(node_id + 10)
        self._lock = threading.Lock()
        self._entities: list = []
        self._node_token = session.liveliness().declare_token(
            f"{ADMIN_SPACE}/{self.domain}/{self.zid}/{node_id}/{node_id}/NN/%/{mangle(namespace)}/{name}")

    def declare_token(self, kind: str, topic: str, ros_type: str, type_hash: str, qos: str):
        with self._lock:
            eid = next(self._ids)
        return self.session.liveliness().declare_token(
            f"{ADMIN_SPACE}/{self.domain}/{self.zid}/{self.node_id}/{eid}/{kind}/%/{mangle(self.namespace)}/"
            f"{self.name}/{mangle(topic)}/{dds_type_name(ros_type)}/{type_hash}/{qos}")

    def create_publisher(self, topic: str, ros_type: str) -> Publisher:
        p = Publisher(self, topic, ros_type)
        self._entities.append(p)
        return p

    def create_subscription(self, topic: str, ros_type: str, callback) -> Subscription:
        s = Subscription(self, topic, ros_type, callback)
        self._entities.append(s)
        return s

    def close(self) -> None:
        """Withdraw every token and key expression of this node."""
        for e in reversed(self._entities):
            e.close()
        self._entities.clear()
        try:
            self._node_token.undeclare()
        except zenoh.ZError as err:
            log.debug("undeclare: %s", err)
