"""The recordings a report reads: the logger's MCAP files, and the runs they make.

Files with the same graph in their metadata whose log times and sequence numbers carry on from
one another are one run (a rotation, a logger restart); a file whose clock went back (a new
simulated trial) or whose every stream numbered from scratch (a new pipeline) starts another.
Only the pipeline's raw channels are kept, and a tactile frame's data is dropped (counted, not kept).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from shared.frame_codec import FRAME_ENCODING
from shared.recording import RecordedMessage, RecordingReader
from shared.recording_info import RecordingInfo, info

MESSAGE_ENCODING = "msgpack"  # the raw channels' (services/logger.py)
FRAME_SCHEMA = "TactileFrame"  # large and of no use to the figures: counted, not kept


class ReportError(ValueError):
    """Input a report cannot be made from (the reason in the text)."""


@dataclass
class RecordingFile:
    path: Path
    info: RecordingInfo
    metadata: dict[str, str]  # name -> value
    streams: dict[str, list[RecordedMessage]]  # "service/stream" -> messages, frames without data

    @property
    def key(self) -> str:
        return self.metadata.get("graph", "")

    def first_seq(self) -> dict[str, int]:
        return {s: m[0].sequence for s, m in self.streams.items() if m}

    def last_seq(self) -> dict[str, int]:
        return {s: m[-1].sequence for s, m in self.streams.items() if m}


def is_raw(topic: str, encoding: str) -> bool:
    """A channel as the pipeline sent it: ``vbt/<robot>/<service>/<stream>``, msgpack."""
    return (
        encoding in (MESSAGE_ENCODING, FRAME_ENCODING) and topic.startswith("vbt/") and topic.count("/") == 3
    )


def stream_of(topic: str) -> str:
    """``vbt/<robot>/<service>/<stream>`` -> ``service/stream`` (another topic stays whole)."""
    parts = topic.split("/")
    return "/".join(parts[2:]) if len(parts) >= 4 and parts[0] == "vbt" else topic


def read_file(path: Path) -> RecordingFile:
    """One recording (complete or cut short); RecordingError for a missing file or not MCAP."""
    summary = info(path)
    reader = RecordingReader(path)
    streams: dict[str, list[RecordedMessage]] = {}
    for message in reader.messages(unpack_frames=False):  # frames are counted, not looked at
        # The pipeline's own channels only: views beside them (Foxglove's JSON) are derived data.
        if not is_raw(message.topic, reader.channels[message.channel_id].message_encoding):
            continue
        if message.schema_name == FRAME_SCHEMA:
            message = replace(message, data=b"")
        streams.setdefault(stream_of(message.topic), []).append(message)
    metadata = {name: values.get("value", "") for name, values in summary.metadata.items()}
    return RecordingFile(Path(path), summary, metadata, streams)


def _continues(previous: RecordingFile, file: RecordingFile) -> bool:
    """Whether ``file`` carries on ``previous``'s run (rotation or a logger restart)."""
    if file.key != previous.key:
        return False
    start, end = file.info.start_ns, previous.info.end_ns
    if start is not None and end is not None and start < end - 1_000_000_000:
        return False  # the clock went back: another (simulated) run
    before, after = previous.last_seq(), file.first_seq()
    common = set(before) & set(after)
    # Every stream numbered from scratch: every publisher started again, a new pipeline.
    return not common or any(after[s] > before[s] for s in common)


def group_runs(files: Sequence[RecordingFile]) -> list[list[RecordingFile]]:
    """Files in runs (see the module docstring), each run's files in log-time order."""
    ordered = sorted(files, key=lambda f: (f.key, f.info.start_ns if f.info.start_ns is not None else 0))
    runs: list[list[RecordingFile]] = []
    for file in ordered:
        for run in runs:
            if _continues(run[-1], file):
                run.append(file)
                break
        else:
            runs.append([file])
    return runs


def expand_paths(paths: Sequence[str | Path]) -> list[Path]:
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise ReportError(f"{p}: a folder with no .mcap file")
            out.extend(found)
        else:
            out.append(p)
    seen: set[Path] = set()
    unique = []
    for p in out:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique
