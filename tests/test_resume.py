"""services/resume.py: `vbt resume`'s one function, the bridge asked first, then the controller."""

from __future__ import annotations

from typing import Any

from services.resume import request_resume


def asker(bridge: dict[str, Any], controller: dict[str, Any]) -> tuple[list[str], Any]:
    asked: list[str] = []

    def ask(service: str, name: str) -> dict[str, Any]:
        assert name == "resume"
        asked.append(service)
        return bridge if service == "bridge" else controller

    return asked, ask


def test_the_bridge_is_asked_first_and_its_latch_counts() -> None:
    latched = {"latched": True, "reason": "controller_lost", "bound": True, "blocked_by": None}
    asked, ask = asker(latched, {"mode": "running", "resumes": False, "blocked_by": None})
    answer = request_resume(ask)
    assert asked == ["bridge", "controller"]
    assert answer["resumes"] is True and answer["latched"] is True  # released by the next RUNNING


def test_nothing_to_resume_and_what_blocks() -> None:
    free = {"latched": False, "reason": None, "bound": True, "blocked_by": None}
    _, ask = asker(free, {"mode": "running", "resumes": False, "blocked_by": None})
    answer = request_resume(ask)
    assert answer["resumes"] is False and answer["blocked_by"] is None and answer["mode"] == "running"
    _, ask = asker(free, {"mode": "stopped", "resumes": False, "blocked_by": "no measurement in contact"})
    assert request_resume(ask)["blocked_by"] == "no measurement in contact"
    unbound = {**free, "bound": False, "latched": True}
    _, ask = asker(unbound, {"mode": "running", "resumes": True, "blocked_by": None})
    answer = request_resume(ask)
    assert answer["resumes"] is False and "bound to no controller" in answer["blocked_by"]


def test_an_error_of_the_bridge_is_passed_on_and_the_controller_not_asked() -> None:
    asked, ask = asker({"error": "busy"}, {"mode": "running"})
    answer = request_resume(ask)
    assert asked == ["bridge"] and "the bridge: busy" in answer["error"]
