"""`vbt info` and `vbt recover`: look into a recording, and restore one whose logger was killed.

- ``vbt info FILE [--json]``: the channels (topic, message encoding, schema and its encoding,
  messages, rate, first and last log time), the time range, the metadata, any gap in a channel's
  sequence numbers, and whether the file ended cleanly (a summary and footer) or was cut short
  and what was lost. A cut-short file is no error (exit 0): ``ending.clean`` in the JSON says so.
- ``vbt recover FILE -o OUT [--force]``: every message of every complete chunk of FILE, with its
  schemas, channels and metadata, into a new, complete MCAP file OUT (which any reader opens);
  it says how many messages it kept. It never writes over FILE, nor over an existing OUT
  without ``--force``.

Bad input (a missing file, one that is not MCAP, OUT the same as FILE): a one-line message on
stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from datetime import UTC, datetime

from services.commands import add_command
from shared.recording import RecordingError
from shared.recording_info import ChannelInfo, RecordingInfo, info
from shared.recording_recover import recover

NS = 1_000_000_000
SHORT_METADATA = 60  # characters of a metadata value shown inline; longer ones by their size


def _utc(ns: int | None) -> str:
    if ns is None:
        return "-"
    return datetime.fromtimestamp(ns / NS, UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _size(n: int) -> str:
    if n < 1000:
        return f"{n} B"
    value = float(n)
    for unit in ("kB", "MB", "GB", "TB"):
        value /= 1000
        if value < 1000 or unit == "TB":
            break
    return f"{value:.1f} {unit}"


def _rate(channel: ChannelInfo) -> str:
    first, last = channel.first_log_time, channel.last_log_time
    if channel.messages < 2 or first is None or last is None or last <= first:
        return "-"
    return f"{(channel.messages - 1) * NS / (last - first):.1f}"


def _relative(ns: int | None, start: int | None) -> str:
    return "-" if ns is None or start is None else f"{(ns - start) / NS:.3f}"


def format_info(rec: RecordingInfo) -> str:
    """The readable table `vbt info` prints."""
    ending = rec.ending
    lines = [f"{rec.path}  ({_size(rec.size_bytes)}; written by {rec.library or 'an unnamed writer'})"]
    if ending.clean:
        damaged = f", but {len(ending.damaged_chunks)} chunk(s) DAMAGED" if ending.damaged_chunks else ""
        lines.append(f"ending: {ending.detail}{damaged}")
    else:
        lines.append(f"ending: {ending.detail}")
    if not ending.intact:
        parts = [f"{_size(ending.lost_bytes)} of the file unreadable"] if ending.lost_bytes else []
        if not ending.data_end:
            parts.append("what the writer still held when it stopped")
        lost = " and ".join(parts) or "nothing"
        lines.append(f"lost: {lost}; `vbt recover` keeps the rest")
        if ending.torn_start_ns is not None:
            torn = f"logged {_utc(ending.torn_start_ns)} to {_utc(ending.torn_end_ns)}"
            lines.append(f"  the torn chunk's messages, {torn}")
        for d in ending.damaged_chunks:
            logged = f"logged {_utc(d.start_ns)} to {_utc(d.end_ns)}"
            lines.append(f"  a damaged chunk at byte {d.offset} ({logged}), skipped: {d.reason}")
    span = (
        "" if rec.start_ns is None or rec.end_ns is None else f" ({(rec.end_ns - rec.start_ns) / NS:.3f} s)"
    )
    lines.append(
        f"messages: {rec.messages} in {rec.chunks} complete chunk(s), logged {_utc(rec.start_ns)} to "
        f"{_utc(rec.end_ns)}{span}"
    )
    if rec.orphans:
        lines.append(f"messages of no known channel (left out): {rec.orphans}")
    if rec.metadata:
        lines.append("metadata:")
        for name, values in rec.metadata.items():
            shown = []
            for key, value in values.items():
                if len(value) <= SHORT_METADATA and "\n" not in value:
                    shown.append(f"{key} = {value!r}")
                else:
                    shown.append(f"{key}: {_size(len(value.encode()))}")
            lines.append(f"  {name}: {', '.join(shown) or '(empty)'}")
    headers = ("channel", "encoding", "schema", "messages", "rate Hz", "first s", "last s", "missing")
    rows = [
        (
            c.topic,
            c.message_encoding,
            f"{c.schema_name or '-'} ({c.schema_encoding or 'none'})",
            str(c.messages),
            _rate(c),
            _relative(c.first_log_time, rec.start_ns),
            _relative(c.last_log_time, rec.start_ns),
            str(c.missing),
        )
        for c in rec.channels
    ]
    if rows:
        widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
        numeric = {3, 4, 5, 6, 7}

        def line(cells: tuple[str, ...]) -> str:
            return "  ".join(
                cell.rjust(w) if i in numeric else cell.ljust(w)
                for i, (cell, w) in enumerate(zip(cells, widths, strict=True))
            ).rstrip()

        lines += ["", line(headers), *(line(r) for r in rows)]
    else:
        lines.append("no channels")
    gaps = [c for c in rec.channels if c.missing or c.out_of_order]
    if gaps:
        lines.append("")
        lines.append(f"sequence gaps: {rec.missing} message(s) missing")
        for c in gaps:
            where = ", ".join(
                f"{g.missing} after #{g.after} ({_relative(g.log_time, rec.start_ns)} s)" for g in c.gaps[:10]
            )
            more = f", and {c.gap_count - 10} more gaps" if c.gap_count > 10 else ""
            back = f"; {c.out_of_order} out of order (repeated or restarted)" if c.out_of_order else ""
            where = f": {where}" if where else ""
            lines.append(f"  {c.topic}: {c.missing} missing in {c.gap_count} gap(s){where}{more}{back}")
    else:
        lines.append("")
        lines.append("sequence gaps: none")
    return "\n".join(lines)


def _print(text: str) -> int:
    """Print, and end quietly when the reader of a pipe has gone (`vbt info FILE | head`)."""
    try:
        print(text)
        sys.stdout.flush()
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so exit's flush is quiet
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    try:
        rec = info(args.file)
    except RecordingError as error:
        print(f"vbt info: {error}", file=sys.stderr)
        return 2
    return _print(json.dumps(rec.to_dict(), indent=2) if args.json else format_info(rec))


def cmd_recover(args: argparse.Namespace) -> int:
    try:
        result = recover(args.file, args.out, overwrite=args.force)
    except RecordingError as error:
        print(f"vbt recover: {error}", file=sys.stderr)
        return 2
    ending = result.ending
    how = "the input was complete" if ending.intact else f"the input was {ending.detail}"
    if ending.damaged_chunks:
        how += f"; {len(ending.damaged_chunks)} damaged chunk(s) skipped"
    print(
        f"kept {result.messages} messages of {result.chunks} complete chunk(s), "
        f"{result.channels} channel(s), {result.schemas} schema(s), {result.metadata} metadata record(s) "
        f"in {result.out} ({how})"
    )
    if result.orphans:
        print(f"left out {result.orphans} message(s) of channels the file never defined")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register `vbt info` and `vbt recover` on the `vbt` parser."""
    show = add_command(sub, "info")
    show.add_argument("file", help="an MCAP recording")
    show.add_argument("--json", action="store_true", help="print JSON instead of a table")
    show.set_defaults(func=cmd_info)
    rec = add_command(sub, "recover")
    rec.add_argument("file", help="the recording cut short")
    rec.add_argument("-o", "--out", required=True, help="the new, complete MCAP file")
    rec.add_argument("--force", action="store_true", help="overwrite OUT if it exists (never FILE)")
    rec.set_defaults(func=cmd_recover)
