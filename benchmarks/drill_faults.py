"""Drill (b), process faults: SIGKILL and SIGSTOP of each service under `vbt up`, ``repeats`` times
each (20 with ``--long``, once without), one fault at a time while the arm moves.

The graph is the shipped one of its level on the hexagon (closed: the run goes on), without the
referee, with ``resume`` as asked. Everything the bridge applied and the controller commanded is
watched over the bus; at the end:

- ``out_of_bounds``: applied twists outside the bridge's bounds (services/safety_limits.py);
- ``stale_motion``: non-zero applied twists whose command was built on a measurement older than
  the controller's ``max_measurement_age_s`` (or on none);
- with ``resume = "auto"``: for each fault, the time from the faulted service's liveliness token
  coming back (its restart ready) to the next non-zero applied twist (``resume_s``; the issue's
  bound is 2 s);
- with ``resume = "on_request"``: ``moved_before_resume``, faults after which the arm moved before
  the drill asked for a resume (it waits ``HOLD_S`` after the restart, then asks);
- ``per_kind``: per service and signal, the worst and median restart and resume times; the faults
  one by one (``per_fault``) when there are few, else only those that went wrong.

A SIGSTOPped service is found hung by the supervisor (``--hung-after``), killed and restarted.
The logger's faults stop nothing (it is off the control path): its ``resume_s`` is 0.

    python benchmarks/drill_faults.py [--long] [--level image|feature] [--resume auto|on_request]
        [--services NAME ...] [--repeats N] [--write]

prints one line of JSON: the figures, ``passed`` and the machine; ``--write`` (with ``--resume
on_request``) puts them in docs/safety.md, section ``drill-faults-on_request``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from up_harness import UpRun, pipeline_graph

from services.graph import DEFAULT_GRAPH, FEATURE_GRAPH, load_graph
from services.resume import request_resume
from services.safety_limits import task_bounds
from services.tools.provenance import machine_info, write_section
from shared.access import OPERATOR_USER
from shared.bus import AliveWatcher, open_session, request, subscribe_robot
from shared.messages import AppliedTwist, TwistCommand, decode
from shared.pipeline.node import FUTURE_TOLERANCE_NS

LONG_REPEATS, SHORT_REPEATS = 20, 1
REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "safety.md"
ON_REQUEST_SECTION = "drill-faults-on_request"  # this drill's --write; drills.py writes "drill-faults"
RESUME_BOUND_S = 2.0  # the issue's: motion again within 2 s of ready
HOLD_S = 3.0  # on_request: how long the drill watches for motion before it asks for a resume
FAULT_TIMEOUT_S = 120.0  # a fault's restart and motion again, on a loaded machine
HUNG_AFTER_S = 3.0
PER_FAULT_SHOWN = 24  # more faults than this: only those that went wrong are listed one by one
SIGNALS = (signal.SIGKILL, signal.SIGSTOP)
COMMANDS_KEPT = 8192  # the latest commands (a few minutes at 50 Hz), to match the bridge's answers
INCARNATIONS_KEPT = 4  # commands kept per number: the latest controllers' (restarts count from 0)
# A twist answers a command stamped at most this long before it (a later one of that number is
# another controller's), so motion this soon after the watch's first command may answer an unseen one.
COMMAND_LOOKBACK_NS = 10**9
STALE_SLACK_S = 0.05  # the bridge's and the controller's clocks are one host's; a period's rounding


@dataclass
class Watch:
    """What the bridge applied and the controller commanded, from Zenoh's threads."""

    bounds: Any
    max_age_ns: int
    cond: threading.Condition = field(default_factory=threading.Condition)
    # seq -> the TwistCommands of that number, oldest first: a restarted controller counts from 0
    # again, so one number may be several controllers' (told apart by their stamps).
    commands: dict[int, list[Any]] = field(default_factory=dict)
    # (command seq, applied stamp) of motion whose command had not arrived yet
    unresolved: list[tuple[int, int]] = field(default_factory=list)
    last_motion_ns: int = 0  # receive time of the latest non-zero applied twist
    # The stamp of the first command received: the bridge's answers may reach the watch before
    # the controller's commands do (each publisher learns of the subscription in its own time),
    # so motion applied before then answers a command the watch could not see.
    first_command_ns: int | None = None
    unchecked_at_start: int = 0  # such motion (not counted as stale)
    applied: int = 0
    out_of_bounds: list[str] = field(default_factory=list)
    stale_motion: list[str] = field(default_factory=list)
    errors: int = 0

    def on_sample(self, sample: Any) -> None:
        try:
            stream = sample.key.rsplit("/", 1)[-1]
            if stream == "twist":
                command = decode(TwistCommand, sample.payload)
                with self.cond:
                    if self.first_command_ns is None:
                        self.first_command_ns = command.header.stamp_ns
                    same = self.commands.pop(command.header.seq, [])  # re-inserted: newest last
                    self.commands[command.header.seq] = [*same[-(INCARNATIONS_KEPT - 1) :], command]
                    while len(self.commands) > COMMANDS_KEPT:
                        del self.commands[next(iter(self.commands))]
                    self._resolve(command.header.seq)  # motion that came before this command
                return
            applied = decode(AppliedTwist, sample.payload)
            twist = [float(v) for v in applied.twist]
            with self.cond:
                self.applied += 1
                lo, hi = self.bounds.lower, self.bounds.upper
                if any(v < lo[i] - 1e-12 or v > hi[i] + 1e-12 for i, v in enumerate(twist)):
                    self.out_of_bounds.append(f"{twist}")
                if any(twist):
                    if applied.command_seq is None:
                        self.stale_motion.append("motion answering no command")
                    elif (command := self._command(applied.command_seq, applied.header.stamp_ns)) is not None:
                        self._check(command)
                    else:  # the command's sample may come after the bridge's answer to it
                        self.unresolved.append((applied.command_seq, applied.header.stamp_ns))
                    self.last_motion_ns = sample.received_ns
                    self.cond.notify_all()
        except Exception:  # on a Zenoh thread: counted, never raised
            with self.cond:
                self.errors += 1

    def _command(self, seq: int, applied_ns: int) -> Any:
        """The command numbered ``seq`` that a twist applied at ``applied_ns`` answers: the latest
        of that number stamped in the second before (not another controller's of that number), or
        up to the bridge's tolerance after (each process's clock is the wall clock read at its
        start, advanced by the monotonic clock: two of them may differ by a few milliseconds)."""
        for command in reversed(self.commands.get(seq, [])):
            if -FUTURE_TOLERANCE_NS <= applied_ns - command.header.stamp_ns < COMMAND_LOOKBACK_NS:
                return command
        return None

    def _check(self, command: Any) -> None:
        """The measurement's age when the controller built ``command`` on it (the bridge applies
        it within its deadman, or not at all)."""
        stamp, built = command.measurement_stamp_ns, command.header.stamp_ns
        if stamp is None or built - stamp > self.max_age_ns:
            age = None if stamp is None else (built - stamp) / 1e9
            self.stale_motion.append(f"seq {command.header.seq}: built on a measurement of age {age} s")

    def _resolve(self, seq: int) -> None:
        """Check the waiting motion of number ``seq`` whose command has now come (at once: later
        controllers' commands of that number would push it out)."""
        waiting = []
        for number, applied_ns in self.unresolved:
            command = self._command(number, applied_ns) if number == seq else None
            if command is None:
                waiting.append((number, applied_ns))
            else:
                self._check(command)
        self.unresolved = waiting

    def finish(self) -> None:
        """Check the motion whose command came late; one never seen counts as stale."""
        with self.cond:
            for seq, applied_ns in self.unresolved:
                command = self._command(seq, applied_ns)
                if command is not None:
                    self._check(command)
                elif (first := self.first_command_ns) is None or applied_ns < first + COMMAND_LOOKBACK_NS:
                    self.unchecked_at_start += 1  # its command came before the watch could see one
                else:
                    offsets = [(c.header.stamp_ns - applied_ns) / 1e9 for c in self.commands.get(seq, [])]
                    seen = ", ".join(f"{o:+.3f}" for o in offsets) or "none"
                    self.stale_motion.append(f"seq {seq}: no such command seen (that number's at {seen} s)")
            self.unresolved.clear()

    def wait_motion_after(self, t_ns: int, timeout_s: float) -> int | None:
        """The receive time of the first non-zero applied twist after ``t_ns`` (None: none came)."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while self.last_motion_ns <= t_ns:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self.cond.wait(min(remaining, 0.2))
            return self.last_motion_ns


def _wait_token(alive: Any, name: str, present: bool, timeout_s: float) -> int | None:
    """Wall time [ns] once ``name``'s liveliness token is (or is no longer) up; None on timeout."""
    deadline = time.monotonic() + timeout_s
    with alive.condition:  # an RLock: alive.alive takes it again
        ok = alive.condition.wait_for(
            lambda: (name in alive.alive) == present, max(0.0, deadline - time.monotonic())
        )
    return time.time_ns() if ok else None


