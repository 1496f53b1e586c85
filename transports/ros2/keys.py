"""rmw_zenoh's wire conventions: data key expressions, publisher attachments, liveliness tokens.

From rmw_zenoh's design document (``ros2/rmw_zenoh`` ``docs/design.md``) and its
``liveliness_utils`` / ``qos`` sources. Pure Python (no rosbags, no zenoh).

Data key expression (one per topic and type)::

    <domain_id>/<topic without leading/trailing '/'>/<pkg>::msg::dds_::<Type>_/<type hash>
    0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18

Humble builds of rmw_zenoh write the literal ``TypeHashNotSupported`` in place of the hash.

Publisher attachment (every sample), the current form (33 bytes, zenoh-ext's serializer)::

    int64 LE sequence number | int64 LE source timestamp (ns since the epoch) | 0x10 | 16-byte gid

The older labelled form (rmw_zenoh on Zenoh 1.0 before April 2025) is decoded too: three pairs of
a length-prefixed label (``sequence_number``, ``source_timestamp``, ``source_gid``) and its value.

Liveliness tokens (graph tools such as ``ros2 topic list`` read them from ``@ros2_lv/<domain>/**``)::

    @ros2_lv/<domain>/<session id>/<node id>/<node id>/NN/<enclave>/<namespace>/<node name>
    @ros2_lv/<domain>/<session id>/<node id>/<entity id>/MP|MS/<enclave>/<namespace>/<node name>/<topic>/<type>/<hash>/<qos>

with every ``/`` inside a name written ``%`` and an empty enclave / namespace written ``%``.
"""
from __future__ import annotations

import hashlib
import re
import struct
from dataclasses import dataclass

from hit.config_checks import bad, check_fields, checked
from hit.errors import ConfigError, DecodeError

#: what Humble's rmw_zenoh writes in place of a type hash
HASH_NOT_SUPPORTED = "TypeHashNotSupported"
#: the hermetic prefix of ROS 2 graph liveliness tokens
LIVELINESS_PREFIX = "@ros2_lv"
ENTITY_KINDS = ("NN", "MP", "MS", "SS", "SC")
#: bytes of a gid (RMW_GID_STORAGE_SIZE in rmw_zenoh)
GID_SIZE = 16
#: bytes of the current attachment form
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE
_ATTACHMENT = struct.Struct("<qqB16s")
_LABELS = ("sequence_number", "source_timestamp", "source_gid")
_RIHS01 = re.compile(r"^RIHS01_[0-9a-f]{64}$")
_TOPIC = re.compile(r"^/?[A-Za-z_~{][A-Za-z0-9_/{}~]*$")

# rmw QoS enums (rmw/types.h)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2


def dds_type_name(typename: str) -> str:
    """``pkg/msg/Type`` -> ``pkg::msg::dds_::Type_`` (the type name as DDS and rmw_zenoh write it)."""
    parts = typename.split("/")
    if len(parts) != 3 or not all(parts):
        raise ConfigError(f"ROS type name {typename!r}: expected 'package/msg/Type'")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def check_topic(topic: str) -> str:
    """``topic`` as a fully qualified ROS name (leading ``/`` added); ConfigError if it is not one."""
    if not isinstance(topic, str) or not _TOPIC.match(topic) or "//" in topic or topic.rstrip("/") in ("", "/"):
        raise ConfigError(f"ROS topic {topic!r}: expected a name such as /perception/object_recognition/objects "
                          "(letters, digits, '_' and '/')")
    return "/" + topic.strip("/")


def wire_hash(type_hash: str, distro: str) -> str:
    """The hash chunk of a key: ``type_hash`` (RIHS01) for Jazzy and later, ``TypeHashNotSupported``
    for Humble."""
    if distro == "humble":
        return HASH_NOT_SUPPORTED
    if not _RIHS01.match(type_hash):
        raise ConfigError(f"type hash {type_hash!r}: expected RIHS01_ and 64 lower-case hex digits")
    return type_hash


