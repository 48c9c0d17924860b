"""A service process's CPU priority: the control path ahead of perception, perception ahead of the
logger and the live views.

Each service's graph section says it (``shared/pipeline/config.py``, ``NodeConfig``): ``sched``
("other", the kernel's fair scheduler, or "fifo" / "rr", its real-time classes at
``rt_priority``) and ``nice`` (-20 to 19, added to the niceness the process inherits; higher
yields the CPU to the others). `vbt service`
applies it at its start (:func:`apply_priority`), before the bus session and the node's threads
exist, so every thread of the process inherits it; the executor reports what the process runs
at in its health answer (:func:`current_priority`), which `vbt status` shows.

What an unprivileged process may do, and what it is given instead (each refusal is a log line,
the service runs on): a real-time class needs CAP_SYS_NICE or an RLIMIT_RTPRIO of at least the
priority (``ulimit -r``; in a container ``cap_add: [SYS_NICE]``): refused, the process stays in
the fair class at its ``nice``. A negative nice needs the same: refused, it stays at 0.

Autogroups: on a kernel with ``kernel.sched_autogroup_enabled`` (most desktop distributions)
the fair scheduler shares the CPU between sessions first, and `vbt up` starts each service in a
session of its own; a nice value then only weighs within the service's own session, i.e. not at
all against the others. So the same nice is written to the session's autogroup
(``/proc/self/autogroup``), which is what weighs between them. Containers are cgroups, the same
story one level up: there the container's CPU weight (compose's ``cpu_shares``) is what counts.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Literal

SchedPolicy = Literal["other", "fifo", "rr"]
AUTOGROUP = Path("/proc/self/autogroup")
_POLICIES: dict[str, int] = {
    name: getattr(os, f"SCHED_{name.upper()}")
    for name in ("other", "fifo", "rr", "batch", "idle")
    if hasattr(os, f"SCHED_{name.upper()}")
}


def _policy_name(policy: int) -> str:
    for name, value in _POLICIES.items():
        if value == policy & 0xFF:  # SCHED_RESET_ON_FORK is a flag above the policy
            return name
    return str(policy)


def apply_priority(
    sched: SchedPolicy, rt_priority: int, nice: int, log: Callable[[str], None] = print
) -> dict[str, int | str]:
    """Put this process (its calling thread, and every thread it starts later) at the graph's
    priority, or as near as it may; each refusal is logged with what it runs at instead. What it
    ended at: :func:`current_priority`'s dict."""
    if sched != "other":
        if not hasattr(os, "sched_setscheduler"):
            log(f"priority: SCHED_{sched.upper()} is not available here: nice {nice} instead")
        else:
            try:
                os.sched_setscheduler(0, _POLICIES[sched], os.sched_param(rt_priority))
            except (PermissionError, OSError) as error:
                why = error.strerror or error
                log(
                    f"priority: SCHED_{sched.upper()} {rt_priority} refused ({why}; it needs "
                    f"CAP_SYS_NICE or `ulimit -r` >= {rt_priority}): nice {nice} instead"
                )
    _set_nice(nice, log)
    return current_priority()


def _set_nice(nice: int, log: Callable[[str], None]) -> None:
    """``nice`` on top of the niceness inherited (an outer `nice -n 10 vbt up` keeps the order)."""
    inherited = os.getpriority(os.PRIO_PROCESS, 0)
    target = max(-20, min(19, inherited + nice))
    if target != inherited:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, target)
        except (PermissionError, OSError) as error:
            log(
                f"priority: nice {target} refused ({error.strerror or error}; a lower niceness needs "
                f"CAP_SYS_NICE): nice {inherited}"
            )
            target = inherited
    # Only a session leader's own group (`vbt up` starts each service in a session of its own):
    # a service started from a shell would renice the shell's whole session.
    if AUTOGROUP.exists() and os.getsid(0) == os.getpid():
        try:
            AUTOGROUP.write_text(f"{target}\n")
        except OSError:
            # Another session's group (a shell's), or a lower value than allowed: the nice alone.
            pass


def current_priority() -> dict[str, int | str]:
    """What this process's calling thread runs at: ``priority.policy`` ("other", "fifo", "rr",
    ...), ``priority.rt`` (the real-time priority, 0 in the fair class), ``priority.nice``, and
    ``priority.autogroup_nice`` where the kernel has autogroups."""
    out: dict[str, int | str] = {"priority.nice": os.getpriority(os.PRIO_PROCESS, 0)}
    if hasattr(os, "sched_getscheduler"):
        out["priority.policy"] = _policy_name(os.sched_getscheduler(0))
        out["priority.rt"] = os.sched_getparam(0).sched_priority
    try:
        text = AUTOGROUP.read_text()  # "/autogroup-42 nice 5"
        out["priority.autogroup_nice"] = int(text.split()[-1])
    except (OSError, ValueError, IndexError):
        pass
    return out


def describe(details: dict[str, object]) -> str:
    """A health answer's priority in a few characters (`vbt status`): "nice 5", "fifo 20"."""
    policy = details.get("priority.policy")
    if policy in ("fifo", "rr"):
        return f"{policy} {details.get('priority.rt')}"
    nice = details.get("priority.nice")
    return "-" if nice is None else f"nice {nice}"
