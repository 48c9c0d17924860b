"""`vbt replay`: a recording back on the bus, live, or its perception and estimation re-run offline.

Live (``vbt replay FILE [--config GRAPH] [--rate R | --max] [--keys PATTERN ...] [--loop]
[--robot NAME] [--restamp]``): joins the bus as a tool of the graph (``config/sim.toml`` by
default: its ``[bus]``) and publishes every recorded message on its key
``vbt/<robot>/<service>/<stream>`` (the robot of the recording's graph, or ``--robot``), the
payload byte for byte as it travelled, in the recorded order (log time, the logger's receive time)
and with the recorded gaps between log times, divided by ``--rate`` (``--max``: no gaps). Frames
go with DROP congestion as the sensor sends them (a subscriber that cannot keep up loses some),
everything else as its kind travels (``shared.bus.STREAM_QOS`` by the message type: twists at
real-time priority, states at data-high, neither dropped). ``--keys`` keeps only the keys matching
one of the patterns (Zenoh's ``*`` and ``**``; a full key ``vbt/...`` or, shorter,
``service/stream`` under the robot: ``sensor/frame``, ``bridge/*``); ``--loop`` starts again from
the beginning; Ctrl-C or SIGTERM ends it within a second.

The rest of the pipeline runs on the replay live, for example:

    vbt up --only router,segmenter,estimator,controller &
    vbt replay runs/up-s-shape-vbt-mpc/sim-0.mcap --keys sensor/frame bridge/joint_state \\
        bridge/applied_twist --restamp

Commands: the keys that move an arm (the controller's twist and safety, a resume) are left out
unless ``--allow-commands``, and even then the replay refuses to start, or stops, while a bridge
of the robot is alive on the bus (services/tools/replay_guard.py).

Replay only the streams of services that do not run (the live ones publish their own; the
command warns when a replayed key belongs to a service that is alive). Stamps: a payload keeps its
recorded stamps, which the segmenter carries through as they are; but the estimator and the
controller compare stamps with their own clock and ignore a joint state of a past run.
``--restamp`` (at ``--rate 1`` only) shifts every stamp of every message (the header's and the
``*_ns`` fields) by one offset per pass, so that the first message is stamped when it is replayed
and each keeps its recorded age; the payloads then differ from the recorded ones in those numbers
only, and in their header's sender: the replay stands in for each recorded service that is not
alive (its session token, its session named as the sender, numbered on across passes), so that
live services take what it plays as they would the service's; without ``--restamp`` the bytes are
the recorded ones, whose senders are long gone, and no live service takes them. Within one burst
of messages (the same log time, or ``--max``) Zenoh's priorities may let a twist overtake a state
sent just before it; each key's order is always the recorded one.

Offline (``vbt replay FILE --rerun segmenter,estimator --out DIR [--config GRAPH]``): builds
the named services (the segmenter, the estimator or both) from the recording's graph (or
``--config``: another segmenter method, NNaLF weights, EKF noise) and runs them the in-process
executor's way, as fast as the CPU allows: on a simulated clock, each recorded input (frames and
joint states; the recorded measurements for an estimator re-run without its segmenter) delivered
at its recorded log time, deliveries before timers at one instant, the estimator's timer on the
recorded estimates' grid. A new measurement reaches the estimator when the recorded one of the
same frame did (else after the recorded median capture-to-arrival latency). Writes
``DIR/summary.json`` and ``DIR/diff.csv``: per output stream, how the new outputs differ from the
recorded ones, matched by capture stamp (measurements) or stamp (estimates): counts, contact
agreement, median, p95 and max of the absolute differences of s1, s2, xi (and the estimate's xi).

This module is the command; the recording is read by ``shared/recording.py``
(services/tools/replay_recording.py: what a replay takes from it), the live replay is
services/tools/replay_live.py, the re-run services/tools/rerun.py and its comparison
services/tools/rerun_compare.py.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from services.commands import add_command
from services.graph import load_graph
from services.tools.replay_live import replay_live, zenoh_text
from services.tools.replay_recording import ReplayError, recorded_robot, recording_graph
from services.tools.rerun import parse_rerun, rerun
from services.tools.rerun_compare import rerun_summary, write_diff_csv
from shared.bus import BusError, OpenCancelledError
from shared.pipeline.config import check_robot_name
from shared.recording import read_index

BAD_INPUT = 2
MAX_FAULTS_SAID = 5  # handler faults of a re-run listed on stderr (all of them in summary.json)


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "replay",
        # The module's docstring but its first and last paragraphs, in plain quotes.
        description=__doc__.split("\n\n", 1)[1].rsplit("\n\n", 1)[0].replace("``", "'"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", metavar="FILE", help="an MCAP recording (the logger's)")
    p.add_argument(
        "--config",
        default=None,
        help="the graph: live, the bus to join (default config/sim.toml); --rerun, the services' "
        "settings (default: the recording's graph)",
    )
    pace = p.add_mutually_exclusive_group()
    pace.add_argument(
        "--rate", type=float, default=None, help="speed factor: 2 replays twice as fast (default 1)"
    )
    pace.add_argument("--max", action="store_true", help="as fast as possible")
    p.add_argument(
        "--keys",
        nargs="+",
        default=None,
        metavar="PATTERN",
        help="only the keys matching one of these (Zenoh's * and **; 'vbt/...', or 'service/stream' "
        "under the robot)",
    )
    p.add_argument("--loop", action="store_true", help="start again from the beginning at the end")
    p.add_argument("--robot", default=None, help="the robot to publish as (default: the recording's)")
    p.add_argument(
        "--restamp",
        action="store_true",
        help="shift the stamps so the first message is stamped now (for a live estimator or controller)",
    )
    p.add_argument(
        "--allow-commands",
        action="store_true",
        help="replay the command keys (twist, safety, resume) too; refused while a bridge is alive",
    )
    p.add_argument(
        "--rerun",
        default=None,
        metavar="SERVICES",
        help="offline: re-run these (segmenter, estimator, comma-separated) on the recorded inputs",
    )
    p.add_argument("--out", default=None, help="--rerun: where summary.json and diff.csv go")
    p.set_defaults(func=cmd_replay)


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def cmd_replay(args: argparse.Namespace) -> int:
    try:
        live_options = [
            name
            for name, given in (
                ("--rate", args.rate is not None),
                ("--max", args.max),
                ("--keys", args.keys is not None),
                ("--loop", args.loop),
                ("--robot", args.robot is not None),
                ("--restamp", args.restamp),
                ("--allow-commands", args.allow_commands),
            )
            if given
        ]
        if args.rerun is not None:
            if live_options:
                raise ReplayError(
                    f"--rerun runs offline: {', '.join(live_options)} belong to the live replay"
                )
            if args.out is None:
                raise ReplayError("--rerun needs --out DIR (where summary.json and diff.csv go)")
            return _cmd_rerun(args)
        if args.out is not None:
            raise ReplayError("--out is for --rerun; the live replay writes nothing")
        rate = None if args.max else (1.0 if args.rate is None else args.rate)
        if rate is not None and not (math.isfinite(rate) and rate > 0):
            raise ReplayError(f"--rate must be a positive number, got {args.rate:g}")
        recording = read_index(args.file)
        graph = load_graph(args.config)
        robot = check_robot_name(args.robot or recorded_robot(recording) or graph.robot)
        stats = replay_live(
            recording,
            graph,
            robot,
            args.keys,
            rate,
            args.loop,
            args.restamp,
            say=_say,
            allow_commands=args.allow_commands,
        )
    except ValueError as error:  # ReplayError, RecordingError, a bad graph, a bad robot name
        _say(f"vbt replay: {error}")
        return BAD_INPUT
    except OpenCancelledError:
        _say("vbt replay: interrupted while joining the bus")
        return 0
    except BusError as error:
        _say(f"vbt replay: {zenoh_text(error)}")
        return 1
    late = (
        f"; late by median {1e3 * float(np.median(stats.lateness_s)):.2f} ms, "
        f"p99 {1e3 * float(np.percentile(stats.lateness_s, 99)):.2f} ms"
        if stats.lateness_s
        else ""
    )
    _say(
        f"{'interrupted: ' if stats.interrupted else ''}replayed {stats.messages} messages "
        f"({stats.bytes / 1e6:.2f} MB) on {len(stats.published)} keys in {stats.elapsed_s:.2f} s"
        f"{f', {stats.passes} passes' if stats.passes > 1 else ''}{late}"
    )
    return 0


def _cmd_rerun(args: argparse.Namespace) -> int:
    services = parse_rerun(args.rerun)
    recording = read_index(args.file)
    if args.config is not None:
        graph, source = load_graph(args.config), str(Path(args.config))
    else:
        graph, source = recording_graph(recording), "the recording's"
    out = Path(args.out)
    result = rerun(recording, graph, services, show_progress=sys.stderr.isatty())
    summary = rerun_summary(result, recording.path, graph, source)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    write_diff_csv(summary, out / "diff.csv")
    fps = summary["frames_per_second"]
    _say(
        f"re-ran {', '.join(services)} on {summary['recording_span_s']:.2f} s of recording in "
        f"{result.wall_time_s:.2f} s ({summary['speed_x']:.1f} x real time"
        + (f", {fps:.1f} frames/s" if fps else "")
        + ")"
    )
    for stream, report in summary["streams"].items():
        _say(f"  {stream}: {_report_line(report)}")
    for fault in result.faults[:MAX_FAULTS_SAID]:
        _say(f"  a handler raised: {fault}")
    if len(result.faults) > MAX_FAULTS_SAID:
        _say(f"  ... {len(result.faults) - MAX_FAULTS_SAID} more handler faults in summary.json")
    _say(f"results in {out}/summary.json and {out}/diff.csv")
    return 0


def _report_line(report: dict[str, Any]) -> str:
    """One stream's comparison in a line: counts, agreement, the median differences of xi."""
    agreement_of = "contact" if "contact" in report else "initialized"
    agreement = report[agreement_of]["agreement"]
    text = f"{report['rerun']} new, {report['recorded']} recorded, {report['matched']} matched"
    if agreement is not None:
        text += f", {agreement_of} agrees on {100 * agreement:.1f} %"
    scale = {"m": (1e3, "mm"), "rad": (1e3, "mrad"), "px": (1.0, "px")}
    medians = [
        f"{name} {s['median'] * scale[s['unit']][0]:.3g} {scale[s['unit']][1]}"
        for name, s in report["abs_diff"].items()
        if name.startswith("xi_") and s["n"]
    ]
    return text + (f"; median |difference|: {', '.join(medians)}" if medians else "")
