"""Load shedding in the logger (shared/pipeline/shedding.py): a frame that waited too long to be
recorded gets no views, in the file or live, until the wait is short again; its raw message is
always recorded, and the logger's health counts the frames shed."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from pydantic import ValidationError

from services.logger import LoggerConfig, LoggerNode
from shared.messages import Header, TactileFrame, TwistCommand, encode
from shared.pipeline.shedding import SheddingConfig, ViewShedder

NS = 1_000_000_000


def test_the_shedder_drops_past_its_threshold_and_comes_back_below_the_lower_one() -> None:
    shedder = ViewShedder(SheddingConfig(shed_after_s=0.3, resume_below_s=0.15))
    lags = [0.05, 0.29, 0.31, 0.2, 0.16, 0.14, 0.31, None, math.nan, 0.01]
    assert [shedder.shed(lag) for lag in lags] == [
        False,
        False,
        True,
        True,
        True,
        False,
        True,
        False,
        False,
        False,
    ]
    assert shedder.frames_shed == 4 and shedder.episodes == 2 and shedder.max_lag_s == pytest.approx(0.31)
    never = ViewShedder(SheddingConfig(shed_after_s=None))
    assert not never.shed(10.0)
    for bad in (
        {"shed_after_s": 0.1, "resume_below_s": 0.2},
        {"resume_below_s": -1.0},
        {"shed_after_s": math.inf},
    ):
        with pytest.raises(ValueError):
            SheddingConfig(**bad)  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        LoggerConfig(shed_views_after_s=0.1, resume_views_below_s=0.2)


def frame_payload(seq: int) -> bytes:
    rng = np.random.default_rng(seq)
    frame = TactileFrame(
        header=Header(stamp_ns=NS + seq, seq=seq),
        rgb=rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
        depth_m=np.full((24, 32), 0.022, np.float32),
    )
    return encode(frame)


def topics(path: Path) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    with path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append(message.sequence)
    return out


def test_a_logger_behind_sheds_the_frames_views_never_a_raw_message(tmp_path: Path) -> None:
    types = {"sensor/frame": TactileFrame, "controller/twist": TwistCommand}
    # Every frame and every view kept (frames_hz, frame_views_hz): only shedding may drop a view.
    node = LoggerNode(
        LoggerConfig(out_dir=str(tmp_path), frames_hz=None, frame_views_hz=None), "r", types, {}
    )
    now = [0]
    node.clock = lambda: now[0]
    node.start(NS)
    # Frame k arrives at NS + k ms and is recorded at NS + k ms + its wait: prompt, then 0.5 s
    # behind (frames 3 to 5), then catching up (0.2 s: still shedding), then prompt again.
    waits_s = [0.01, 0.02, 0.05, 0.5, 0.5, 0.4, 0.2, 0.05, 0.01]
    twist = encode(TwistCommand(header=Header(stamp_ns=NS, seq=0), twist=np.zeros(6)))
    for k, wait in enumerate(waits_s):
        arrival = NS + k * 1_000_000
        now[0] = arrival + round(wait * NS)
        node.on_record("sensor/frame", frame_payload(k), arrival, NS + k, k)
        node.on_record("controller/twist", twist, arrival, NS, k)  # never shed: not a frame
    details = node.health_details()
    node.close()
    recorded = topics(tmp_path / "r-0.mcap")
    assert recorded["vbt/r/sensor/frame"] == list(range(9))  # every raw frame
    assert recorded["vbt/r/controller/twist"] == list(range(9))
    kept = [0, 1, 2, 7, 8]
    assert [s for s in recorded["/sensor/frame/rgb"]] == kept
    assert [s for s in recorded["/sensor/frame/depth"]] == kept
    assert len(recorded["/controller/twist"]) == 9  # only frames' views are shed
    assert details["view_frames_shed"] == 4 and details["shed_episodes"] == 1
    assert details["record_lag_max_s"] == pytest.approx(0.5) and node.messages == 18


def test_without_a_clock_nothing_is_shed(tmp_path: Path) -> None:
    """On simulated time (the one-process executor) the logger has no arrival clock: it keeps up
    by construction, and every frame gets its views."""
    node = LoggerNode(
        LoggerConfig(out_dir=str(tmp_path), frames_hz=None, frame_views_hz=None),
        "r",
        {"sensor/frame": TactileFrame},
        {},
    )
    node.start(NS)
    for k in range(3):
        node.on_record("sensor/frame", frame_payload(k), 0, NS + k, k)  # "arrived" long ago
    node.close()
    assert topics(tmp_path / "r-0.mcap")["/sensor/frame/rgb"] == [0, 1, 2]
    assert node.health_details()["view_frames_shed"] == 0
