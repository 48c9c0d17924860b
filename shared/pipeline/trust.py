"""Whom an input is taken from: the checks every subscriber makes of a decoded message's header,
pure (numbers in, a verdict out).

A message names its publisher's session (``Header.sender``, its Zenoh id) and that service's epoch
(``Header.epoch``), both set by the publisher's executor; the receiver knows the live sessions of
each service from their session tokens (``shared.bus.SessionWatcher``). A message is taken only
from the one live session of the service its key names, in that session's epoch, stamped at most
``FUTURE_TOLERANCE_NS`` ahead of the receiver's clock, and numbered above the last one taken from
that session on that stream.
"""

from __future__ import annotations

from collections.abc import Mapping

from shared.messages import Header
from shared.pipeline.node import FUTURE_TOLERANCE_NS, NS


def untrusted_sender(service: str, live: Mapping[str, int], header: Header) -> tuple[str, str] | None:
    """Why a message said to be from ``service`` is not taken (reason, text), given the service's
    live sessions (zid -> epoch); None if it comes from the one live session, in its epoch."""
    if not live:
        return "no_session", f"no live session of {service!r}: whom to trust is unknown"
    if len(live) > 1:
        return "sender", f"{len(live)} live sessions of {service!r}: whom to trust is unknown"
    ((zid, epoch),) = live.items()
    if header.sender != zid:
        return "sender", f"sent by {header.sender[:32]!r}, not by {service!r} ({zid})"
    if header.epoch != epoch:
        return "epoch", f"epoch {header.epoch} of {service!r}, whose session's is {epoch}"
    return None


def input_problem(
    service: str, live: Mapping[str, int], header: Header, now_ns: int
) -> tuple[str, str] | None:
    """Why an input said to be from ``service`` is refused (reason, text), or None: it comes from
    the service's one live session, in its epoch, stamped at most FUTURE_TOLERANCE_NS ahead of
    ``now_ns`` (the receiver's clock). What every executor's input and the supervisor check."""
    why = untrusted_sender(service, live, header)
    if why is None and header.stamp_ns > now_ns + FUTURE_TOLERANCE_NS:
        why = "future_stamp", f"stamped {(header.stamp_ns - now_ns) / NS:.3g} s ahead of this clock"
    return why


class SequenceCheck:
    """Per stream: the numbers of one sender's session must increase (a replay, or a message
    overtaken by a later one, is refused). A new session or epoch starts afresh."""

    def __init__(self) -> None:
        self._last: dict[str, tuple[str, int, int]] = {}  # stream -> (sender, epoch, seq)

    def problem(self, stream: str, header: Header) -> tuple[str, str] | None:
        last = self._last.get(stream)
        if last is not None and last[:2] == (header.sender, header.epoch) and header.seq <= last[2]:
            return "sequence", f"number {header.seq} after {last[2]}: a replay or out of order"
        return None

    def admit(self, stream: str, header: Header) -> None:
        self._last[stream] = (header.sender, header.epoch, header.seq)
