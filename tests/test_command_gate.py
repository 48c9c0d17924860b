"""The bridge's safety kernel in pure form (shared/command_gate.py): whom it obeys, and its latch."""

from __future__ import annotations

from shared.command_gate import CommandGate, Latch, LatchReason, Rejection
from shared.messages import MAX_STAMP_NS, Header

MS = 1_000_000
NOW = 1_800_000_000_000_000_000


def gate() -> CommandGate:
    g = CommandGate(max_age_ns=40 * MS, future_tolerance_ns=20 * MS)
    assert g.bind({"ctl": 5}) is not None
    return g


def header(seq: int, stamp: int = NOW, sender: str = "ctl", epoch: int = 5) -> Header:
    return Header(stamp_ns=stamp, seq=seq, sender=sender, epoch=epoch)


def test_only_the_bound_sessions_fresh_numbered_commands_pass() -> None:
    g = gate()
    assert g.check("twist", header(1), NOW) is None
    assert g.check("twist", header(2, stamp=NOW - 39 * MS), NOW) is None
    cases = [
        (header(3, sender="intruder"), Rejection.SENDER),
        (header(3, sender=""), Rejection.SENDER),
        (header(3, epoch=4), Rejection.EPOCH),
        (header(2), Rejection.SEQUENCE),  # replayed
        (header(1), Rejection.SEQUENCE),  # backward
        (header(3, stamp=0), Rejection.STALE),
        (header(3, stamp=NOW - 41 * MS), Rejection.STALE),
        (header(3, stamp=MAX_STAMP_NS), Rejection.FUTURE),
        (header(3, stamp=NOW + 21 * MS), Rejection.FUTURE),
    ]
    for h, why in cases:
        assert g.check("twist", h, NOW) is why, (h, why)
    assert g.check("twist", header(3), NOW) is None  # none of the refusals used up a number
    assert dict(g.rejections) == {"sender": 2, "epoch": 1, "sequence": 2, "stale": 2, "future": 2}
    # Each stream has its own numbers; a stop is taken however late (fresh=False), never replayed.
    assert g.check("safety", header(1, stamp=NOW - 10**9), NOW, fresh=False) is None
    assert g.check("safety", header(1), NOW, fresh=False) is Rejection.SEQUENCE


def test_binding_needs_one_session_and_never_goes_back_an_epoch() -> None:
    g = CommandGate(40 * MS, 20 * MS)
    assert g.check("twist", header(1), NOW) is Rejection.UNBOUND
    assert g.bind({}) is None and g.bind({"a": 1, "b": 2}) is None
    assert g.bind({"ctl": 5}) is not None
    g.unbind()
    assert g.check("twist", header(1), NOW) is Rejection.UNBOUND
    assert g.bind({"old": 4}) is None  # an earlier epoch than one bound before
    assert g.bind({"new": 6}) is not None
    assert g.check("twist", header(1, sender="new", epoch=6), NOW) is None


def test_on_request_only_a_resume_after_the_latch_then_running_releases() -> None:
    latch = Latch("on_request")
    latch.request_resume(NOW - 5)  # a resume before the stop counts for nothing
    assert latch.latch(LatchReason.CONTROLLER_LOST, NOW)
    assert not latch.on_running(NOW + 1)
    assert latch.blocker() is not None and "vbt resume" in latch.blocker()
    latch.request_resume(NOW + 2)
    assert not latch.on_running(NOW - 1)  # a RUNNING sent before the latch releases nothing
    assert latch.on_running(NOW + 3) and not latch.latched
    assert latch.count == 1


def test_an_operators_stop_waits_for_an_operators_resume_even_with_auto() -> None:
    latch = Latch("auto")
    assert latch.latch(LatchReason.OPERATOR, NOW)
    # The controller's RUNNING, sent before the stop reached it but arriving after the latch:
    # with auto it would release a controller's stop; an operator's holds.
    assert not latch.on_running(NOW + 1) and latch.latched
    assert "operator" in (latch.blocker() or "")
    latch.latch(LatchReason.SAFETY_STOP, NOW + 2)  # then the controller's STOPPED (operator)
    assert not latch.on_running(NOW + 3)
    latch.request_resume(NOW + 4)
    assert latch.on_running(NOW + 5) and not latch.latched
    # Released: a later controller's stop is released by its RUNNING again, as auto says.
    assert latch.latch(LatchReason.SAFETY_STOP, NOW + 6)
    assert latch.on_running(NOW + 7)
    # An operator's stop on a stop already latched for another reason holds it too.
    assert latch.latch(LatchReason.SAFETY_STOP, NOW + 8)
    assert not latch.latch(LatchReason.OPERATOR, NOW + 9)
    assert not latch.on_running(NOW + 10)
    latch.request_resume(NOW + 11)
    assert latch.on_running(NOW + 12)


def test_auto_releases_on_a_running_newer_than_the_latch() -> None:
    latch = Latch("auto")
    assert latch.latch(LatchReason.SAFETY_STOP, NOW)
    assert not latch.latch(LatchReason.FAULT, NOW + 10)  # latched already: the first reason stays
    assert latch.reason is LatchReason.SAFETY_STOP
    assert not latch.on_running(NOW + 5)  # older than the second stop
    assert latch.on_running(NOW + 11)
