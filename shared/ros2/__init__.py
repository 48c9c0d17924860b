"""ROS 2 without ROS: rmw_zenoh's wire format, the message types and the pipeline's messages as
ROS 2 messages (pure: no sockets, no clock).

- :mod:`shared.ros2.wire`: key expressions, liveliness tokens, QoS strings, the per-message
  attachment, as rmw_zenoh (ROS 2 Kilted, Jazzy) defines them;
- :mod:`shared.ros2.types`: the typestores (rosbags) with the project's own ContourFeatures and
  std_srvs/srv/Trigger registered, RIHS01 type hashes, CDR;
- :mod:`shared.ros2.convert`: the pipeline's messages as ROS 2 messages, topic by topic.
"""
