"""The Autoware message types in a ``rosbags`` type store: CDR and RIHS01 hashes without ROS.

The nine ``autoware_perception_msgs`` definitions hit-edge speaks are vendored as ``.msg`` texts
under ``msgs/`` (Apache-2.0, ``msgs/LICENSE`` and ``msgs/NOTICE``), with hit-edge's own wire twins
of TrackedObjects and PredictedObjects (``msgs/hit_edge_wire.*.msg``: byte-identical CDR, fixed-size
nested structs as flat numeric arrays -- the runtime's fast path, about 10x quicker than building
the nested message objects; ``tests/test_ros2_mapping.py`` checks the bytes), registered on top of
``rosbags``' built-in ROS 2 store of the chosen distro, which already holds ``std_msgs``,
``geometry_msgs``, ``builtin_interfaces`` and ``unique_identifier_msgs``. Serialization
(``serialize`` / ``deserialize``: CDR with its 4-byte encapsulation header, as DDS, rmw_zenoh and
rosbag2 carry it) and the REP-2011 type hashes (``type_hash``, ``RIHS01_<64 hex>``) are
``rosbags``' own; nothing here writes CDR by hand.

``rosbags`` is imported when a store is first built (the ``[ros2]`` extra); its absence raises
``TransportUnavailable`` naming the extra.
"""
from __future__ import annotations

import functools
from pathlib import Path

from hit.errors import ConfigError, DecodeError, TransportUnavailable

#: the ROS 2 distributions whose type stores can be used (rmw_zenoh on Humble sends no type hash)
DISTROS = ("jazzy", "humble")
#: the vendored message definitions: ``msgs/<package>.<Type>.msg`` (flat: the folder is package data)
MSG_DIR = Path(__file__).resolve().parent / "msgs"
#: the Autoware package whose types are vendored
PACKAGE = "autoware_perception_msgs"
#: hit-edge's wire twins of TrackedObjects / PredictedObjects (``msgs/hit_edge_wire/msg``)
WIRE_PACKAGE = "hit_edge_wire"

TRACKED_OBJECTS = f"{PACKAGE}/msg/TrackedObjects"
PREDICTED_OBJECTS = f"{PACKAGE}/msg/PredictedObjects"
#: the side message carrying the per-point Gaussian of the predicted paths (docs/ros2.md)
PATH_SIGMA = "std_msgs/msg/Float32MultiArray"
#: wire twins: the same CDR bytes as TRACKED_OBJECTS / PREDICTED_OBJECTS (with 25 poses per path),
#: fixed-size nested structs written as flat numeric arrays, so ``rosbags`` (de)serializes numpy
#: arrays instead of thousands of small message objects (see ``msgs/hit_edge_wire.*.msg``)
TRACKED_OBJECTS_WIRE = f"{WIRE_PACKAGE}/msg/TrackedObjectsFlat"
PREDICTED_OBJECTS_WIRE = f"{WIRE_PACKAGE}/msg/PredictedObjectsFlat"


def _rosbags_typesys():
    try:
        from rosbags import typesys
    except ImportError as exc:
        raise TransportUnavailable(f"ROS 2 messages need the 'rosbags' package (pip install 'hit-edge[ros2]'): "
                                   f"{exc}") from exc
    return typesys


def check_distro(distro: str) -> str:
    """``distro`` if it is one of ``DISTROS``, else ConfigError."""
    if distro not in DISTROS:
        raise ConfigError(f"ROS 2 distro {distro!r}: choose one of {DISTROS}")
    return distro


def vendored_definitions() -> dict[str, str]:
    """``{"<package>/msg/<Type>": msg text}`` of every vendored ``.msg`` file (the Autoware types
    and hit-edge's wire twins)."""
    out = {}
    for pkg in (PACKAGE, WIRE_PACKAGE):
        for path in sorted(MSG_DIR.glob(f"{pkg}.*.msg")):
            out[f"{pkg}/msg/{path.name.split('.')[1]}"] = path.read_text(encoding="utf-8")
    if not out:
        raise TransportUnavailable(f"no vendored message definitions under {MSG_DIR} (broken install?)")
    return out


@functools.lru_cache(maxsize=None)
def typestore(distro: str = "jazzy"):
    """The ``rosbags`` type store of ``distro`` (``DISTROS``) with the vendored Autoware types
    registered. Built once per distro and shared (read-only use)."""
    check_distro(distro)
    ts_mod = _rosbags_typesys()
    store = ts_mod.get_typestore(ts_mod.Stores.ROS2_JAZZY if distro == "jazzy" else ts_mod.Stores.ROS2_HUMBLE)
    types: dict = {}
    for name, text in vendored_definitions().items():
        types.update(ts_mod.get_types_from_msg(text, name))
    store.register(types)
    return store


def msg_class(typename: str, distro: str = "jazzy"):
    """The message class ``typename`` (``pkg/msg/Type``) of ``distro``'s store."""
    try:
        return typestore(distro).types[typename]
    except KeyError as exc:
        raise ConfigError(f"message type {typename!r} is not in the {distro} type store") from exc


@functools.lru_cache(maxsize=None)
def type_hash(typename: str, distro: str = "jazzy") -> str:
    """The RIHS01 type hash of ``typename`` (``RIHS01_`` + 64 hex digits; rosbags'
    ``hash_rihs01``). The same for the Humble and Jazzy stores for the types here."""
    return typestore(distro).hash_rihs01(typename)


def serialize(msg, typename: str, distro: str = "jazzy") -> bytes:
    """``msg`` as little-endian CDR with its 4-byte encapsulation header (``00 01 00 00``)."""
    return bytes(typestore(distro).serialize_cdr(msg, typename))


def deserialize(data: bytes | memoryview, typename: str, distro: str = "jazzy"):
    """The ``typename`` message of CDR ``data`` (with encapsulation header); malformed bytes
    (truncated, bad header, lengths past the end, bad UTF-8) raise ``DecodeError``."""
    store = typestore(distro)
    try:
        return store.deserialize_cdr(data, typename)
    except Exception as exc:     # rosbags raises SerdeError, struct.error, IndexError, UnicodeDecodeError ...
        raise DecodeError(f"{typename}: malformed CDR ({len(data)} bytes): {type(exc).__name__}: {exc}") from exc
