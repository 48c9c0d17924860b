"""The operator's stop and resume: one function that every way in goes through.

`vbt resume`, the ``ros2`` service's ``stop`` and ``resume`` (std_srvs/srv/Trigger over rmw_zenoh)
and the Foxglove live view's Stop and Resume all call :func:`operator_request` on a session of
their own, so that the access control the router applies to that session (who may put on the
request keys) is the same for every one of them, and so that a change of who holds the latch
(the controller today) is made here once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import zenoh

from shared.bus import request

OPERATOR_REQUESTS = ("stop", "resume")
LATCH_HOLDER = "controller"  # the service whose safety state the requests change


@dataclass(frozen=True)
class OperatorAnswer:
    """What came of a request: whether it did what was asked, and a sentence for the operator."""

    success: bool
    message: str
    answer: dict[str, Any]


def operator_request(session: zenoh.Session, robot: str, name: str, timeout_s: float = 2.0) -> OperatorAnswer:
    """Send the operator's ``name`` ("stop" or "resume") and say what came of it. ValueError for
    another name; TimeoutError and :class:`~shared.bus.BusError` as :func:`shared.bus.request`."""
    if name not in OPERATOR_REQUESTS:
        raise ValueError(f"an operator's request is one of {', '.join(OPERATOR_REQUESTS)}, got {name!r}")
    answer = request(session, robot, LATCH_HOLDER, name, timeout_s)
    return describe(name, answer)


def describe(name: str, answer: dict[str, Any]) -> OperatorAnswer:
    """The answer of the latch holder to ``name``, in the operator's words."""
    if "error" in answer:
        return OperatorAnswer(False, f"the {LATCH_HOLDER} failed: {answer['error']}", answer)
    if name == "stop":
        if answer.get("stopped"):
            return OperatorAnswer(True, "stopped: the arm holds still until a resume", answer)
        return OperatorAnswer(False, f"not stopped ({answer.get('mode')})", answer)
    if answer.get("resumes"):
        return OperatorAnswer(True, "resumed: the controller moves the arm again", answer)
    if answer.get("mode") == "running":
        return OperatorAnswer(True, "the controller is running: nothing to resume", answer)
    return OperatorAnswer(False, f"not resumed ({answer.get('mode')}): {answer.get('blocked_by')}", answer)
