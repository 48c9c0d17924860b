"""One simulated trial's set-up and its result: where the arm starts, which push it gets, what the
referee reports at the end.

The start of trial ``trial`` of a scenario with seed ``seed`` is drawn from the scenario's start
perturbation with the generator ``default_rng([seed, trial])``: the contour arc and the offsets
from the desired features, turned into a sensor pose by the touch world and into joint angles by
the Gen3's inverse kinematics from the home posture. The sim bridge starts its arm there, and the
referee scores the trial from there; the same seed and trial give the same start everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.kinematics import Gen3Kinematics
from shared.sim.arm_sim import Push
from shared.sim.metrics import TrialMetrics
from shared.sim.scenarios import Scenario
from shared.sim.touch_world import TouchWorld

# Kinova's "home" posture (tool pointing down in front of the base), the seed of the start IK.
HOME_Q = np.deg2rad([0.0, 15.0, 180.0, 230.0, 0.0, 55.0, 90.0])


@dataclass(frozen=True)
class TrialStart:
    arc: float  # where along the contour the trial starts [m]
    xi: np.ndarray  # the features the sensor starts at (desired + offsets)
    T_BC: np.ndarray  # the sensor pose
    q: np.ndarray  # the arm's joint angles [rad]


def trial_start(
    scenario: Scenario,
    world: TouchWorld,
    trial: int,
    seed: int,
    xi_desired: np.ndarray,
    kinematics: Gen3Kinematics | None = None,
) -> TrialStart:
    """The start of one trial (see the module docstring); ValueError if it has no contact."""
    if trial < 1:
        raise ValueError(f"trials are numbered from 1, got {trial}")
    rng = np.random.default_rng([seed, trial])
    arc, offsets = scenario.start.sample(rng)
    xi0 = np.asarray(xi_desired, dtype=float) + offsets
    T0 = world.sensor_pose_for_features(arc, xi0)
    kin = kinematics or Gen3Kinematics()
    q0 = kin.inverse_kinematics(T0, HOME_Q)
    reading = world.sense(kin.sensor_pose(q0))
    if not reading.contact:
        raise ValueError(
            f"scenario {scenario.name!r}: the start pose of trial {trial} (arc {arc:.3f} m, "
            f"features {xi0}) has no contact"
        )
    return TrialStart(arc, xi0, T0, q0)


def trial_pushes(scenario: Scenario, trial: int) -> tuple[Push, ...]:
    """The pushes of one trial, timed from the start of its motion."""
    p = scenario.push
    if p is None or not p.applies_to(trial):
        return ()
    return (Push(start_s=p.time_s, duration_s=p.duration_s, velocity=tuple(p.velocity_mps)),)


@dataclass(frozen=True)
class TrialResult:
    """What a finished simulated trial reports (summary.json, the figures)."""

    scenario: str
    controller: str
    trial: int
    seed: int
    vmax: float
    metrics: TrialMetrics
    series: dict[str, np.ndarray]  # one row per referee tick (50 Hz)
    contour_points: np.ndarray  # the contour in the base frame, for plots
    xi_desired: np.ndarray
    end_reason: str
    wall_time_s: float
