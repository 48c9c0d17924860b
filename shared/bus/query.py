"""Queries: a service's health, and requests (``vbt resume``) with their msgpack answers."""

from __future__ import annotations

import contextlib

import msgpack
import zenoh

from shared.bus.keys import HEALTH, health_key, request_key, robot_pattern
from shared.bus.session import BusError
from shared.messages import Health, MessageError, decode

# The error reply Zenoh itself gives a query that a queryable matched but did not answer in time
# (a service's own error replies are msgpack maps): no answer, as when none matched.
ZENOH_TIMEOUT = b"Timeout"


def _first_reply(
    session: zenoh.Session, key: str, timeout_s: float
) -> zenoh.Sample | zenoh.ReplyError | None:
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is not None:
            return reply.ok
        if reply.err.payload.to_bytes() != ZENOH_TIMEOUT:
            return reply.err
    return None


def query_health(session: zenoh.Session, robot: str, service: str, timeout_s: float = 1.0) -> Health | None:
    """The service's health; None if nothing answered within ``timeout_s``. MessageError if the
    answer is not a valid :class:`Health`, BusError if it is an error reply."""
    reply = _first_reply(session, health_key(robot, service), timeout_s)
    if reply is None:
        return None
    if isinstance(reply, zenoh.ReplyError):
        raise BusError(f"{service} health: {_error_text(reply.payload.to_bytes())}")
    return decode(Health, reply.payload.to_bytes())


def query_all_health(session: zenoh.Session, robot: str, timeout_s: float = 1.0) -> dict[str, Health]:
    """The health of every service of ``robot`` that answers within ``timeout_s``, by service
    (one query on ``vbt/<robot>/*/health``; answers that are not a valid Health are left out)."""
    answers: dict[str, Health] = {}
    for reply in session.get(robot_pattern(robot, f"*/{HEALTH}"), timeout=timeout_s):
        if reply.ok is None:
            continue
        with contextlib.suppress(MessageError):
            answers[str(reply.ok.key_expr).split("/")[2]] = decode(Health, reply.ok.payload.to_bytes())
    return answers


def request(session: zenoh.Session, robot: str, service: str, name: str, timeout_s: float = 2.0) -> dict:
    """Ask ``service`` for ``name`` (`vbt resume`: ``name = "resume"``); its answer, a dict (one
    with an ``"error"`` key when the service's handler failed). TimeoutError if nothing answered
    within ``timeout_s``, BusError for an error reply or an answer that is not a msgpack map."""
    reply = _first_reply(session, request_key(robot, service, name), timeout_s)
    if reply is None:
        raise TimeoutError(f"no answer from {service!r} to {name!r} within {timeout_s:g} s (is it running?)")
    payload = reply.payload.to_bytes()
    if isinstance(reply, zenoh.ReplyError):
        raise BusError(f"{service} {name}: {_error_text(payload)}")
    try:
        answer = msgpack.unpackb(payload, raw=False)
    except Exception as error:  # msgpack raises several unrelated types for bad bytes
        raise BusError(f"{service} {name}: the answer is not msgpack ({type(error).__name__})") from None
    if not isinstance(answer, dict):
        raise BusError(f"{service} {name}: the answer is a {type(answer).__name__}, not a map")
    return answer


def _error_text(payload: bytes) -> str:
    try:
        answer = msgpack.unpackb(payload, raw=False)
        if isinstance(answer, dict) and "error" in answer:
            return str(answer["error"])
    except Exception:  # not msgpack: show it as text
        pass
    return payload.decode("utf-8", "replace")[:300]


def pack_answer(answer: dict) -> bytes:
    """A request's answer on the wire (msgpack, binary-safe)."""
    return msgpack.packb(answer, use_bin_type=True)
