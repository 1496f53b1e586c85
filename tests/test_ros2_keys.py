"""rmw_zenoh's formats byte for byte against the examples of its design document
(``ros2/rmw_zenoh`` ``docs/design.md``): data key expressions, liveliness tokens, QoS strings and
publisher attachments; the RIHS01 hashes from ``rosbags``; and the tokens a live source and sink
declare on a real Zenoh router."""
from __future__ import annotations

import struct
import time

import pytest

from hit.errors import ConfigError, DecodeError
from transports.ros2 import keys

rosbags = pytest.importorskip("rosbags")
from transports.ros2 import types  # noqa: E402  (needs rosbags)

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"   # design.md
TRACKED_HASH = "RIHS01_3559bd4e62ce8a4d96e32720c02bbe656cc090bb2b3f3f91f52a7c3ab095417a"
PREDICTED_HASH = "RIHS01_b63151309c3323bb6e3f09c54b3358aa53a8e66937a1cde15c5d5ede1ef80a08"


@pytest.mark.parametrize("distro", ["jazzy", "humble"])
def test_rihs01_hashes_from_rosbags_match_the_published_ones(distro):
    assert types.type_hash("std_msgs/msg/String", distro) == STRING_HASH
    assert types.type_hash(types.TRACKED_OBJECTS, distro) == TRACKED_HASH
    assert types.type_hash(types.PREDICTED_OBJECTS, distro) == PREDICTED_HASH


def test_data_key_expressions_of_the_design_document():
    h = types.type_hash("std_msgs/msg/String")
    assert keys.topic_key(0, "chatter", "std_msgs/msg/String", h) == \
        "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    assert keys.topic_key(0, "/robot1/chatter", "std_msgs/msg/String", h) == \
        "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    assert keys.topic_key(2, "/add_two_ints", "example_interfaces/srv/AddTwoInts",
                          "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a") == \
        ("2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/"
         "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a")
    # Humble: the literal in place of the hash
    assert keys.wire_hash(h, "humble") == "TypeHashNotSupported"
    assert keys.topic_key(0, "chatter", "std_msgs/msg/String", keys.wire_hash(h, "humble")) == \
        "0/chatter/std_msgs::msg::dds_::String_/TypeHashNotSupported"


def test_autoware_keys_and_their_split():
    from transports.ros2.zenoh_ros import Ros2Config

    cfg = Ros2Config()
    k_in = cfg.key(cfg.in_topic, types.TRACKED_OBJECTS)
    assert k_in == ("0/perception/object_recognition/tracking/objects/"
                    "autoware_perception_msgs::msg::dds_::TrackedObjects_/" + TRACKED_HASH)
    assert Ros2Config(domain_id=7, distro="humble").key(cfg.out_topic, types.PREDICTED_OBJECTS) == \
        ("7/perception/object_recognition/objects/autoware_perception_msgs::msg::dds_::PredictedObjects_/"
         "TypeHashNotSupported")
    assert keys.split_topic_key(k_in, cfg.in_topic) == ("autoware_perception_msgs::msg::dds_::TrackedObjects_",
                                                        TRACKED_HASH)
    assert keys.split_topic_key("0/perception/object_recognition/objects/x/y", cfg.in_topic) is None
    with pytest.raises(ConfigError):
        keys.topic_key(233, "chatter", "std_msgs/msg/String", STRING_HASH)
    with pytest.raises(ConfigError):
        keys.check_topic("not a topic")


def test_liveliness_tokens_of_the_design_document():
    h = STRING_HASH
    assert keys.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener") == \
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    assert keys.entity_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 10, "MS", "listener", "/chatter",
                             "std_msgs/msg/String", h, keys.QosProfile(depth=10)) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,10:,:,:,,")
    assert keys.entity_token(2, "8b20917502ee955ac4476e0266340d5c", 0, 10, "MP", "talker", "chatter",
                             "std_msgs/msg/String", h, keys.QosProfile(depth=7)) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,")
    # a namespace and an enclave are mangled; non-default QoS values are written
    tok = keys.node_token(0, "ab", 3, "n", namespace="/ns/a", enclave="/e")
    assert tok == "@ros2_lv/0/ab/3/3/NN/%e/%ns%a/n"
    assert keys.qos_keyexpr(keys.QosProfile(reliability=keys.BEST_EFFORT, durability=keys.TRANSIENT_LOCAL,
                                            depth=42)) == "2:1:,:,:,:,,"
    assert keys.qos_keyexpr(keys.QosProfile()) == "::,1:,:,:,,"     # Autoware's: reliable, volatile, keep last 1