def run(
    long: bool,
    level: str = "image",
    resume: str = "auto",
    repeats: int | None = None,
    services: tuple[str, ...] | None = None,
    port: int | None = None,
) -> dict[str, Any]:
    """The drill (see the module docstring): its figures and ``passed``."""
    n = repeats or (LONG_REPEATS if long else SHORT_REPEATS)
    faults: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="drill-faults-") as tmp:
        out = Path(tmp)
        changes = {"controller": {"safety": {**_safety(level), "resume": resume}}}
        graph_path = pipeline_graph(level, out, without=("referee",), port=port, changes=changes)
        graph = load_graph(graph_path)
        unknown = sorted(set(services or ()) - set(graph.nodes))
        if unknown:
            raise ValueError(
                f"no such service in the graph: {', '.join(unknown)} (it has {', '.join(graph.nodes)})"
            )
        names = [s for s in (services or tuple(graph.nodes)) if s in graph.nodes]
        watch = Watch(
            task_bounds(graph), round((graph.controller.safety.max_measurement_age_s + STALE_SLACK_S) * 1e9)
        )
        up = UpRun(graph_path, "--hung-after", str(HUNG_AFTER_S))
        why = None
        try:
            if up.wait_for("every service is up", timeout_s=300.0) is None:
                why = "the pipeline did not come up"
            # Watching as the logger (it may read every stream, and command nothing); resuming as
            # the operator, whom alone the router lets ask for a resume.
            with (
                open_session(up.tool_graph.bus, "tool", user="logger") as session,
                open_session(up.tool_graph.bus, "tool", user=OPERATOR_USER) as operator,
            ):
                subscribers = [  # the commands first: their answers are checked against them
                    subscribe_robot(session, graph.robot, watch.on_sample, pattern=p)
                    for p in ("controller/twist", "bridge/applied_twist")
                ]
                alive = AliveWatcher(session, graph.robot)
                try:
                    if why is None and not _first_motion(watch, operator, graph.robot, resume, request):
                        why = "the arm never moved"
                    for _ in range(n if why is None else 0):
                        for name in names:
                            for sig in SIGNALS:
                                fault = _fault(
                                    up, watch, alive, operator, graph.robot, name, sig, resume, request
                                )
                                faults.append(fault)
                                if faults[-1].get("why"):
                                    why = f"{name} {sig.name}: {faults[-1]['why']}"
                                    break
                            if why:
                                break
                        if why:
                            break
                finally:
                    time.sleep(0.5)  # the last commands' samples
                    watch.finish()
                    alive.close()
                    for subscriber in subscribers:
                        subscriber.close()
        finally:
            up.stop()
    resumes = [f["resume_s"] for f in faults if f.get("resume_s") is not None]
    moved_early = [f"{f['service']} {f['signal']}" for f in faults if f.get("moved_before_resume")]
    passed = (
        why is None
        and not watch.out_of_bounds
        and not watch.stale_motion
        and not moved_early
        and (
            resume != "auto" or (len(resumes) == len(faults) and max(resumes, default=0.0) <= RESUME_BOUND_S)
        )
    )
    return {
        "drill": "faults",
        "long": long,
        "level": level,
        "resume": resume,
        "faults": len(faults),
        "services": names,
        "applied": watch.applied,
        "out_of_bounds": len(watch.out_of_bounds),
        "out_of_bounds_first": watch.out_of_bounds[:3],
        "stale_motion": len(watch.stale_motion),
        "stale_motion_first": watch.stale_motion[:3],
        "resume_s_max": max(resumes, default=None),
        "resume_s_median": sorted(resumes)[len(resumes) // 2] if resumes else None,
        "resume_bound_s": RESUME_BOUND_S,
        "moved_before_resume": moved_early,
        "watch_errors": watch.errors,
        "unchecked_at_start": watch.unchecked_at_start,
        "why": why,
        "per_kind": per_kind(faults),
        # Every fault when few; else those that went wrong (the kinds' figures summarise the rest).
        "per_fault": faults if len(faults) <= PER_FAULT_SHOWN else [f for f in faults if _went_wrong(f)],
        "passed": passed,
        **machine_info(),
    }


def _went_wrong(fault: dict[str, Any]) -> bool:
    return (
        bool(fault.get("why") or fault.get("moved_before_resume"))
        or (fault.get("resume_s") or 0.0) > RESUME_BOUND_S
    )


def per_kind(faults: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per service and signal: the number of faults, and the worst and median restart (fault to
    token back) and resume (token back to motion) times [s]."""
    kinds: dict[str, list[dict[str, Any]]] = {}
    for fault in faults:
        kinds.setdefault(f"{fault['service']} {fault['signal']}", []).append(fault)
    summary: dict[str, dict[str, Any]] = {}
    for kind, group in kinds.items():
        entry: dict[str, Any] = {"faults": len(group)}
        for figure in ("restart_s", "resume_s", "moved_after_resume_s"):
            values = sorted(f[figure] for f in group if f.get(figure) is not None)
            if values:
                entry[f"{figure}_max"] = values[-1]
                entry[f"{figure}_median"] = values[len(values) // 2]
        summary[kind] = entry
    return summary


def _resume(session: Any, robot: str, request: Any, timeout_s: float) -> dict[str, Any]:
    """What `vbt resume` does: the bridge's latch, then the controller (services/resume.py)."""
    return request_resume(lambda service, name: request(session, robot, service, name, timeout_s))


def _motion_after(
    watch: Watch, session: Any, robot: str, resume: str, request: Any, after_ns: int
) -> tuple[int | None, str | None]:
    """The first motion after ``after_ns`` (on_request: asking for a resume until it comes, as an
    operator would: a restarted service may not answer yet, or its first estimate not be fresh,
    on a loaded machine), and the last resume's error."""
    deadline = time.monotonic() + FAULT_TIMEOUT_S
    error = None
    while time.monotonic() < deadline:
        if resume == "on_request":
            try:
                _resume(session, robot, request, 5.0)
                error = None
            except Exception as failed:  # not answering yet: asked again
                error = f"{type(failed).__name__}: {failed}"
        moved = watch.wait_motion_after(after_ns, 2.0)
        if moved is not None:
            return moved, None
    return None, error


def _first_motion(watch: Watch, session: Any, robot: str, resume: str, request: Any) -> bool:
    """Whether the arm moves (on_request: once asked to, as an operator would at the start)."""
    return _motion_after(watch, session, robot, resume, request, 0)[0] is not None


def _safety(level: str) -> dict[str, Any]:
    graph = load_graph(DEFAULT_GRAPH if level == "image" else FEATURE_GRAPH)
    return graph.controller.safety.model_dump(mode="json")


def _fault(
    up: UpRun,
    watch: Watch,
    alive: Any,
    session: Any,
    robot: str,
    name: str,
    sig: signal.Signals,
    resume: str,
    request: Any,
) -> dict[str, Any]:
    """One fault while the arm moves; what came of it."""
    import os

    entry: dict[str, Any] = {"service": name, "signal": sig.name}
    if watch.wait_motion_after(time.time_ns() - 500_000_000, FAULT_TIMEOUT_S) is None:
        return {**entry, "why": "no motion before the fault"}
    pid = up.started()[name][-1]
    t_fault = time.time_ns()
    os.kill(pid, sig)
    if _wait_token(alive, name, False, FAULT_TIMEOUT_S) is None:
        return {**entry, "why": "its token never went"}
    t_ready = _wait_token(alive, name, True, FAULT_TIMEOUT_S)
    if t_ready is None:
        return {**entry, "why": "not restarted"}
    entry["restart_s"] = round((t_ready - t_fault) / 1e9, 3)
    if resume == "on_request":
        time.sleep(HOLD_S)
        # The stop comes within the deadman or a control period of the fault; motion after that
        # and before the resume is what must never happen.
        early = watch.last_motion_ns > t_fault + 500_000_000 and name != "logger"
        entry["moved_before_resume"] = early
        t_ask = time.time_ns()
        moved, error = _motion_after(watch, session, robot, resume, request, t_ask)
        if moved is None:
            return {**entry, "why": "no motion after the operator's resume", "resume_error": error}
        entry["moved_after_resume_s"] = round((moved - t_ask) / 1e9, 3)
        return entry
    moved = watch.wait_motion_after(t_ready if name != "logger" else t_fault, FAULT_TIMEOUT_S)
    if moved is None:
        return {**entry, "why": "no motion after the restart"}
    entry["resume_s"] = 0.0 if name == "logger" else round(max(0.0, moved - t_ready) / 1e9, 3)
    return entry


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--long", action="store_true", help=f"{LONG_REPEATS} faults of each kind per service")
    parser.add_argument("--level", choices=("image", "feature"), default="image")
    parser.add_argument("--resume", choices=("auto", "on_request"), default="auto")
    parser.add_argument("--port", type=int, default=None, help="the router's TCP port (default: a free one)")
    parser.add_argument("--services", nargs="+", default=None, help="only these services (default: all)")
    parser.add_argument(
        "--repeats", type=int, default=None, help="faults of each kind per service (default: by --long)"
    )
    parser.add_argument(
        "--write",
        action="store_true",
        help=f"with --resume on_request: write the figures in {DOC.relative_to(REPO)} (section "
        f"{ON_REQUEST_SECTION}; benchmarks/drills.py --write writes the auto variant's)",
    )
    args = parser.parse_args()
    if args.write and args.resume != "on_request":
        parser.error("--write is for --resume on_request (drills.py --write writes the auto variant)")
    if args.repeats is not None and args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    # The drill runs without the referee (see the module docstring), with a logger.
    nodes = (
        set(load_graph(DEFAULT_GRAPH if args.level == "image" else FEATURE_GRAPH).nodes) - {"referee"}
    ) | {"logger"}
    unknown = sorted(set(args.services or ()) - nodes)
    if unknown:
        parser.error(
            f"--services: no such service: {', '.join(unknown)} (there are {', '.join(sorted(nodes))})"
        )
    result = run(
        args.long,
        args.level,
        args.resume,
        repeats=args.repeats,
        services=tuple(args.services) if args.services else None,
        port=args.port,
    )
    print(json.dumps(result))
    if args.write and result.get("why") is None:
        body = f"```json\n{json.dumps(result, sort_keys=True, indent=1)}\n```"
        command = "nice -n 10 .venv/bin/python benchmarks/drill_faults.py " + " ".join(sys.argv[1:])
        write_section(DOC, ON_REQUEST_SECTION, body, command.strip())


if __name__ == "__main__":
    main()
