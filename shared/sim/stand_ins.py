"""Stand-ins for the drills and the tests: a controller that goes silent on request, and a valid
message of each type on the bus (that a fuzzer or a test then spoils, or sends as is).

Simulation only: nothing on a robot runs these.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from shared.messages import (
    AppliedReason,
    AppliedTwist,
    ContourMeasurement,
    FeatureEstimate,
    Header,
    JointState,
    Message,
    SafetyStatus,
    TactileFrame,
    TwistCommand,
)
from shared.pipeline.node import NS, Emit, Emits, Node, Output, StreamKind
from shared.safety import SafetyMode

FORWARD = (0.001, 0.0, 0.0, 0.0, 0.0, 0.0)  # 1 mm/s along x of C
IMAGE_SHAPE = (240, 320)  # the GelSight Mini's image (rows, columns)


class StandInController(Node):
    """A controller that commands ``twist`` (in C, m/s and rad/s) and a RUNNING status at
    ``rate_hz`` until ``silent`` is set; it answers resume requests, counting them."""

    service = "controller"
    outputs: ClassVar[Mapping[str, Output]] = {
        "twist": Output(TwistCommand, StreamKind.COMMAND),
        "safety": Output(SafetyStatus),
    }
    requests = ("resume",)

    def __init__(self, twist: Sequence[float] = FORWARD, rate_hz: float = 50.0) -> None:
        super().__init__(rate_hz)
        self.twist = np.array(twist, dtype=float)
        if self.twist.shape != (6,):
            raise ValueError(f"a twist has 6 components, not {self.twist.size}")
        self.silent = threading.Event()
        self.resumes = 0

    def on_timer(self, now_ns: int) -> Emits:
        if self.silent.is_set():
            return []
        status = SafetyStatus(header=self.header(now_ns), mode=SafetyMode.RUNNING, since_ns=self.epoch_ns)
        return [
            Emit("twist", TwistCommand(header=self.header(now_ns), twist=self.twist)),
            Emit("safety", status),
        ]

    def on_request(self, name: str, now_ns: int) -> dict[str, Any]:
        self.resumes += 1
        return {"mode": "running", "resumes": False, "blocked_by": None}


def sample_message(model: type[Message], header: Header) -> Message:
    """A message of ``model`` with ``header`` that its type accepts: in contact, 20 mm deep, still."""
    if model is TwistCommand:
        return TwistCommand(header=header, twist=np.array(FORWARD))
    if model is SafetyStatus:
        return SafetyStatus(header=header, mode=SafetyMode.RUNNING, since_ns=max(0, header.stamp_ns - NS))
    if model is AppliedTwist:
        return AppliedTwist(header=header, twist=np.zeros(6), reason=AppliedReason.COMMAND, command_seq=1)
    if model is JointState:
        return JointState(header=header, q=np.full(7, 0.1), q_dot=np.zeros(7))
    if model is ContourMeasurement:
        return ContourMeasurement(
            header=header,
            contact=True,
            s1=np.array([100.0, 120.0, 0.02]),
            s2=np.array([220.0, 120.0, 0.02]),
            xi=np.array([0.0, 0.0, 0.0, 0.02]),
            covariance=np.eye(6),
        )
    if model is FeatureEstimate:
        return FeatureEstimate(
            header=header,
            initialized=True,
            x=np.array([100.0, 120.0, 0.02, 220.0, 120.0, 0.02, 0.0, 0.0, 0.0, 0.02]),
            P=np.eye(10) * 1e-6,
            last_contact_stamp_ns=header.stamp_ns,
            last_measurement_stamp_ns=header.stamp_ns,
        )
    if model is TactileFrame:
        rows, cols = IMAGE_SHAPE
        return TactileFrame(
            header=header,
            rgb=np.zeros((rows, cols, 3), np.uint8),
            depth_m=np.full((rows, cols), 0.02, np.float32),
        )
    raise ValueError(f"no sample of {model.__name__}")
