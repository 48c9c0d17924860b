"""A Zenoh node's outputs: the transport a :class:`~shared.pipeline.core.NodeRunner` publishes
through in the Zenoh executor.

One :class:`~shared.bus.Publisher` per output stream (its priority from the stream's kind; it
numbers the stream and stamps the session's sender and epoch). An emit with a delay waits here
until it falls due (the executor's loop sleeps until the earliest, ``next_due_ns``, and then
calls ``publish_due``); the runner has checked every emit before it comes here.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable

from shared.bus import Publisher
from shared.messages import Message
from shared.pipeline.core import Clock
from shared.pipeline.node import NS


class ZenohTransport:
    """The node's publishers; an emit with a delay waits here until it falls due."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self.publishers: dict[str, Publisher[Message]] = {}
        self.delayed: list[tuple[int, int, Publisher[Message], Message]] = []  # (due, order, ...)
        self._order = 0

    def publish(self, stream: str, message: Message, delay_s: float) -> None:
        publisher = self.publishers[stream]
        if delay_s > 0:
            self._order += 1
            due = self.clock.now_ns() + round(delay_s * NS)
            heapq.heappush(self.delayed, (due, self._order, publisher, message))
        else:
            publisher.put(message)

    def next_due_ns(self) -> int | None:
        return self.delayed[0][0] if self.delayed else None

    def publish_due(self, failed: Callable[[str, Exception], None]) -> None:
        """Every delayed emit now due; ``failed(key, error)`` for each that could not be sent."""
        now = self.clock.now_ns()
        while self.delayed and self.delayed[0][0] <= now:
            _, _, publisher, message = heapq.heappop(self.delayed)
            try:
                publisher.put(message)
            except Exception as error:
                failed(publisher.key, error)