def topic_key(domain_id: int, topic: str, typename: str, hash_chunk: str) -> str:
    """The data key expression of ``topic`` (ROS name) carrying ``typename`` (``pkg/msg/Type``)."""
    if isinstance(domain_id, bool) or not isinstance(domain_id, int) or not 0 <= domain_id <= 232:
        raise ConfigError(f"ROS domain id {domain_id!r}: must be an integer in [0, 232]")
    return f"{domain_id}/{check_topic(topic).strip('/')}/{dds_type_name(typename)}/{hash_chunk}"


def split_topic_key(key: str, topic: str) -> tuple[str, str] | None:
    """(dds type name, hash chunk) of a data ``key`` of ``topic`` (any domain), or None when the key
    is not of that topic's form."""
    name = check_topic(topic).strip("/")
    head, sep, rest = key.partition("/")
    if not sep or not head.isdigit() or not rest.startswith(name + "/"):
        return None
    tail = rest[len(name) + 1:].split("/")
    if len(tail) != 2:
        return None
    return tail[0], tail[1]


def mangle(name: str) -> str:
    """A name as one key chunk: every ``/`` -> ``%``; empty -> ``%``."""
    return name.replace("/", "%") if name else "%"


@dataclass(frozen=True)
class QosProfile:
    """The QoS of a ROS 2 endpoint (rmw enums: reliability 1 reliable / 2 best effort; durability
    1 transient local / 2 volatile; history 1 keep last / 2 keep all; depth: samples kept).
    The default is Autoware's for the perception objects topics: reliable, volatile, keep last 1."""

    reliability: int = checked(RELIABLE, choices=(RELIABLE, BEST_EFFORT))
    durability: int = checked(VOLATILE, choices=(TRANSIENT_LOCAL, VOLATILE))
    history: int = checked(KEEP_LAST, choices=(KEEP_LAST, KEEP_ALL))
    depth: int = checked(1, integer=True, ge=0)

    def __post_init__(self) -> None:
        check_fields(self)


#: rmw_zenoh's defaults (omitted from the compact QoS string): reliable, volatile, keep last 42,
#: infinite deadline / lifespan, automatic liveliness
_ZENOH_DEFAULT = QosProfile(RELIABLE, VOLATILE, KEEP_LAST, 42)


def qos_keyexpr(qos: QosProfile) -> str:
    """rmw_zenoh's compact QoS chunk
    ``<rel>:<dur>:<hist>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>``
    with every value equal to rmw_zenoh's default left empty (deadline, lifespan and liveliness
    are always the defaults here): reliable/volatile/keep last 10 -> ``::,10:,:,:,,``."""
    d = _ZENOH_DEFAULT

    def part(value, default):
        return "" if value == default else str(value)

    return (f"{part(qos.reliability, d.reliability)}:{part(qos.durability, d.durability)}:"
            f"{part(qos.history, d.history)},{part(qos.depth, d.depth)}:,:,:,,")


def node_token(domain_id: int, session_id: str, node_id: int, node_name: str, *, namespace: str = "",
               enclave: str = "") -> str:
    """The liveliness key of a node (kind ``NN``)."""
    return (f"{LIVELINESS_PREFIX}/{domain_id}/{session_id}/{node_id}/{node_id}/NN/{mangle(enclave)}/"
            f"{mangle(namespace)}/{node_name}")


def entity_token(domain_id: int, session_id: str, node_id: int, entity_id: int, kind: str, node_name: str,
                 topic: str, typename: str, hash_chunk: str, qos: QosProfile, *, namespace: str = "",
                 enclave: str = "") -> str:
    """The liveliness key of a publisher (``MP``) or subscription (``MS``) of ``topic``."""
    if kind not in ENTITY_KINDS or kind == "NN":
        raise ConfigError(f"entity kind {kind!r}: choose one of {ENTITY_KINDS[1:]}")
    return (f"{LIVELINESS_PREFIX}/{domain_id}/{session_id}/{node_id}/{entity_id}/{kind}/{mangle(enclave)}/"
            f"{mangle(namespace)}/{node_name}/{mangle(check_topic(topic))}/{dds_type_name(typename)}/"
            f"{hash_chunk}/{qos_keyexpr(qos)}")


