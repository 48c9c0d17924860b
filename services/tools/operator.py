"""The operator's stop and resume: one function that every way in goes through.

`vbt resume` (through :func:`services.resume.request_resume`, which this calls too), the ``ros2``
service's ``stop`` and ``resume`` (std_srvs/srv/Trigger over rmw_zenoh) and the Foxglove live
view's Stop and Resume all call :func:`operator_request` on a session of their own, so that the
access control the router applies to that session (who may query the request keys) is the same
for every one of them.

- **stop**: the bridge first (it latches and stops the arm at once, whatever the controller
  does), then the controller (it holds STOPPED, reason ``operator``, until an operator's resume,
  so that its next RUNNING status cannot release the bridge's latch by itself). Either one that
  answers stops; the answer says which did not.
- **resume**: :func:`services.resume.request_resume`, the one way to resume (the bridge's latch,
  then the controller's safety monitor).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import zenoh

from services.resume import request_resume
from shared.bus import BusError, request

OPERATOR_REQUESTS = ("stop", "resume")
STOP_ORDER = ("bridge", "controller")  # who a stop goes to, in turn


@dataclass(frozen=True)
class OperatorAnswer:
    """What came of a request: whether it did what was asked, and a sentence for the operator."""

    success: bool
    message: str
    answer: dict[str, Any]


def operator_request(session: zenoh.Session, robot: str, name: str, timeout_s: float = 2.0) -> OperatorAnswer:
    """Send the operator's ``name`` ("stop" or "resume") and say what came of it. ValueError for
    another name; for a resume, TimeoutError and :class:`~shared.bus.BusError` as
    :func:`shared.bus.request` (a stop asks everyone it can and reports who did not answer)."""
    if name not in OPERATOR_REQUESTS:
        raise ValueError(f"an operator's request is one of {', '.join(OPERATOR_REQUESTS)}, got {name!r}")
    if name == "resume":
        answer = request_resume(
            lambda service, request_name: request(session, robot, service, request_name, timeout_s)
        )
        return describe_resume(answer)
    answers: dict[str, Any] = {}
    for service in STOP_ORDER:
        try:
            answers[service] = request(session, robot, service, "stop", timeout_s)
        except (TimeoutError, BusError) as error:
            answers[service] = {"error": str(error)}
    return describe_stop(answers)


def describe_stop(answers: dict[str, dict[str, Any]]) -> OperatorAnswer:
    stopped = [s for s, a in answers.items() if a.get("stopped")]
    failed = {s: a.get("error", "did not stop") for s, a in answers.items() if not a.get("stopped")}
    if not stopped:
        why = "; ".join(f"{s}: {e}" for s, e in failed.items())
        return OperatorAnswer(False, f"not stopped: {why}", answers)
    message = "stopped: the arm holds still until a resume"
    if failed:
        message += " (" + "; ".join(f"{s}: {e}" for s, e in failed.items()) + ")"
    return OperatorAnswer(True, message, answers)


def describe_resume(answer: dict[str, Any]) -> OperatorAnswer:
    """request_resume's answer in the words `vbt resume` prints."""
    if "error" in answer:
        return OperatorAnswer(False, str(answer["error"]), answer)
    if answer.get("resumes"):
        return OperatorAnswer(True, "resumed: the controller moves the arm again", answer)
    if answer.get("mode") == "running" and not answer.get("latched") and answer.get("blocked_by") is None:
        return OperatorAnswer(True, "the controller is running: nothing to resume", answer)
    return OperatorAnswer(False, f"not resumed ({answer.get('mode')}): {answer.get('blocked_by')}", answer)
