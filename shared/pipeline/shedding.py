"""Load shedding for a recorder: when it falls behind, it drops view frames, never raw messages.

A recorder (the logger) gets every message on the bus and writes each raw message to the file,
and beside it, for the Foxglove app, its views; a tactile frame's views (two images, RGB and
depth, converted and written again) are most of that work. On a loaded machine the recorder falls
behind: its messages wait longer between arriving and being recorded (the lag). Past
``shed_after_s`` of lag it stops making the frames' views, in the file and in the live view,
until the lag is back under ``resume_below_s`` (a band, so that it does not flap at the edge); a
raw message is always recorded. So the recorder's own queue (which loses the oldest messages,
raw ones included, when full) does not overflow, and it takes less CPU from the control path
while the machine is busy. Every frame whose views were dropped is counted.

The lag is the recorder's clock now minus the message's arrival time on the same clock (the Zenoh
executor's wall-clock ``received_ns``). A recorder's executor gathers messages into batches for
up to 0.1 s, so a lag of that much is its normal; the default threshold lies well above it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class SheddingConfig:
    """``shed_after_s``: the lag past which frame views are dropped [s] (None: never);
    ``resume_below_s``: the lag under which they are made again [s]."""

    shed_after_s: float | None = 0.3
    resume_below_s: float = 0.15

    def __post_init__(self) -> None:
        s, r = self.shed_after_s, self.resume_below_s
        if not (isinstance(r, int | float) and math.isfinite(r) and r >= 0):
            raise ValueError(f"resume_below_s must be a time >= 0 [s], got {r!r}")
        if s is not None and not (isinstance(s, int | float) and math.isfinite(s) and s > r):
            raise ValueError(f"shed_after_s must be a time above resume_below_s ({r} s) or None, got {s!r}")


class ViewShedder:
    """Call ``shed(lag_s)`` for each frame before making its views: True means drop them."""

    def __init__(self, config: SheddingConfig | None = None) -> None:
        self.config = SheddingConfig() if config is None else config
        self.shedding = False
        self.frames_shed = 0  # frames recorded raw, their views dropped
        self.episodes = 0  # times shedding began
        self.max_lag_s = 0.0  # the largest lag seen

    def shed(self, lag_s: float | None) -> bool:
        """Whether to drop this frame's views, given how long it waited to be recorded [s]
        (None or not a number: unknown, e.g. on simulated time: never dropped)."""
        limit = self.config.shed_after_s
        if lag_s is None or not math.isfinite(lag_s) or limit is None:
            return False
        self.max_lag_s = max(self.max_lag_s, lag_s)
        if not self.shedding and lag_s > limit:
            self.shedding = True
            self.episodes += 1
        elif self.shedding and lag_s < self.config.resume_below_s:
            self.shedding = False
        if self.shedding:
            self.frames_shed += 1
        return self.shedding
