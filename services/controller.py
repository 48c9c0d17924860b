"""controller: one of the three contour-following controllers, behind the safety monitor.

On each estimate it asks the safety monitor whether the arm may move (shared/safety.py: contact,
band, fresh measurements, a valid state); if so it runs the controller (VBT-MPC, IBVS or the
decoupled law, by name; with the estimate's curvature, the newest measured corner and the
latency governor's cap on the forward speed and, at a corner, its hold on stale measurements:
shared/controllers/governor.py) and publishes its twist, else a zero twist. Each control step also
publishes the safety state. Its timer (``rate_hz``) catches a silent estimator: no estimate for
three control periods stops the arm within one more. A stop is left automatically in simulation
(``resume = "auto"``) or only on request (``vbt resume``), and only with a measurement in contact
captured after the stop began.

The controller is told the twist the bridge actually applied (after its clamp, or a stop), so a
controller with memory (VBT-MPC's warm start) never builds on a twist the arm did not get.

Inputs: ``estimate`` (FeatureEstimate, estimator/estimate), ``applied_twist`` (AppliedTwist,
bridge/applied_twist). Outputs: ``twist`` (TwistCommand), ``safety`` (SafetyStatus). Requests:
``resume`` and ``stop`` (an operator's, held until a resume).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np
from pydantic import Field

from shared.controllers import CONTROLLERS, Controller, ControlStatus, make_controller
from shared.controllers.corner import CornerObservation
from shared.controllers.gains import load_tuned_overrides
from shared.controllers.governor import LatencyGovernor, LatencyGovernorConfig
from shared.messages import (
    AppliedTwist,
    ControlStatusName,
    FeatureEstimate,
    SafetyStatus,
    ServiceState,
    TwistCommand,
)
from shared.pipeline.config import NodeConfig, Strict
from shared.pipeline.node import FUTURE_TOLERANCE_NS, Emit, Emits, Input, Node, Output, StreamKind
from shared.pipeline.zenoh_executor import run_node
from shared.safety import EstimateView, SafetyConfig, SafetyMode, SafetyMonitor, StopReason, Verdict, assess
from shared.tactile_model import TactileModel

if TYPE_CHECKING:
    from services.graph import GraphConfig

ControllerName = Literal["vbt-mpc", "ibvs", "decoupled"]
assert set(ControllerName.__args__) == set(CONTROLLERS)  # type: ignore[attr-defined]


_SAFETY = SafetyConfig()  # the safety rules' defaults, which the graph's section takes


class SafetySection(Strict):
    """The graph's ``[controller.safety]``: :class:`SafetyConfig` with units in its keys and the
    estimate's age in control periods."""

    contact_band_m: tuple[float, float] = _SAFETY.contact_band
    band_margin_m: float = Field(_SAFETY.band_margin, ge=0.0)
    max_missing_frames: int = Field(_SAFETY.max_missing_frames, ge=1)
    max_measurement_age_s: float = Field(_SAFETY.max_measurement_age_s, gt=0.0)
    max_estimate_periods: int = Field(3, ge=1)  # control periods without an estimate
    # Resuming by itself is for simulation: a graph that does not say so waits for `vbt resume`.
    resume: Literal["auto", "on_request"] = _SAFETY.resume

    def safety_config(self, rate_hz: float) -> SafetyConfig:
        """The safety rules for a controller stepping at ``rate_hz``."""
        return SafetyConfig(
            contact_band=self.contact_band_m,
            band_margin=self.band_margin_m,
            max_missing_frames=self.max_missing_frames,
            max_measurement_age_s=self.max_measurement_age_s,
            max_estimate_age_s=self.max_estimate_periods / rate_hz,
            resume=self.resume,
        )


class LatencyGovernorSection(Strict):
    enabled: bool = True  # false: no cap (the paper's behaviour)
    # Past this latency (capture to control step) the forward speed is capped at vmax times
    # full_speed_latency_s / latency (shared/controllers/governor.py).
    full_speed_latency_s: float = Field(0.1, gt=0.0)
    window_s: float = Field(1.0, gt=0.0)  # the largest latency of this long counts
    # The newest measurement's age (now minus its capture) past which the speed is capped too,
    # at vmax times full_speed_age_s / age; and how far beyond the window's largest latency it
    # may grow before, at a corner, the sensor holds in place until a frame captured after the
    # hold began arrives.
    full_speed_age_s: float = Field(0.2, gt=0.0)
    corner_overdue_s: float = Field(0.15, gt=0.0)


class ControllerNodeConfig(NodeConfig):
    name: ControllerName = "vbt-mpc"
    rate_hz: float = Field(50.0, gt=0.0)
    vmax_mps: float | None = Field(None, gt=0.0, le=1.0)  # None: the scenario's speed
    gains: str | None = None  # a tuned-gains file (vbt tune); None: the shipped ones
    overrides: dict[str, Any] = Field(default_factory=dict)  # the controller's config fields
    safety: SafetySection = SafetySection()
    latency_governor: LatencyGovernorSection = LatencyGovernorSection()


