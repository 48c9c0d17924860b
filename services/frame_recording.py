"""How the logger stores tactile frames: the biggest stream by far (8 MB/s raw at 15 Hz).

Settings, in the graph's ``[logger]`` table:

- ``frames = "png"`` (the default): each frame packed without loss (``shared/frame_codec.py``: the
  RGB as PNG, the depth map as zlib of its second differences; benchmarks/recording_size.py
  measures the sizes), on a channel whose message
  encoding is ``FRAME_ENCODING``; readers (``shared/recording.py``, `vbt replay`) unpack it to the
  bytes that travelled, so a replay is byte-exact. ``frames = "raw"``: the msgpack as it travelled.
- ``frames_hz``: at most this many frames a second recorded (default 7.5: every second frame of
  the GelSight Mini's 15 Hz, which keeps a simulated run's recording, depth maps included, under
  2 MB per second; a value above the sensor's rate, or None, records every frame); a replay then
  has only those, each byte for byte.
- ``frame_views_hz``: the Foxglove views of the frames (``/sensor/frame/rgb`` and ``/depth``,
  ``foxglove.RawImage``, uncompressed) at most this often in the file (default 0.2 Hz; 0: none;
  None: every frame). The live view, when served, gets every frame whatever this says.
"""

from __future__ import annotations

from typing import Literal

from shared.frame_codec import FRAME_ENCODING, pack
from shared.messages import Message, TactileFrame

NS = 1_000_000_000
FrameStorage = Literal["png", "raw"]


class FramePolicy:
    """Per frame: whether it is recorded, in what bytes, and whether its views go in the file."""

    def __init__(self, frames: FrameStorage, frames_hz: float | None, frame_views_hz: float | None) -> None:
        self.frames = frames
        self._period_ns = None if frames_hz is None else round(NS / frames_hz)
        self._view_period_ns = (
            None if frame_views_hz is None or frame_views_hz == 0 else round(NS / frame_views_hz)
        )
        self._views = frame_views_hz != 0
        self._last_ns: int | None = None
        self._last_view_ns: int | None = None
        self.skipped = 0  # frames not recorded (frames_hz)
        self.raw_bytes = 0  # the recorded frames' bytes as they travelled, and as stored
        self.stored_bytes = 0

    @staticmethod
    def is_frame(model: type[Message] | None) -> bool:
        return model is TactileFrame

    def encoding(self, model: type[Message] | None, default: str) -> str:
        """The message encoding of a stream's channel."""
        return FRAME_ENCODING if self.is_frame(model) and self.frames == "png" else default

    def kept(self, model: type[Message] | None, log_time_ns: int) -> bool:
        """Whether ``store`` will record this message (it changes nothing)."""
        if not self.is_frame(model) or self._period_ns is None or self._last_ns is None:
            return True
        return log_time_ns - self._last_ns >= self._period_ns

    def store(self, model: type[Message] | None, payload: bytes, log_time_ns: int) -> bytes | None:
        """What to write for this message (None: not recorded, counted in ``skipped``)."""
        if not self.is_frame(model):
            return payload
        if not self.kept(model, log_time_ns):
            self.skipped += 1
            return None
        self._last_ns = log_time_ns
        stored = pack(payload) if self.frames == "png" else payload
        self.raw_bytes += len(payload)
        self.stored_bytes += len(stored)
        return stored

    def views_due(self, model: type[Message] | None, log_time_ns: int) -> bool:
        """Whether this message's views go in the file (every message but a frame's: yes)."""
        if not self.is_frame(model):
            return True
        if not self._views:
            return False
        if self._view_period_ns is not None and self._last_view_ns is not None:
            if log_time_ns - self._last_view_ns < self._view_period_ns:
                return False
        self._last_view_ns = log_time_ns
        return True
