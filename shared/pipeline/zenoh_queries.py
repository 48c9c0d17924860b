"""A Zenoh node's queryables: its health and its requests, answered in the executor's loop.

Zenoh's threads only queue a query (at most ``MAX_PENDING_QUERIES``; beyond, answered "busy" at
once); the loop answers it between handlers, so the numbers are consistent and a request's
handler runs in the node's thread like every other. Before the loop runs (during ``start``) a
health query is answered ``starting`` from Zenoh's thread without touching the node; once the
executor is closing, every query is answered "stopping". A request's handler that raises is
counted by the node's runner (:meth:`~shared.pipeline.core.NodeRunner.answer`) and answered
``{"error": ...}``. Every query is released once answered (the caller's ``get`` waits until
every instance is).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from shared.bus import pack_answer
from shared.messages import Health, encode
from shared.pipeline.core import NodeRunner

MAX_PENDING_QUERIES = 64  # queries waiting for the loop; beyond, answered "busy" at once

HealthAnswer = Callable[[bool], Health]  # starting -> the health answer


@dataclass(frozen=True)
class PendingQuery:
    kind: str  # "health" or "request"
    name: str  # the request's name ("" for health)
    key: str  # the queryable's key: replies go there (the query's own may be a wildcard)
    query: zenoh.Query


class QueryDesk:
    """The queries waiting for the loop (guarded by ``cond``, which a query notifies), and the
    executor's phase: ``looping`` (the loop answers) and ``closing`` (nobody will)."""

    def __init__(self, cond: threading.Condition, runner: NodeRunner, health: HealthAnswer) -> None:
        self.cond = cond
        self.runner = runner
        self.health = health
        self.looping = False
        self.closing = False
        self._queries: deque[PendingQuery] = deque()

    def on_query(self, kind: str, name: str, key: str, query: zenoh.Query) -> None:
        # On a Zenoh thread: nothing may escape, and the node is not touched here.
        try:
            with self.cond:
                queue_it = not self.closing and len(self._queries) < MAX_PENDING_QUERIES
                # Requests wait for the loop; health before the loop is answered here.
                if queue_it and (self.looping or kind == "request"):
                    self._queries.append(PendingQuery(kind, name, key, query))
                    self.cond.notify_all()
                    return
                answer_now = kind == "health" and not self.looping and not self.closing
            if answer_now:
                self.finish(key, query, encode(self.health(True)))
            else:
                self.finish(key, query, None, "stopping" if self.closing else "busy")
        except BaseException:
            try:
                query.drop()
            except BaseException:
                pass

    def waiting(self) -> bool:
        """Whether queries wait (with ``cond`` held)."""
        return bool(self._queries)

    def take(self) -> list[PendingQuery]:
        """The queries waiting (with ``cond`` held)."""
        queries = list(self._queries)
        self._queries.clear()
        return queries

    def refuse_all(self) -> None:
        """Closing: whatever waits is answered "stopping"."""
        with self.cond:
            pending = self.take()
        for item in pending:
            self.finish(item.key, item.query, None)

    def finish(self, key: str, query: zenoh.Query, payload: bytes | None, error: str = "stopping") -> None:
        """Reply (``payload`` on ``key``, or an error) and release the query."""
        try:
            if payload is None:
                query.reply_err(pack_answer({"error": error}))
            else:
                query.reply(key, payload)
        except Exception as e:
            self.runner.note(f"answering {key}: {type(e).__name__}: {e}")
        finally:
            try:
                query.drop()
            except Exception:
                pass

    def answer(self, item: PendingQuery) -> None:
        """One query, in the loop's thread."""
        if item.kind == "health":
            try:
                payload = encode(self.health(False))
            except Exception as error:  # a bug here must not end the node
                self.runner.fault(
                    "handler_errors", f"health answer failed: {type(error).__name__}: {error}", error
                )
                self.finish(item.key, item.query, None, "health answer failed")
                return
            self.finish(item.key, item.query, payload)
            return
        answer = self.runner.answer(item.name)
        try:
            payload = pack_answer(answer)
        except Exception as error:  # an answer the wire does not carry
            text = f"on_request({item.name!r}) raised {type(error).__name__}: {error}"
            self.runner.fault("handler_errors", text, error)
            payload = pack_answer({"error": f"{type(error).__name__}: {error}"})
        self.finish(item.key, item.query, payload)
