"""ROS 2 / Autoware interface without a ROS installation.

Autoware's ``autoware_perception_msgs`` (TrackedObjects in, PredictedObjects out) over Zenoh as
``rmw_zenoh`` puts them on the wire, and in rosbag2 recordings; a Foxglove ``SceneUpdate`` view.

- ``types``: the vendored ``.msg`` definitions (``msgs/``) registered in a ``rosbags`` type store;
  CDR serialization and RIHS01 type hashes come from ``rosbags``.
- ``keys``: rmw_zenoh key expressions, publisher attachments, liveliness tokens, QoS strings
  (pure Python, no rosbags).
- ``mapping``: TrackedObjects -> ``TrackFrame``; ``PredictionFrame`` -> PredictedObjects.
- ``zenoh_ros``: the ``ros2`` source and sink (``hit-edge run --source ros2 --sink ros2``).
- ``bag``: the ``rosbag:PATH`` source and sink, and the recording -> TrackedObjects converter.
- ``foxglove``: an MCAP file with a ``foxglove.SceneUpdate`` channel.

Nothing here is imported by the runtime unless a ros2 / rosbag back-end is chosen (the
registry in ``transports.base`` imports lazily); ``rosbags``, ``mcap`` and ``foxglove-sdk`` are the
``[ros2]`` extra. See docs/ros2.md.
"""
