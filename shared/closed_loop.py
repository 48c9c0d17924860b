"""One contour-following trial in simulation, at the level of contour features.

The loop wires the same pieces the services run, one step at a time: the simulated Gen3 integrates
joint velocities, the touch world gives the true features, the simulated extractor turns them into
15 Hz measurements with noise, latency and drops, the EKF propagates them at 50 Hz from the joint
velocities and corrects them with each measurement, the safety monitor vets the estimate, and the
controller turns it into a twist for the arm.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from shared.controllers import ControlStatus, make_controller
from shared.estimator import EKFConfig, FeatureEKF
from shared.kinematics import Gen3Kinematics
from shared.safety import SafetyConfig, SafetyMonitor, SafetyState
from shared.sim.arm_sim import ArmSimConfig, Push, SimulatedArm
from shared.sim.measurement_sim import FeatureMeasurement, FeatureSensorSim
from shared.sim.metrics import TrialMetrics, trial_metrics
from shared.sim.scenarios import Scenario
from shared.sim.touch_world import TouchReading, TouchWorld
from shared.tactile_model import XI, TactileModel

CONTROL_RATE_HZ = 50.0
ARM_RATE_HZ = 250.0  # joint-velocity integration (the arm's midpoint rule is second order)
# Kinova's "home" posture (tool pointing down in front of the base), the seed of the start IK.
HOME_Q = np.deg2rad([0.0, 15.0, 180.0, 230.0, 0.0, 55.0, 90.0])
# A trial has lost contact when the gel stays off the contour this long [s].
CONTACT_LOSS_S = 0.2


@dataclass(frozen=True)
class TrialSetup:
    scenario: Scenario
    controller: str
    trial: int  # 1-based, as the scenario's push refers to it
    seed: int
    vmax: float  # v_x,max [m/s]
    delayed_update: bool = True  # the EKF applies measurements at their capture time
    controller_overrides: dict = field(default_factory=dict)


@dataclass
class TrialLog:
    """Time series of one trial (one row per 50 Hz control period)."""

    times: list[float] = field(default_factory=list)
    xi_true: list[np.ndarray] = field(default_factory=list)
    xi_estimate: list[np.ndarray] = field(default_factory=list)
    twist: list[np.ndarray] = field(default_factory=list)
    forward_speed_desired: list[float] = field(default_factory=list)
    contact_point: list[np.ndarray] = field(default_factory=list)
    arc_progress: list[float] = field(default_factory=list)
    path_error: list[float] = field(default_factory=list)
    solve_time_s: list[float] = field(default_factory=list)
    safety: list[SafetyState] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "t": np.asarray(self.times),
            "xi_true": np.asarray(self.xi_true).reshape(-1, 4),
            "xi_estimate": np.asarray(self.xi_estimate).reshape(-1, 4),
            "twist": np.asarray(self.twist).reshape(-1, 6),
            "forward_speed_desired": np.asarray(self.forward_speed_desired),
            "contact_point": np.asarray(self.contact_point).reshape(-1, 3),
            "arc_progress": np.asarray(self.arc_progress),
            "path_error": np.asarray(self.path_error),
            "solve_time_s": np.asarray(self.solve_time_s),
        }


@dataclass(frozen=True)
class TrialResult:
    setup: TrialSetup
    metrics: TrialMetrics
    series: dict[str, np.ndarray]
    contour_points: np.ndarray  # the contour in the base frame, for plots
    xi_desired: np.ndarray
    end_reason: str
    wall_time_s: float


class ClosedLoopTrial:
    """A trial that advances one control period per `step()`; `run()` goes to the end."""

    def __init__(self, setup: TrialSetup, model: TactileModel | None = None) -> None:
        self.setup = setup
        self.model = model or TactileModel()
        scenario = setup.scenario
        rng = np.random.default_rng([setup.seed, setup.trial])
        self.object = scenario.build_object()
        self.world = TouchWorld(self.object, self.model)
        self.kinematics = Gen3Kinematics()
        self.controller = make_controller(
            setup.controller, self.model, vmax=setup.vmax, **setup.controller_overrides
        )
        xi_desired = np.asarray(self.controller.config.xi_desired, dtype=float)
        self.start_arc, offsets = scenario.start.sample(rng)
        xi0 = xi_desired + offsets
        T0 = self.world.sensor_pose_for_features(self.start_arc, xi0)
        q0 = self.kinematics.inverse_kinematics(T0, HOME_Q)
        pushes = ()
        if scenario.push is not None and scenario.push.trial in (None, setup.trial):
            p = scenario.push
            pushes = (Push(start_s=p.time_s, duration_s=p.duration_s, velocity=tuple(p.velocity_mps)),)
        self.arm = SimulatedArm(self.kinematics, q0, ArmSimConfig(rate_hz=ARM_RATE_HZ, pushes=pushes))
        self.sensor = FeatureSensorSim(scenario.measurement, self.model, rng)
        self.ekf = FeatureEKF(self.model, EKFConfig(delayed_update=setup.delayed_update))
        self.safety = SafetyMonitor(SafetyConfig())
        self.dt = 1.0 / CONTROL_RATE_HZ
        self.t = 0.0
        self.next_capture = 0.0
        self.pending: list[FeatureMeasurement] = []
        self.reading = self.world.sense(self.arm.sensor_pose())
        if not self.reading.contact:
            raise ValueError(
                f"scenario {scenario.name!r}: the start pose (arc {self.start_arc:.3f} m, "
                f"features {xi0}) has no contact"
            )
        self.followable_length = self._followable_length()
        self.progress = 0.0
        self.no_contact_since: float | None = None
        self.end_reason: str | None = None
        self.log = TrialLog()

    def _followable_length(self) -> float:
        """Arc length to cover: a full loop, or up to where the leading column leaves an open contour."""
        contour = self.object.contour
        if contour.closed:
            return contour.length
        k = self.model.intrinsics
        lead = (max(k.columns) - k.cx) * k.metres_per_pixel  # the leading column's reach ahead of centre
        return max(contour.length - lead - self.start_arc - 1e-3, 1e-3)

    @property
    def done(self) -> bool:
        return self.end_reason is not None

    def _advance_arm(self, t_until: float) -> None:
        """Integrate the arm to t_until, capturing tactile frames at their 15 Hz instants on the way."""
        while self.next_capture <= t_until:
            self.arm.step(self.next_capture)
            reading = self.world.sense(self.arm.sensor_pose(), self.reading)
            measurement = self.sensor.capture(self.next_capture, reading)
            if measurement is not None:
                self.pending.append(measurement)
            self.next_capture = self.sensor.next_capture_time(self.next_capture)
        self.arm.step(t_until)

    def _deliver_measurements(self) -> None:
        ready = [m for m in self.pending if m.available_time <= self.t]
        self.pending = [m for m in self.pending if m.available_time > self.t]
        for m in sorted(ready, key=lambda m: m.capture_time):
            self.safety.frame(m.capture_time, m.contact)
            if not m.contact:
                continue
            if not self.ekf.initialized:
                # The first frame starts the filter at its capture time; it then catches up.
                self.ekf.initialize(m.capture_time, m.y)
                self.ekf.predict(self.t, self.kinematics.sensor_twist(self.arm.q, self.arm.q_dot))
            else:
                self.ekf.update(m.capture_time, m.y)

    def step(self) -> None:
        """One control period: estimate, vet, control, then move the arm to the next period."""
        if self.done:
            return
        nu_measured = self.kinematics.sensor_twist(self.arm.q, self.arm.q_dot)
        if self.ekf.initialized:
            self.ekf.predict(self.t, nu_measured)
        self._deliver_measurements()
        estimate = self.ekf.x if self.ekf.initialized else None
        state = self.safety.check(self.t, estimate)
        twist = np.zeros(6)
        solve_time = 0.0
        v_xd = 0.0
        if state is SafetyState.OK:
            out = self.controller.step(self.t, estimate)
            solve_time, v_xd = out.solve_time_s, out.forward_speed_desired
            if out.status is ControlStatus.OK:
                twist = out.twist
            else:
                state = SafetyState.SOLVER_FAILURE
        self.arm.command_twist(twist)
        self._record(state, estimate, twist, solve_time, v_xd)
        if state not in (SafetyState.OK, SafetyState.WAITING_FOR_CONTACT):
            self.end_reason = f"safety stop: {state.value}"
            return
        self._advance_arm(self.t + self.dt)
        self.t += self.dt
        previous = self.reading
        self.reading = self.world.sense(self.arm.sensor_pose(), previous)
        self._check_progress(previous, self.reading)

    def _record(
        self,
        state: SafetyState,
        estimate: np.ndarray | None,
        twist: np.ndarray,
        solve_time: float,
        v_xd: float,
    ) -> None:
        log = self.log
        log.times.append(self.t)
        log.xi_true.append(self.reading.xi.copy())
        log.xi_estimate.append(estimate[XI].copy() if estimate is not None else np.full(4, np.nan))
        log.twist.append(twist.copy())
        log.forward_speed_desired.append(v_xd)
        log.contact_point.append(self.reading.contact_point.copy())
        log.arc_progress.append(self.progress)
        log.path_error.append(self.reading.path_error)
        log.solve_time_s.append(solve_time)
        log.safety.append(state)

    def _check_progress(self, previous: TouchReading, reading: TouchReading) -> None:
        if reading.contact:
            self.no_contact_since = None
            if previous.contact:
                self.progress += self.world.progress(previous.arc, reading.arc)
        elif self.no_contact_since is None:
            self.no_contact_since = self.t
        if self.no_contact_since is not None and self.t - self.no_contact_since >= CONTACT_LOSS_S:
            self.end_reason = "contact lost"
        elif self.progress >= self.followable_length:
            self.end_reason = "completed"
        elif self.t >= self.setup.scenario.max_duration_s:
            self.end_reason = "time limit"

    def run(self, on_step: Callable[[ClosedLoopTrial], None] | None = None) -> TrialResult:
        start = time.perf_counter()
        while not self.done:
            self.step()
            if on_step is not None:
                on_step(self)
        return self.result(time.perf_counter() - start)

    def result(self, wall_time_s: float) -> TrialResult:
        series = self.log.arrays()
        xi_desired = np.asarray(self.controller.config.xi_desired, dtype=float)
        in_contact = np.all(np.isfinite(series["xi_true"]), axis=1)
        errors = xi_desired - series["xi_true"][in_contact]
        if len(errors) == 0:
            errors = np.full((1, 4), np.nan)
        lost = (
            self.end_reason is not None and self.end_reason != "completed" and self.end_reason != "time limit"
        )
        metrics = trial_metrics(
            times=series["t"][in_contact],
            feature_errors=errors,
            true_delta=series["xi_true"][in_contact][:, 3],
            arc_progress=series["arc_progress"],
            covered_length=self.progress,
            path_errors=series["path_error"][in_contact],
            solve_times_s=series["solve_time_s"][series["solve_time_s"] > 0],
            contour_length=self.followable_length,
            contact_lost=lost,
            dt=self.dt,
        )
        return TrialResult(
            setup=self.setup,
            metrics=metrics,
            series=series,
            contour_points=self.object.contour.points.copy(),
            xi_desired=xi_desired,
            end_reason=self.end_reason or "not finished",
            wall_time_s=wall_time_s,
        )


def run_trial(setup: TrialSetup, model: TactileModel | None = None) -> TrialResult:
    return ClosedLoopTrial(setup, model).run()
