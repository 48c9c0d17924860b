"""The bridge's safety kernel, pure: which commands may move the arm, and the latch that stops it.

:class:`CommandGate` admits a message from the controller only if it comes from the controller's
session the bridge bound to (``Header.sender``, set by the publisher's executor), in that
session's epoch, with a sequence number above the last one admitted on its stream and a stamp
neither older than ``max_age_ns`` (two control periods) nor ahead of the bridge's clock beyond
``future_tolerance_ns``. A binding is made once the graph is ready, to the one live session of
the controller; a later session (a restarted controller) is bound only with a later epoch, and
every rejection is counted by its reason.

:class:`Latch` is the bridge's stop: latched at the controller's STOPPED, at the loss of the
controller's session, at a fault; released, with ``resume = "auto"``, by a RUNNING status of the
bound controller after the latch, and with ``resume = "on_request"`` only when an operator's
resume also came after the latch (a restarted controller never moves the arm by itself). An
operator's stop is released only after an operator's resume, whatever ``resume`` says: the
controller's RUNNING sent before it heard of the stop must not undo it.

Times are nanoseconds on the bridge's clock; nothing here reads a clock.
"""

from __future__ import annotations

import enum
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from shared.messages import Header


class Rejection(enum.StrEnum):
    UNBOUND = "unbound"  # no controller session is bound (before the graph is ready, after a loss)
    SENDER = "sender"  # not the bound session
    EPOCH = "epoch"  # the bound session's id, another epoch
    SEQUENCE = "sequence"  # not above the last admitted number (a replay, out of order)
    STALE = "stale"  # stamped more than two control periods ago
    FUTURE = "future"  # stamped ahead of the bridge's clock beyond the tolerance


class LatchReason(enum.StrEnum):
    SAFETY_STOP = "safety_stop"  # the controller said STOPPED
    CONTROLLER_LOST = "controller_lost"  # its session token went
    NO_CONTROLLER = "no_controller"  # none (or two) live at graph-ready
    FAULT = "fault"  # a handler on the bridge raised
    OPERATOR = "operator"  # an operator's stop (services/tools/operator.py)


@dataclass(frozen=True)
class Binding:
    sender: str
    epoch: int


class CommandGate:
    """Admits the bound controller's fresh, in-order messages (see the module docstring)."""

    def __init__(self, max_age_ns: int, future_tolerance_ns: int) -> None:
        if max_age_ns <= 0 or future_tolerance_ns < 0:
            raise ValueError(f"need max_age_ns > 0 and future_tolerance_ns >= 0 [ns], got {max_age_ns}")
        self.max_age_ns = max_age_ns
        self.future_tolerance_ns = future_tolerance_ns
        self.binding: Binding | None = None
        self.last_epoch = -1  # the newest epoch ever bound: an older one is never bound again
        self.rejections: Counter[str] = Counter()
        self._last_seq: dict[str, int] = {}  # stream -> last admitted seq

    def bind(self, sessions: Mapping[str, int]) -> Binding | None:
        """Bind to the one live session in ``sessions`` (zid -> epoch) if its epoch is not older
        than any bound before; None (unbound) if there is none, several, or an old one."""
        self.binding = None
        self._last_seq.clear()
        if len(sessions) != 1:
            return None
        ((sender, epoch),) = sessions.items()
        if epoch < self.last_epoch:
            return None
        self.binding = Binding(sender, epoch)
        self.last_epoch = epoch
        return self.binding

    def unbind(self) -> None:
        self.binding = None
        self._last_seq.clear()

    def check(self, stream: str, header: Header, now_ns: int, fresh: bool = True) -> Rejection | None:
        """Why the message on ``stream`` is refused, or None (admitted: its number is kept).
        ``fresh=False`` skips the age check (a stop is honoured however late it comes)."""
        why = self._why(stream, header, now_ns, fresh)
        if why is not None:
            self.rejections[why.value] += 1
            return why
        self._last_seq[stream] = header.seq
        return None

    def _why(self, stream: str, header: Header, now_ns: int, fresh: bool) -> Rejection | None:
        if self.binding is None:
            return Rejection.UNBOUND
        if header.sender != self.binding.sender:
            return Rejection.SENDER
        if header.epoch != self.binding.epoch:
            return Rejection.EPOCH
        last = self._last_seq.get(stream)
        if last is not None and header.seq <= last:
            return Rejection.SEQUENCE
        if header.stamp_ns > now_ns + self.future_tolerance_ns:
            return Rejection.FUTURE
        if fresh and now_ns - header.stamp_ns > self.max_age_ns:
            return Rejection.STALE
        return None


class Latch:
    """The bridge's latched stop (see the module docstring)."""

    def __init__(self, resume: Literal["auto", "on_request"]) -> None:
        if resume not in ("auto", "on_request"):
            raise ValueError(f"resume must be 'auto' or 'on_request', got {resume!r}")
        self.resume = resume
        self.latched = False
        self.reason: LatchReason | None = None
        self.since_ns = 0
        self.count = 0
        self.resume_requested_ns: int | None = None
        self.operator_stop_ns: int | None = None  # the latest operator's stop while latched

    def latch(self, reason: LatchReason, now_ns: int) -> bool:
        """Latch (True if it was not latched before). A latched stop keeps its first reason but a
        later stop restarts the wait for a resume."""
        was = self.latched
        if not was:
            self.reason = reason
            self.count += 1
        self.latched = True
        self.since_ns = now_ns
        if reason is LatchReason.OPERATOR:
            self.operator_stop_ns = now_ns
        return not was

    def request_resume(self, now_ns: int) -> None:
        self.resume_requested_ns = now_ns

    def blocker(self) -> str | None:
        """Why a RUNNING status would not release the latch now (None: it would)."""
        if not self.latched:
            return None
        resumed = self.resume_requested_ns
        if self.resume == "on_request" and (resumed is None or resumed < self.since_ns):
            return f"latched ({self.reason}): waiting for a resume request (vbt resume)"
        if self.operator_stop_ns is not None and (resumed is None or resumed < self.operator_stop_ns):
            return f"latched ({self.reason}): an operator's stop, waiting for a resume request (vbt resume)"
        return None

    def on_running(self, stamp_ns: int) -> bool:
        """The bound controller says RUNNING in a status stamped ``stamp_ns``: release if the
        status is newer than the latch and nothing blocks (True if released)."""
        if not self.latched or stamp_ns <= self.since_ns or self.blocker() is not None:
            return False
        self.latched, self.reason, self.operator_stop_ns = False, None, None
        return True