def gid_of(liveliness_key: str) -> bytes:
    """A stable 16-byte gid of an entity, from its liveliness key (BLAKE2b-128; rmw_zenoh uses
    XXH3-128 of the same key, and subscribers accept any 16 bytes that stay the same per publisher)."""
    return hashlib.blake2b(liveliness_key.encode(), digest_size=GID_SIZE).digest()


@dataclass(frozen=True)
class Attachment:
    """What a publisher attaches to each sample. sequence_number: int64, from 1 per publisher;
    source_timestamp_ns: int64 ns since the Unix epoch; gid: 16 bytes naming the publisher;
    labelled: decoded from the older labelled form."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes
    labelled: bool = False

    def __post_init__(self) -> None:
        for name in ("sequence_number", "source_timestamp_ns"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not -2**63 <= v < 2**63:
                bad(self, name, "must be an int64")
        if not isinstance(self.gid, (bytes, bytearray)) or len(self.gid) != GID_SIZE:
            bad(self, "gid", f"must be {GID_SIZE} bytes")
        object.__setattr__(self, "gid", bytes(self.gid))


def encode_attachment(att: Attachment) -> bytes:
    """The current 33-byte form of ``att`` (the bytes zenoh-ext's serializer gives for
    ``(Int64, Int64, bytes)``: two little-endian int64, LEB128 length 16, the gid)."""
    return _ATTACHMENT.pack(att.sequence_number, att.source_timestamp_ns, GID_SIZE, att.gid)


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    """LEB128 unsigned integer at ``pos`` -> (value, next pos)."""
    value = shift = 0
    while True:
        if pos >= len(data) or shift > 63:
            raise DecodeError("attachment: truncated length prefix")
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            return value, pos


def _decode_labelled(data: bytes) -> Attachment:
    pos, values = 0, {}
    while pos < len(data):
        n, pos = _varint(data, pos)
        label = data[pos:pos + n]
        pos += n
        try:
            name = label.decode("ascii")
        except UnicodeDecodeError as exc:
            raise DecodeError("attachment: label is not ASCII") from exc
        if name in ("sequence_number", "source_timestamp"):
            if pos + 8 > len(data):
                raise DecodeError(f"attachment: truncated {name}")
            values[name] = struct.unpack_from("<q", data, pos)[0]
            pos += 8
        elif name == "source_gid":
            n, pos = _varint(data, pos)
            values[name] = data[pos:pos + n]
            pos += n
        else:
            raise DecodeError(f"attachment: unknown label {name!r}")
    missing = [k for k in _LABELS if k not in values]
    if missing or len(values["source_gid"]) != GID_SIZE:
        raise DecodeError(f"attachment: labelled form without {missing or ['a 16-byte source_gid']}")
    return Attachment(values["sequence_number"], values["source_timestamp"], values["source_gid"], labelled=True)


def decode_attachment(data: bytes | bytearray | memoryview | None) -> Attachment:
    """The ``Attachment`` of a sample's attachment bytes, current (33-byte) or labelled form.
    None (no attachment) or bytes of neither form raise ``DecodeError``."""
    if data is None:
        raise DecodeError("attachment: missing")
    data = bytes(data)
    if len(data) == ATTACHMENT_SIZE and data[16] == GID_SIZE:
        seq, ts, _, gid = _ATTACHMENT.unpack(data)
        return Attachment(seq, ts, gid)
    if data[:1] == bytes([len(_LABELS[0])]) and data[1:1 + len(_LABELS[0])] == _LABELS[0].encode():
        return _decode_labelled(data)
    raise DecodeError(f"attachment: {len(data)} bytes of an unknown form (expected {ATTACHMENT_SIZE} bytes "
                      "or the labelled form)")
