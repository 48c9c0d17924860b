"""The one way to resume after a stop: an operator's request, to the bridge's latch and then to
the controller's safety monitor (`vbt resume` over Zenoh; a test's in-process executor).

The bridge is asked first: with ``resume = "on_request"`` its latch lets the next RUNNING status
of the bound controller release it only when a resume came after the latch; the controller is
asked next, and goes RUNNING once its own stop condition is over (a measurement in contact since
the stop). Nothing else in the project asks either for a resume.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

Ask = Callable[[str, str], dict[str, Any]]  # (service, request name) -> its answer


def request_resume(ask: Ask) -> dict[str, Any]:
    """Ask the bridge, then the controller, to resume; what they said, and whether the arm will
    move again (``resumes``), or what blocks it (``blocked_by``). An ``error`` from either is
    passed on (the other is not asked after a bridge's error)."""
    bridge = ask("bridge", "resume")
    if "error" in bridge:
        return {"error": f"the bridge: {bridge['error']}", "bridge": bridge}
    controller = ask("controller", "resume")
    if "error" in controller:
        return {"error": f"the controller: {controller['error']}", "bridge": bridge}
    blocked_by = None
    if not bridge.get("bound"):
        blocked_by = "the bridge is bound to no controller session (is the controller up?)"
    elif bridge.get("blocked_by"):
        blocked_by = bridge["blocked_by"]
    elif controller.get("mode") != "running" and not controller.get("resumes"):
        blocked_by = controller.get("blocked_by")
    return {
        "mode": controller.get("mode"),
        "resumes": blocked_by is None and (bool(controller.get("resumes")) or bool(bridge.get("latched"))),
        "blocked_by": blocked_by,
        "latched": bool(bridge.get("latched")),
        "bridge": bridge,
        "controller": controller,
    }
