"""What a graph may not weaken: the bridge's twist bounds from the task, and the safety settings'
sane limits.

Bounds from the task: the bridge holds v_x within +-vmax (the graph's forward speed) and v_y, v_z,
w_x, w_y, w_z within ``bridge.vmax_multiples`` times vmax, inside its ``twist_lower``/``twist_upper``
box; so a simulation graph, whose box is the authors' (v_x +-1 m/s), is held to what its task
needs, and a controller gone wrong cannot drive the arm faster than the task ever asks.

Sane limits: a graph that sets a watchdog slower, or a bound wider, than :data:`LIMITS` say is
refused with an error naming the key (and the file's line), unless it says ``unsafe_override =
true`` at its top; the run then reports each waived limit (:func:`waived`) in its log and summary.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError
from pydantic_core import InitErrorDetails, PydanticCustomError

from shared.controllers.base import TwistBounds

if TYPE_CHECKING:
    from services.graph import GraphConfig

# The Gen3's Cartesian speed limits (its 0.5 m/s; 90 deg/s, the most [bridge.kortex] allows the
# tool): no twist bound may exceed them.
ARM_MAX_LINEAR_MPS = 0.5
ARM_MAX_ANGULAR_RAD_S = math.radians(90.0)
# The bridge's box: the authors' (shared.controllers.base.TwistBounds) with v_x within the Gen3's
# speed limit; inside it the graph's vmax holds the bridge tighter still (task_bounds).
BRIDGE_BOX = TwistBounds(
    (-ARM_MAX_LINEAR_MPS, *TwistBounds().lower[1:]), (ARM_MAX_LINEAR_MPS, *TwistBounds().upper[1:])
)
AXES = ("v_x", "v_y", "v_z", "w_x", "w_y", "w_z")
OVERRIDE = "unsafe_override = true"


@dataclass(frozen=True)
class Limit:
    key: str  # the graph's key, dotted
    at_most: float
    unit: str
    why: str
    value: Callable[[GraphConfig], float | None]  # None: the graph has no such setting


def _kortex_timeout(g: GraphConfig) -> float | None:
    return g.bridge.kortex.connection_inactivity_timeout_s if g.bridge.arm == "kortex" else None


LIMITS = (
    Limit(
        "bridge.deadman_s",
        0.5,
        "s",
        "the arm runs on without commands this long",
        lambda g: g.bridge.deadman_s,
    ),
    Limit(
        "controller.safety.max_measurement_age_s",
        1.0,
        "s",
        "the controller moves on a measurement this old",
        lambda g: g.controller.safety.max_measurement_age_s,
    ),
    Limit(
        "controller.safety.max_estimate_periods",
        0.5,
        "s",
        "its periods at controller.rate_hz: the controller moves without an estimate this long",
        lambda g: g.controller.safety.max_estimate_periods / g.controller.rate_hz,
    ),
    Limit(
        "estimator.max_joint_state_age_s",
        1.0,
        "s",
        "the estimator predicts with the arm's motion this old",
        lambda g: g.estimator.max_joint_state_age_s,
    ),
    Limit(
        "estimator.max_future_s",
        1.0,
        "s",
        "a measurement stamped this far ahead is taken",
        lambda g: g.estimator.max_future_s,
    ),
    Limit(
        "bridge.kortex.connection_inactivity_timeout_s",
        1.0,
        "s",
        "the arm runs on this long after the bridge died",
        _kortex_timeout,
    ),
    Limit(
        "controller.vmax_mps",
        ARM_MAX_LINEAR_MPS,
        "m/s",
        "the Gen3's speed limit",
        lambda g: g.controller.vmax_mps,
    ),
)


def graph_vmax(graph: GraphConfig) -> float | None:
    """The graph's vmax [m/s], None where it has none (no controller setting, no scenario) or its
    scenario does not load (that error is reported where the scenario is used)."""
    try:
        return graph.vmax_mps()
    except ValueError:
        return None


def task_bounds(graph: GraphConfig) -> TwistBounds:
    """The bridge's bounds: its box, and within vmax's multiples where the graph has a vmax.
    ValueError if the two leave an axis no range."""
    box = graph.bridge.bounds
    vmax = graph_vmax(graph)
    if vmax is None:
        return box
    reach = (vmax, *(m * vmax for m in graph.bridge.vmax_multiples))
    lower = tuple(max(lo, -r) for lo, r in zip(box.lower, reach, strict=True))
    upper = tuple(min(up, r) for up, r in zip(box.upper, reach, strict=True))
    empty = [AXES[i] for i in range(6) if lower[i] > upper[i]]
    if empty:
        raise ValueError(
            f"bridge: the twist box and vmax {vmax:g} m/s times bridge.vmax_multiples leave "
            f"{', '.join(empty)} no range"
        )
    return TwistBounds(lower, upper)


def _bound_problems(graph: GraphConfig) -> list[tuple[tuple[str, ...], Any, str]]:
    """The twist box past the arm's limits (whatever vmax would hold it to: the box is what is
    left when a graph has no vmax), and a box and vmax that leave an axis no range."""
    out: list[tuple[tuple[str, ...], Any, str]] = []
    box = graph.bridge.bounds
    for key, values in (("twist_lower", box.lower), ("twist_upper", box.upper)):
        for i, axis in enumerate(AXES):
            limit, unit = (ARM_MAX_LINEAR_MPS, "m/s") if i < 3 else (ARM_MAX_ANGULAR_RAD_S, "rad/s")
            if abs(values[i]) > limit:
                text = f"{axis} {values[i]:g} {unit} is beyond the arm's {limit:g} {unit}"
                out.append((("bridge", key), list(values), text))
    try:
        task_bounds(graph)
    except ValueError as error:
        out.append((("bridge", "vmax_multiples"), list(graph.bridge.vmax_multiples), str(error)))
    return out


def problems(graph: GraphConfig) -> list[tuple[tuple[str, ...], Any, str]]:
    """Every setting of ``graph`` past its sane limit: (key path, value, what it weakens)."""
    out: list[tuple[tuple[str, ...], Any, str]] = []
    for limit in LIMITS:
        value = limit.value(graph)
        if value is not None and not value <= limit.at_most:
            out.append(
                (
                    tuple(limit.key.split(".")),
                    value,
                    f"{value:g} {limit.unit} is past the sane limit of {limit.at_most:g} {limit.unit} "
                    f"({limit.why})",
                )
            )
    return out + _bound_problems(graph)


def check(graph: GraphConfig) -> None:
    """ValidationError naming each setting past its limit, unless the graph overrides them."""
    found = problems(graph)
    if not found or graph.unsafe_override:
        return
    raise ValidationError.from_exception_data(
        "GraphConfig",
        [
            InitErrorDetails(
                type=PydanticCustomError(
                    "unsafe_setting",
                    "{text}; `{override}` at the graph's top allows it",
                    {"text": text, "override": OVERRIDE},
                ),
                loc=loc,
                input=value,
            )
            for loc, value, text in found
        ],
    )


def waived(graph: GraphConfig) -> list[str]:
    """What ``unsafe_override`` lets through (for the log and the summary; empty without it)."""
    if not graph.unsafe_override:
        return []
    return [f"{'.'.join(loc)}: {text}" for loc, _, text in problems(graph)]
