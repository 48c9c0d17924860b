"""The simulated GelSight Mini: frames of the touch world at the pose the arm's joints give.

:class:`SimulatedGelSight` is a :class:`~shared.devices.camera.TactileCamera` like the real ones.
It keeps the newest joint state (``on_joint_state``) and, on each ``read(now_ns)``, renders the
object (:class:`~shared.sim.world_render.WorldRenderer`) at the sensor pose of the joints
extrapolated to the capture instant, ``q + q_dot (now - stamp)``: the newest joint state is up to
a bridge period old and the sensor keeps moving meanwhile. Without a joint state there is no pose,
so no frame. The frames carry the gel's depth map, as a simulated sensor can. The renderer's
generator draws the camera noise, so a seeded one gives the same frames for the same poses.
"""

from __future__ import annotations

import math

import numpy as np

from shared.devices.camera import CameraFrame, TactileCamera
from shared.kinematics import Gen3Kinematics
from shared.messages import JointState
from shared.perception.render import TactileFrame, TactileRenderer
from shared.sim.touch_world import TouchObject, TouchWorld
from shared.sim.world_render import WorldRenderer
from shared.tactile_model import TactileModel

__all__ = ["MAX_EXTRAPOLATION_S", "SimulatedGelSight"]

# [s] the longest the joints are extrapolated: beyond a few bridge periods the joint state is
# stale (the bridge stopped), and running q_dot on would fling the pose away.
MAX_EXTRAPOLATION_S = 0.1


class SimulatedGelSight(TactileCamera):
    """Rendered frames of the world at the arm's sensor pose (see the module docstring)."""

    def __init__(self, renderer: WorldRenderer, kinematics: Gen3Kinematics) -> None:
        super().__init__()
        if not isinstance(renderer, WorldRenderer):
            raise ValueError("SimulatedGelSight needs a WorldRenderer")
        self.renderer = renderer
        self.kinematics = kinematics
        self.joint_state: JointState | None = None
        self.last_frame: TactileFrame | None = None  # the newest rendered frame, ground truth included
        self.last_pose: np.ndarray | None = None  # T_BC it was rendered at

    @classmethod
    def for_object(
        cls,
        obj: TouchObject,
        rng: np.random.Generator,
        model: TactileModel | None = None,
        kinematics: Gen3Kinematics | None = None,
    ) -> SimulatedGelSight:
        """The simulated sensor of ``obj``, its camera noise drawn from ``rng``."""
        model = model or TactileModel()
        world = TouchWorld(obj, model)
        renderer = TactileRenderer(model.intrinsics, rng=rng, model=model)
        return cls(WorldRenderer(world, renderer), kinematics or Gen3Kinematics())

    def _open(self) -> None:
        self.joint_state = None

    def _close(self) -> None:
        self.joint_state = None

    def on_joint_state(self, msg: JointState) -> None:
        # Keep the newest by its stamp: over the bus an older one may arrive late.
        if self.joint_state is None or msg.header.stamp_ns >= self.joint_state.header.stamp_ns:
            self.joint_state = msg

    def pose_at(self, now_ns: int) -> np.ndarray | None:
        """T_BC (4 x 4) at ``now_ns``: the newest joint state extrapolated to then; None without one."""
        js = self.joint_state
        if js is None:
            return None
        dt = (now_ns - js.header.stamp_ns) / 1e9
        dt = math.copysign(min(abs(dt), MAX_EXTRAPOLATION_S), dt)
        return self.kinematics.sensor_pose(np.asarray(js.q) + np.asarray(js.q_dot) * dt)

    def _read(self, now_ns: int) -> CameraFrame | None:
        T_BC = self.pose_at(now_ns)
        if T_BC is None:
            return None
        frame = self.renderer.render(T_BC)
        self.last_frame, self.last_pose = frame, T_BC
        return CameraFrame(rgb=frame.rgb, stamp_ns=now_ns, source="sim", depth_m=frame.depth)
