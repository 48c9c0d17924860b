"""Where a measured figure comes from: the machine, the code and the command that measured it.

Every figure the docs quote is written by the command that measured it (``vbt experiments``,
``benchmarks/*.py --write``), under the header :func:`provenance_header` makes, and every benchmark
prints :func:`machine_info` in its JSON line, so that a figure always says on what it was measured.
:func:`write_section` replaces one marked block of a Markdown page, so that several commands can
write their figures into one page without touching each other's.
"""

from __future__ import annotations

import datetime as dt
import os
import platform
import re
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

# The packages whose versions move the figures (solvers, inference, transport, encoding).
KEY_PACKAGES = (
    "numpy",
    "casadi",
    "torch",
    "onnxruntime",
    "eclipse-zenoh",
    "opencv-python-headless",
    "msgpack",
    "mcap",
    "pydantic",
)

# git finds the checkout from this module's folder upwards (an installed copy has none: "unknown").
_HERE = Path(__file__).resolve().parent


def git_commit() -> str:
    """The commit the code runs from: ``VBT_GIT_COMMIT`` (an image built without .git sets it),
    else ``git rev-parse HEAD`` of this checkout with ``-dirty`` for uncommitted changes, else
    "unknown"."""
    given = os.environ.get("VBT_GIT_COMMIT", "").strip()
    if given:
        return given
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=_HERE, capture_output=True, text=True, timeout=5, check=False
        )
        if head.returncode != 0 or not head.stdout.strip():
            return "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=_HERE,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    commit = head.stdout.strip()
    return commit + ("-dirty" if dirty.returncode == 0 and dirty.stdout.strip() else "")


def cpu_model() -> str:
    """The CPU's model name as the kernel reports it (``platform.processor()`` where there is no
    /proc/cpuinfo)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def package_versions(names: tuple[str, ...] = KEY_PACKAGES) -> dict[str, str]:
    """Installed version of each package that is installed (the others are left out)."""
    found: dict[str, str] = {}
    for name in names:
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            continue
    return found


def machine_info() -> dict[str, object]:
    """What a benchmark's JSON line carries about where it ran: UTC date and time, commit, CPU
    model, cores (the machine's and those this process may use), the 1-minute load average, Python
    and the key packages' versions."""
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count() or 0
    try:
        load = round(os.getloadavg()[0], 2)
    except OSError:
        load = None
    return {
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "commit": git_commit(),
        "cpu": cpu_model(),
        "cores": os.cpu_count() or 0,
        "usable_cores": usable,
        "load_1min": load,
        "python": platform.python_version(),
        "packages": package_versions(),
    }


def provenance_header(command: str, info: dict[str, object] | None = None) -> str:
    """The Markdown lines that stand above a measured figure: the command that wrote it and
    :func:`machine_info` (measured now unless given)."""
    info = machine_info() if info is None else info
    packages = ", ".join(f"{k} {v}" for k, v in dict(info["packages"]).items())  # type: ignore[call-overload]
    load = "unknown" if info["load_1min"] is None else info["load_1min"]
    return (
        f"*Written by `{command}` on {info['date']}, commit {str(info['commit'])[:12]}: "
        f"{info['cpu']}, {info['cores']} cores ({info['usable_cores']} usable), load {load}; "
        f"Python {info['python']}, {packages}.*\n"
    )


_MARK = "<!-- {} {} -->"


def write_section(
    path: str | Path, name: str, body: str, command: str, info: dict[str, object] | None = None
) -> Path:
    """Write ``body`` under a provenance header for ``command`` between the markers
    ``<!-- BEGIN name -->`` and ``<!-- END name -->`` of the Markdown page ``path``: the block is
    replaced where it stands, or appended to the page (made if missing); the rest of the page is
    kept byte for byte. ``info``: the machine the figures were measured on, when they were saved
    by an earlier run (default: this one, now)."""
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise ValueError(f"section name {name!r}: letters, digits, '_', '.' and '-' only")
    path = Path(path)
    begin, end = _MARK.format("BEGIN", name), _MARK.format("END", name)
    block = f"{begin}\n{provenance_header(command, info)}\n{body.rstrip()}\n{end}"
    text = path.read_text() if path.exists() else ""
    start = text.find(begin)
    if start >= 0:
        stop = text.find(end, start)
        if stop < 0:
            raise ValueError(f"{path}: {begin} has no {end}")
        text = text[:start] + block + text[stop + len(end) :]
    else:
        text = (text.rstrip() + "\n\n" if text.strip() else "") + block + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path
