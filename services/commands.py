"""Every `vbt` command: the module that defines it and its line in `vbt --help`.

This is the one place where the command line defers imports. `vbt --help` (and `vbt` with a bad
command) reads this table and imports no module of the project; `vbt NAME ...` imports NAME's
module alone, which then imports what it needs at its top (Zenoh, CasADi, torch, matplotlib). A
module registers its commands with :func:`add_command`, so a summary is written here only.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Command:
    module: str  # it has ``add_commands(subparsers)``, which registers this command
    summary: str  # the command's line in `vbt --help`, and its description where it has none


# In the order `vbt --help` lists them; a module's commands together.
COMMANDS: dict[str, Command] = {
    "up": Command(
        "services.supervisor", "run the pipeline: the router and one process per service, supervised"
    ),
    "service": Command("services.service", "run one service of the graph (what `vbt up` starts for each)"),
    "router": Command("services.router", "run the Zenoh router the services connect to"),
    "credentials": Command("services.access", "make the bus's credentials file (access control)"),
    "status": Command("services.tools.status", "each service's liveliness and health on the bus"),
    "resume": Command("services.tools.status", "let the controller move the arm again after a safety stop"),
    "run": Command("services.tools.run", "follow a contour in simulation (one process, simulated time)"),
    "tune": Command("services.tools.tune", "choose a controller's gains by the comparison protocol's search"),
    "experiments": Command(
        "services.tools.experiments", "rerun the paper's simulation findings and write the tables"
    ),
    "contours": Command(
        "services.tools.contours_cli", "generate random contours; check one against the sensor's bounds"
    ),
    "train-segmenter": Command(
        "services.tools.train_segmenter", "train NNaLF's UNet++ segmenter (CPU, or CUDA when there is one)"
    ),
    "dataset": Command("services.tools.perception_cli", "the labelled synthetic tactile dataset"),
    "extract": Command(
        "services.tools.perception_cli", "extract the contour of tactile PNG images (real or simulated)"
    ),
    "eval-extractors": Command(
        "services.tools.perception_cli", "Table I and Figure 7 of the extractors on a dataset"
    ),
    "info": Command(
        "services.tools.recording_cli",
        "what a recording holds: channels, counts, time range, gaps, its ending",
    ),
    "recover": Command(
        "services.tools.recording_cli",
        "restore a recording cut short (a logger killed): every complete chunk",
    ),
    "export": Command(
        "services.tools.ros2_export", "a recording as a ROS 2 bag (rosbag2, MCAP) that `ros2 bag play` plays"
    ),
    "replay": Command(
        "services.tools.replay",
        "publish a recording on the bus (the pipeline runs on it live), or re-run the segmenter and the "
        "estimator on it offline",
    ),
    "report": Command(
        "services.tools.report", "figures, summary.json and a self-contained index.html from recordings"
    ),
    "calibrate-sensor": Command(
        "services.tools.bringup",
        "fit the depth-from-RGB colour model from presses of a ball of known radius (guided)",
    ),
    "identify-contact-band": Command(
        "services.tools.bringup",
        "press slowly onto an edge through the graph's arm and suggest the contact band on delta",
    ),
    "calibrate-mount": Command(
        "services.tools.bringup",
        "fit sensor_in_tool (T_TC) from touches of an edge whose line in the base frame is known",
    ),
}


def add_command(sub: argparse._SubParsersAction, name: str, **kwargs: Any) -> argparse.ArgumentParser:
    """The parser of command ``name`` (one of :data:`COMMANDS`), its summary as its help and, unless
    ``description`` is given, as its description."""
    summary = COMMANDS[name].summary
    kwargs.setdefault("description", summary[0].upper() + summary[1:] + ".")
    return sub.add_parser(name, help=summary, **kwargs)


def modules() -> list[str]:
    """The command modules, in the order of the table."""
    return list(dict.fromkeys(c.module for c in COMMANDS.values()))