# The stamps of captures an estimate carries: none may be ahead of the controller's clock.
ESTIMATE_STAMPS = (
    "last_contact_stamp_ns",
    "last_measurement_stamp_ns",
    "applied_measurement_stamp_ns",
    "corner_stamp_ns",
)


class ControllerNode(Node):
    service = "controller"
    inputs: ClassVar[Mapping[str, Input]] = {
        "estimate": Input(FeatureEstimate, "estimator/estimate", queue=4),
        "applied_twist": Input(AppliedTwist, "bridge/applied_twist", queue=8),
    }
    outputs: ClassVar[Mapping[str, Output]] = {
        "twist": Output(TwistCommand, StreamKind.COMMAND),
        "safety": Output(SafetyStatus),
    }
    requests = ("resume", "stop")
    control_path = True

    def __init__(self, config: ControllerNodeConfig, controller: Controller) -> None:
        super().__init__(config.rate_hz, config.inputs)
        self.config = config
        self.controller = controller
        self.safety = SafetyMonitor(config.safety.safety_config(config.rate_hz))
        g = config.latency_governor
        on = g.enabled
        self.governor = LatencyGovernor(
            LatencyGovernorConfig(
                g.full_speed_latency_s if on else None,
                g.window_s,
                g.full_speed_age_s if on else None,
                g.corner_overdue_s if on else None,
            )
        )
        self.view: EstimateView | None = None
        self.estimate: FeatureEstimate | None = None
        self.last_measurement_ns: int | None = None  # newest capture applied in a twist
        self.latency_s: float | None = None  # the governor's, at the last step [s]
        self.speed_factor = 1.0  # its cap on the forward speed, a share of vmax
        self.held_steps = 0  # control steps held in place at a corner on stale measurements
        self.steps = 0
        self.stops = 0
        self.solver_failures = 0
        self.future_estimates = 0  # refused: a stamp inside them is ahead of this clock

    def on_input(self, port: str, message: Any, now_ns: int) -> Emits:
        if port == "applied_twist":
            self.controller.note_applied(message.twist)
            return []
        ahead = self._ahead(message, now_ns)
        if ahead is not None:
            # A capture in the future would make every age negative and no staleness fire: the
            # estimate is refused (its silence stops the arm within three periods).
            self.future_estimates += 1
            self.report_error(f"estimate refused: its {ahead} is ahead of this clock")
            return []
        return self._step(now_ns, message)

    @staticmethod
    def _ahead(estimate: FeatureEstimate, now_ns: int) -> str | None:
        """The name of a stamp inside ``estimate`` ahead of ``now_ns`` beyond the tolerance."""
        limit = now_ns + FUTURE_TOLERANCE_NS
        for name in ESTIMATE_STAMPS:
            stamp = getattr(estimate, name)
            if stamp is not None and stamp > limit:
                return name
        return None

    def on_fault(self, reason: str, now_ns: int) -> Emits:
        t = self.seconds(now_ns)
        self.safety.fail(t, StopReason.FAULT)
        return self._publish(now_ns, StopReason.FAULT, np.zeros(6), None)

    def on_timer(self, now_ns: int) -> Emits:
        t = self.seconds(now_ns)
        age = None if self.view is None else t - self.view.received_t
        if age is not None and age <= self.safety.config.max_estimate_age_s:
            return []  # the estimates drive the steps
        verdict = assess(self.safety.config, t, self.view, self.safety.has_run)
        self.safety.update(t, verdict, None)
        return self._publish(now_ns, verdict, np.zeros(6), None)

    def on_request(self, name: str, now_ns: int) -> dict[str, Any]:
        if name == "stop":  # an operator's: the next step publishes STOPPED and a zero twist
            self.safety.operator_stop(self.seconds(now_ns))
            return {"mode": self.safety.mode.value, "stopped": True}
        if name != "resume":
            return super().on_request(name, now_ns)
        t = self.seconds(now_ns)
        self.safety.request_resume(t)
        verdict = assess(self.safety.config, t, self.view, self.safety.has_run)
        last_contact = None if self.view is None else self.view.last_contact_t
        blocker = self.safety.resume_blocker(verdict, last_contact)
        return {
            "mode": self.safety.mode.value,
            "resumes": self.safety.mode is SafetyMode.STOPPED and blocker is None,
            "blocked_by": blocker,
        }

    # --- the control step -------------------------------------------------------------------------

    def _step(self, now_ns: int, estimate: FeatureEstimate) -> Emits:
        t = self.seconds(now_ns)
        contact_ns = estimate.last_contact_stamp_ns
        self.estimate = estimate
        self.view = EstimateView(
            initialized=estimate.initialized,
            x=np.asarray(estimate.x),
            received_t=t,
            last_contact_t=None if contact_ns is None else self.seconds(contact_ns),
            missing_frames=estimate.missing_frames,
        )
        verdict = assess(self.safety.config, t, self.view, self.safety.has_run)
        was_running = self.safety.running
        self.safety.update(t, verdict, self.view.last_contact_t)
        if not self.safety.running:
            return self._publish(now_ns, verdict, np.zeros(6), None)
        if not was_running:
            self.controller.reset()  # a resume: nothing carried over from before the stop
        corner = None
        if estimate.corner is not None and estimate.corner_stamp_ns is not None:
            corner = CornerObservation(np.asarray(estimate.corner), self.seconds(estimate.corner_stamp_ns))
        applied_ns = estimate.applied_measurement_stamp_ns
        self.governor.observe(t, None if applied_ns is None else self.seconds(applied_ns))
        self.latency_s, self.speed_factor = self.governor.latency(t), self.governor.factor(t)
        speed_limit = self.speed_factor * self.controller.config.vmax
        # At a corner the previous step tracked (this step's tracking needs the twist decided).
        hold = self.governor.hold(t, self.controller.corner_in_view)
        out = self.controller.step(
            t, self.view.x, curvature=estimate.curvature, corner=corner, speed_limit=speed_limit, hold=hold
        )
        self.held_steps += hold and self.controller.corner_in_view
        self.steps += 1
        if out.status is not ControlStatus.OK:
            self.solver_failures += 1
            failed = out.status is ControlStatus.SOLVER_FAILURE
            reason = StopReason.SOLVER_FAILURE if failed else StopReason.INVALID_ESTIMATE
            self.safety.fail(t, reason)
            return self._publish(now_ns, reason, np.zeros(6), out)
        return self._publish(now_ns, Verdict.OK, out.twist, out)

    def _publish(self, now_ns: int, verdict: Verdict | StopReason, twist: np.ndarray, out: Any) -> Emits:
        if out is not None and out.status is not ControlStatus.OK:
            status = ControlStatusName(out.status.value)
        else:
            status = ControlStatusName.OK if self.safety.running else ControlStatusName.STOPPED
        estimate = self.estimate
        command = TwistCommand(
            header=self.header(now_ns, "sensor"),
            twist=twist,
            status=status,
            solve_time_s=0.0 if out is None else out.solve_time_s,
            forward_speed_desired=0.0 if out is None else out.forward_speed_desired,
            estimate_stamp_ns=None if estimate is None else estimate.header.stamp_ns,
            measurement_stamp_ns=None if estimate is None else estimate.applied_measurement_stamp_ns,
        )
        safety = SafetyStatus(
            header=self.header(now_ns),
            mode=self.safety.mode,
            reason=self.safety.reason,
            since_ns=max(0, self.stamp(self.safety.since)),
            detail=self._detail(verdict),
        )
        return [Emit("twist", command), Emit("safety", safety)]

    def _detail(self, verdict: Verdict | StopReason) -> str:
        if self.safety.mode is SafetyMode.WAITING:
            return "waiting for the first contact" if verdict is Verdict.WAIT else ""
        if self.safety.mode is not SafetyMode.STOPPED:
            return ""
        last_contact = None if self.view is None else self.view.last_contact_t
        blocker = self.safety.resume_blocker(verdict, last_contact)
        return "" if blocker is None else blocker

    def health_state(self) -> ServiceState:
        return ServiceState.DEGRADED if self.safety.mode is SafetyMode.STOPPED else ServiceState.READY

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        return {
            "controller": self.controller.name,
            "safety": self.safety.mode.value,
            "reason": None if self.safety.reason is None else self.safety.reason.value,
            "steps": self.steps,
            "solver_failures": self.solver_failures,
            "future_estimates": self.future_estimates,
            "vmax_mps": self.controller.config.vmax,
            "latency_s": None if self.latency_s is None else round(self.latency_s, 4),
            "speed_factor": round(self.speed_factor, 3),
            "corner_holds": self.governor.holds,
            "corner_held_steps": self.held_steps,
            "corner_holding": self.governor.holding,
        }


def make_graph_controller(graph: GraphConfig, model: TactileModel) -> Controller:
    """The graph's controller with its tuned gains (shipped or from `gains`), overrides and speed."""
    c = graph.controller
    overrides = {**load_tuned_overrides(c.name, c.gains), **c.overrides}
    overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    return make_controller(c.name, model, vmax=graph.vmax_mps(), **overrides)


def build(graph: GraphConfig, model: TactileModel | None = None) -> ControllerNode:
    return ControllerNode(graph.controller, make_graph_controller(graph, model or TactileModel()))


def main(graph: GraphConfig) -> None:
    run_node(build(graph), graph.robot, graph.bus, graph.nodes)
