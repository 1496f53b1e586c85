"""Command-line options of the ROS 2 back-ends (``--source ros2|rosbag:PATH``, ``--sink ros2|rosbag:PATH``)
and the configs they give. Imports nothing heavy: ``rosbags`` is loaded only when a back-end opens."""
from __future__ import annotations

#: the defaults, as Autoware's map_based_prediction uses them
TRACKED_TOPIC = "/perception/object_recognition/tracking/objects"
PREDICTED_TOPIC = "/perception/object_recognition/objects"


def add_ros2_arguments(parser) -> None:
    """``--ros-domain-id``, ``--ros-distro``, ``--ros-in-topic``, ``--ros-out-topic``,
    ``--ros-sigma-topic``, ``--ros-bag-storage`` (docs/ros2.md)."""
    g = parser.add_argument_group("ROS 2 / Autoware (--source ros2|rosbag:PATH, --sink ros2|rosbag:PATH; docs/ros2.md)")
    g.add_argument("--ros-domain-id", type=int, default=0, metavar="N",
                   help="ROS_DOMAIN_ID of the rmw_zenoh key expressions, 0..232 (default: %(default)s)")
    g.add_argument("--ros-distro", choices=("jazzy", "humble"), default="jazzy",
                   help="jazzy: keys carry the RIHS01 type hash (Jazzy and later); humble: 'TypeHashNotSupported' "
                        "(default: %(default)s)")
    g.add_argument("--ros-in-topic", default=TRACKED_TOPIC,
                   help="autoware_perception_msgs/TrackedObjects input topic (default: %(default)s)")
    g.add_argument("--ros-out-topic", default=PREDICTED_TOPIC,
                   help="autoware_perception_msgs/PredictedObjects output topic (default: %(default)s)")
    g.add_argument("--ros-sigma-topic", default=None, metavar="TOPIC",
                   help="std_msgs/Float32MultiArray side topic of the per-point (sigma_x, sigma_y, rho) of every "
                        "path (default: OUT_TOPIC/path_sigma; 'none': not published)")
    g.add_argument("--ros-bag-storage", choices=("mcap", "sqlite3"), default="mcap",
                   help="storage of a bag written by --sink rosbag:PATH (default: %(default)s)")


def sigma_topic(args) -> str | None:
    """The side topic of ``--ros-sigma-topic`` (None for 'none')."""
    value = getattr(args, "ros_sigma_topic", None)
    if value is None:
        return args.ros_out_topic.rstrip("/") + "/path_sigma"
    return None if value.lower() == "none" else value
