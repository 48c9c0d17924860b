"""The pipeline's messages as ROS 2 messages: one table of topics, one converter for the live
``ros2`` service and for ``vbt export --ros2``.

Topics (:data:`TOPICS`; relative names lie under the robot's namespace, ``/sim/tactile/image``):

==================  =====================================  ==========================================
topic               type                                   from
==================  =====================================  ==========================================
tactile/image       sensor_msgs/msg/Image (rgb8)           TactileFrame.rgb, frame ``gelsight``
tactile/depth       sensor_msgs/msg/Image (32FC1, m)       TactileFrame.depth_m (a simulated sensor)
joint_states        sensor_msgs/msg/JointState             JointState (joint_1 ... joint_7)
cmd_twist           geometry_msgs/msg/TwistStamped         TwistCommand, in the sensor frame C
contact_pose        geometry_msgs/msg/PoseStamped          FeatureEstimate's xi, in C
contour_features    vbt_msgs/msg/ContourFeatures           FeatureEstimate's xi and its covariance
/diagnostics        diagnostic_msgs/msg/DiagnosticArray    every service's Health
/tf                 tf2_msgs/msg/TFMessage                 base -> sensor (the Gen3's forward
                                                           kinematics), sensor -> gelsight
==================  =====================================  ==========================================

One frame tree for every view (these topics and the Foxglove views alike): ``base`` (the arm's),
``sensor`` (C, the sensor camera frame: the twists', estimates' and contact pose's) and
``gelsight`` (the tactile images'). The images are the pictures of the camera whose frame is C,
so ``sensor -> gelsight`` is the identity; it is published with every ``/tf`` so that a tool
that places an image by its frame id finds it.

The contact frame (``contact_pose``): at the contour line's point nearest the optical axis,
``(-r sin beta, r cos beta, delta)`` in C, its x axis along the contour's tangent (turned by
beta about C's z, tilted by alpha toward C's z), its z axis the surface's normal side.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared.foxglove_views import BASE_FRAME, IMAGE_FRAME, SENSOR_FRAME, quaternion
from shared.kinematics import N_JOINTS, Gen3Kinematics
from shared.messages import (
    FeatureEstimate,
    Health,
    JointState,
    Message,
    ServiceState,
    TactileFrame,
    TwistCommand,
)
from shared.ros2.types import CONTOUR_FEATURES, RosTypes
from shared.tactile_model import XI

JOINT_NAMES = tuple(f"joint_{i}" for i in range(1, N_JOINTS + 1))  # Kinova's ROS 2 driver's names
IMAGE = "sensor_msgs/msg/Image"


@dataclass(frozen=True)
class TopicSpec:
    name: str  # relative (under the namespace) or absolute
    ros_type: str


TOPICS: dict[str, TopicSpec] = {
    "image": TopicSpec("tactile/image", IMAGE),
    "depth": TopicSpec("tactile/depth", IMAGE),
    "joint_states": TopicSpec("joint_states", "sensor_msgs/msg/JointState"),
    "cmd_twist": TopicSpec("cmd_twist", "geometry_msgs/msg/TwistStamped"),
    "contact_pose": TopicSpec("contact_pose", "geometry_msgs/msg/PoseStamped"),
    "contour_features": TopicSpec("contour_features", CONTOUR_FEATURES),
    "diagnostics": TopicSpec("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray"),
    "tf": TopicSpec("/tf", "tf2_msgs/msg/TFMessage"),
}

# diagnostic_msgs/msg/DiagnosticStatus levels
OK, WARN, ERROR, STALE = 0, 1, 2, 3
# STALE is for a service that gave no health answer.
_LEVELS = {ServiceState.READY: OK, ServiceState.STARTING: WARN, ServiceState.DEGRADED: ERROR}

Converted = list[tuple[str, Any]]  # (topic id of TOPICS, ROS message)


def contact_frame(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position [m], rotation 3 x 3) of the contact frame in C, from xi = (r, beta, alpha, delta)."""
    r, beta, alpha, delta = (float(v) for v in xi)
    position = np.array([-r * math.sin(beta), r * math.cos(beta), delta])
    cb, sb, ca, sa = math.cos(beta), math.sin(beta), math.cos(alpha), math.sin(alpha)
    Rz = np.array([[cb, -sb, 0.0], [sb, cb, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[ca, 0.0, -sa], [0.0, 1.0, 0.0], [sa, 0.0, ca]])  # x tilts toward +z by alpha
    return position, Rz @ Ry


class Converter:
    """Pipeline messages in, ``(topic id, ROS message)`` pairs out (see the module docstring).

    Bad content never raises out of :meth:`convert`: a message without a ROS counterpart (an
    estimate before contact has no contact pose) yields fewer pairs. ``tf_min_period_ns``: /tf
    at most this often by joint-state stamp (0: every joint state)."""

    def __init__(self, types: RosTypes, tf_min_period_ns: int = 0) -> None:
        self.types = types
        self.tf_min_period_ns = tf_min_period_ns
        self._kinematics: Gen3Kinematics | None = None
        self._tf_last_ns: int | None = None

    # --- ROS pieces --------------------------------------------------------------------------------

    def time(self, stamp_ns: int) -> Any:
        return self.types.message(
            "builtin_interfaces/msg/Time", sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
        )

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        return self.types.message("std_msgs/msg/Header", stamp=self.time(stamp_ns), frame_id=frame_id)

    def _vector3(self, v: Iterable[float]) -> Any:
        x, y, z = (float(c) for c in v)
        return self.types.message("geometry_msgs/msg/Vector3", x=x, y=y, z=z)

    def _quaternion(self, R: np.ndarray) -> Any:
        x, y, z, w = quaternion(R)
        return self.types.message("geometry_msgs/msg/Quaternion", x=x, y=y, z=z, w=w)

    def _transform(self, stamp_ns: int, parent: str, child: str, T: np.ndarray) -> Any:
        m = self.types.message
        transform = m(
            "geometry_msgs/msg/Transform",
            translation=self._vector3(T[:3, 3]),
            rotation=self._quaternion(T[:3, :3]),
        )
        return m(
            "geometry_msgs/msg/TransformStamped",
            header=self.header(stamp_ns, parent),
            child_frame_id=child,
            transform=transform,
        )

    # --- messages ----------------------------------------------------------------------------------

    def convert(self, message: Message) -> Converted:
        if isinstance(message, TactileFrame):
            return self.images(message)
        if isinstance(message, JointState):
            return self.joint_state(message)
        if isinstance(message, TwistCommand):
            return [("cmd_twist", self.twist(message))]
        if isinstance(message, FeatureEstimate):
            return self.estimate(message)
        return []

    def images(self, frame: TactileFrame) -> Converted:
        stamp, (h, w) = frame.header.stamp_ns, frame.rgb.shape[:2]
        header = self.header(stamp, IMAGE_FRAME)
        rgb = np.ascontiguousarray(frame.rgb, dtype=np.uint8).reshape(-1)
        out: Converted = [
            (
                "image",
                self.types.message(
                    IMAGE,
                    header=header,
                    height=h,
                    width=w,
                    encoding="rgb8",
                    is_bigendian=0,
                    step=3 * w,
                    data=rgb,
                ),
            )
        ]
        if frame.depth_m is not None:
            depth = np.ascontiguousarray(frame.depth_m, dtype="<f4").reshape(-1).view(np.uint8)
            out.append(
                (
                    "depth",
                    self.types.message(
                        IMAGE,
                        header=header,
                        height=h,
                        width=w,
                        encoding="32FC1",
                        is_bigendian=0,
                        step=4 * w,
                        data=depth,
                    ),
                )
            )
        return out

    def joint_state(self, state: JointState) -> Converted:
        stamp = state.header.stamp_ns
        q = np.asarray(state.q, dtype=np.float64)
        names = list(JOINT_NAMES) if q.size == N_JOINTS else [f"joint_{i}" for i in range(1, q.size + 1)]
        out: Converted = [
            (
                "joint_states",
                self.types.message(
                    "sensor_msgs/msg/JointState",
                    header=self.header(stamp, BASE_FRAME),
                    name=names,
                    position=q.copy(),
                    velocity=np.asarray(state.q_dot, dtype=np.float64).copy(),
                    effort=np.zeros(0, dtype=np.float64),
                ),
            )
        ]
        tf = self.tf(q, stamp)
        if tf is not None:
            out.append(("tf", tf))
        return out

    def tf(self, q: np.ndarray, stamp_ns: int) -> Any | None:
        """base -> sensor at q (a Gen3's seven joints only), and sensor -> gelsight; None when
        thinned or for another arm."""
        if q.shape != (N_JOINTS,) or not np.isfinite(q).all():
            return None
        last = self._tf_last_ns
        if last is not None and 0 <= stamp_ns - last < self.tf_min_period_ns:
            return None
        self._tf_last_ns = stamp_ns
        if self._kinematics is None:
            self._kinematics = Gen3Kinematics()
        T = self._kinematics.sensor_pose(q)
        transforms = [
            self._transform(stamp_ns, BASE_FRAME, SENSOR_FRAME, T),
            self._transform(stamp_ns, SENSOR_FRAME, IMAGE_FRAME, np.eye(4)),
        ]
        return self.types.message("tf2_msgs/msg/TFMessage", transforms=transforms)

    def twist(self, command: TwistCommand) -> Any:
        m = self.types.message
        v = command.twist
        twist = m("geometry_msgs/msg/Twist", linear=self._vector3(v[:3]), angular=self._vector3(v[3:]))
        return m(
            "geometry_msgs/msg/TwistStamped",
            header=self.header(command.header.stamp_ns, SENSOR_FRAME),
            twist=twist,
        )

    def estimate(self, estimate: FeatureEstimate) -> Converted:
        stamp = estimate.header.stamp_ns
        xi = np.asarray(estimate.x, dtype=np.float64)[XI]
        P = np.asarray(estimate.P, dtype=np.float64)[XI, XI]
        features = self.types.message(
            CONTOUR_FEATURES,
            header=self.header(stamp, SENSOR_FRAME),
            initialized=bool(estimate.initialized),
            r=float(xi[0]),
            beta=float(xi[1]),
            alpha=float(xi[2]),
            delta=float(xi[3]),
            covariance=P.reshape(-1).copy(),
            curvature=float(estimate.curvature),
            missing_frames=min(int(estimate.missing_frames), 2**32 - 1),
        )
        out: Converted = [("contour_features", features)]
        if estimate.initialized and np.isfinite(xi).all():
            position, R = contact_frame(xi)
            m = self.types.message
            pose = m(
                "geometry_msgs/msg/Pose",
                position=m(
                    "geometry_msgs/msg/Point",
                    x=float(position[0]),
                    y=float(position[1]),
                    z=float(position[2]),
                ),
                orientation=self._quaternion(R),
            )
            out.append(
                (
                    "contact_pose",
                    m("geometry_msgs/msg/PoseStamped", header=self.header(stamp, SENSOR_FRAME), pose=pose),
                )
            )
        return out

    def diagnostics(
        self, robot: str, healths: Iterable[Health], stamp_ns: int, silent: Iterable[str] = ()
    ) -> Any:
        """A DiagnosticArray: one status per service (``<robot>/<service>``), STALE for the
        services in ``silent`` (no health answer)."""
        m = self.types.message
        statuses = []
        for h in healths:
            values = {"state": h.state.value, "pid": str(h.pid), "uptime_s": f"{h.uptime_s:.1f}"}
            values.update({f"rate_hz/{k}": f"{v:.2f}" for k, v in h.rates_hz.items()})
            values.update({f"received/{k}": str(v) for k, v in h.received.items()})
            values.update({f"rejected/{k}": str(v) for k, v in h.rejected.items()})
            values.update({f"details/{k}": "" if v is None else str(v) for k, v in h.details.items()})
            message = h.errors[-1] if h.errors else h.state.value
            level = _LEVELS[h.state]
            statuses.append(
                m(
                    "diagnostic_msgs/msg/DiagnosticStatus",
                    level=level,
                    name=f"{robot}/{h.service}",
                    message=message[:256],
                    hardware_id=robot,
                    values=[m("diagnostic_msgs/msg/KeyValue", key=k, value=v) for k, v in values.items()],
                )
            )
        for name in silent:
            statuses.append(
                m(
                    "diagnostic_msgs/msg/DiagnosticStatus",
                    level=STALE,
                    name=f"{robot}/{name}",
                    message="no health answer",
                    hardware_id=robot,
                    values=[],
                )
            )
        return m("diagnostic_msgs/msg/DiagnosticArray", header=self.header(stamp_ns, ""), status=statuses)