def test_attachment_is_the_33_byte_form_of_the_design_document_and_zenoh_ext():
    ze = pytest.importorskip("zenoh.ext")
    gid = bytes(range(16))
    att = keys.Attachment(5, 1_700_000_000_123_456_789, gid)
    raw = keys.encode_attachment(att)
    # 8 bytes seq LE, 8 bytes timestamp LE, 1 byte gid length (16), 16 bytes gid
    assert raw == struct.pack("<q", 5) + struct.pack("<q", 1_700_000_000_123_456_789) + b"\x10" + gid
    assert len(raw) == 33
    assert raw == ze.z_serialize((ze.Int64(5), ze.Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    assert keys.decode_attachment(raw) == att


def test_the_labelled_attachment_form_decodes():
    ze = pytest.importorskip("zenoh.ext")
    gid = bytes(range(100, 116))
    raw = ze.z_serialize(("sequence_number", ze.Int64(9), "source_timestamp", ze.Int64(123),
                          "source_gid", gid)).to_bytes()
    got = keys.decode_attachment(raw)
    assert (got.sequence_number, got.source_timestamp_ns, got.gid, got.labelled) == (9, 123, gid, True)


@pytest.mark.parametrize("raw", [None, b"", b"\x00" * 32, b"\x00" * 16 + b"\x0f" + b"\x00" * 16, b"junk" * 20,
                                 b"\x0fsequence_number" + b"\x00" * 3])
def test_bad_attachments_raise_decode_error(raw):
    with pytest.raises(DecodeError):
        keys.decode_attachment(raw)


def test_gid_is_stable_per_key_and_16_bytes():
    a, b = keys.gid_of("@ros2_lv/0/x/0/1/MP/%/%/n/%t/T/H/q"), keys.gid_of("@ros2_lv/0/x/0/2/MP/%/%/n/%t/T/H/q")
    assert len(a) == 16 and a == keys.gid_of("@ros2_lv/0/x/0/1/MP/%/%/n/%t/T/H/q") and a != b


def test_a_source_and_a_sink_declare_their_graph_tokens_on_a_router():
    from transports.ros2.zenoh_ros import Ros2Config, Ros2Sink, Ros2Source
    from transports.zenoh_io import EmbeddedRouter, ZenohConfig, open_session, pick_free_port

    with EmbeddedRouter(pick_free_port()) as router:
        zc = ZenohConfig(mode="client", connect=(router.endpoint,), listen=())
        cfg = Ros2Config(zenoh=zc)
        src = Ros2Source(cfg)
        sink = Ros2Sink(cfg, node=src.node, contexts=src.contexts)
        with src, sink, open_session(zc) as watcher:
            sink.publisher(cfg.out_topic, types.PREDICTED_OBJECTS)
            zid = src.node.session_id
            want = {
                f"@ros2_lv/0/{zid}/0/0/NN/%/%/hit_edge_prediction",
                f"@ros2_lv/0/{zid}/0/1/MS/%/%/hit_edge_prediction/%perception%object_recognition%tracking%objects/"
                f"autoware_perception_msgs::msg::dds_::TrackedObjects_/{TRACKED_HASH}/::,1:,:,:,,",
                f"@ros2_lv/0/{zid}/0/2/MP/%/%/hit_edge_prediction/%perception%object_recognition%objects/"
                f"autoware_perception_msgs::msg::dds_::PredictedObjects_/{PREDICTED_HASH}/::,1:,:,:,,",
            }
            seen: set[str] = set()
            for _ in range(50):              # tokens propagate through the router asynchronously
                seen = {str(r.ok.key_expr) for r in watcher.liveliness().get("@ros2_lv/0/**") if r.ok is not None}
                if want <= seen:
                    break
                time.sleep(0.1)
            assert want <= seen, sorted(seen)
        # undeclared with the node: a fresh query finds none of them
        with open_session(zc) as watcher:
            for _ in range(50):
                left = {str(r.ok.key_expr) for r in watcher.liveliness().get("@ros2_lv/0/**") if r.ok is not None}
                if not left & want:
                    break
                time.sleep(0.1)
            assert not left & want


def test_humble_and_jazzy_keys_over_a_router_match_only_their_own_kind():
    """A Humble publisher (TypeHashNotSupported) reaches a Humble source; a Jazzy source sees its
    samples under the topic but counts them as a type hash mismatch, never decodes them."""
    from transports.frames import TrackFrame
    from transports.ros2.zenoh_ros import Ros2Config, Ros2Sink, Ros2Source
    from transports.zenoh_io import EmbeddedRouter, ZenohConfig, pick_free_port

    frame = TrackFrame.from_rows("rec", 100.0, 0, track_id=[1, 2], x=[0.0, 5.0], y=[0.0, 3.0], vx=[10.0, 0.0],
                                 vy=[0.0, 1.0])
    with EmbeddedRouter(pick_free_port()) as router:
        zc = ZenohConfig(mode="client", connect=(router.endpoint,), listen=())
        humble, jazzy = Ros2Config(zenoh=zc, distro="humble"), Ros2Config(zenoh=zc, distro="jazzy")
        with Ros2Source(humble) as h_src, Ros2Source(jazzy) as j_src, Ros2Sink(humble) as pub:
            assert h_src.key.endswith("/TypeHashNotSupported")
            assert pub.wait_for_subscribers(10.0)
            for _ in range(50):          # until the jazzy source's subscription is known to the router too
                pub.send(frame)
                got = h_src.recv(0.2)
                if got is not None and j_src.dropped["type hash mismatch"]:
                    break
            assert got is not None and len(got) == 2
            assert j_src.recv(0.5) is None
            assert j_src.dropped["type hash mismatch"] >= 1 and j_src.counts["frames"] == 0
