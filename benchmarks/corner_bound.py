"""The least beta error any controller can have at a gentle corner: an optimal-control bound.

Not a test. A planar sensor (x, y, heading psi) passes one corner of ``--corner-deg`` between two
straight rays, driven by (v_x, v_y, w_z) within the controllers' twist bounds (|v_y| <= 0.1 m/s,
|w_z| <= 1 rad/s). What it sees is what the tactile features see: each image column (s1 behind, s2
ahead, at +-L = (column - c_x) / f * delta along the heading) crosses the contour at a lateral
offset, and the chord between the two crossings gives beta = atan((Y2 - Y1) / 2L) and r = cos(beta)
(Y1 + Y2) / 2. IPOPT minimises the integral of (beta / 0.046)^2 + (r / 0.48 mm)^2 (the paper's
RMSE as the yardsticks) from 10 mm before the vertex to 10 mm after it, with the sensor knowing
the corner perfectly in advance, so no controller can do better:

- at a constant forward speed ``--speed`` (what a speed law without slowing for corners does);
- with v_x free in [0, speed] and the same distance to cover in ``--slack`` times the time.

It prints the integral of beta^2 per corner and, for the scenario (``--scenario``, its contour
length and ``--corners``), the share of the paper's beta budget (0.046^2 times the trial's
duration at that speed) the corners alone use. Last line: one line of JSON. A few seconds:

    .venv/bin/python benchmarks/corner_bound.py [--corner-deg 60] [--speed 0.01] [--slack 1.1]
        [--scenario hexagon --corners 6]
"""

from __future__ import annotations

import argparse
import json
import math

import casadi as ca
import numpy as np

import services  # noqa: F401  (one BLAS thread, as every vbt command)
from shared.controllers.base import TwistBounds
from shared.sim.scenarios import load_scenario
from shared.sim.tuning import PAPER_RMSE
from shared.tactile_model import SensorIntrinsics

DT = 0.02  # [s] the control period
APPROACH_M = 0.010  # [m] from the start to the vertex, and from the vertex to the end


def chord_features(x: ca.MX, y: ca.MX, psi: ca.MX, half_spacing: float, corner: float) -> tuple:
    """(beta, r) of the chord between the columns' crossings with the contour: the incoming ray
    y = 0, x <= 0, then the outgoing ray at angle ``corner`` from the vertex at the origin. The
    symbolic twin (in the world's frame, for IPOPT) of the controllers' corner model,
    ``shared.controllers.corner.chord_features``; a test holds the two equal."""
    c, s = ca.cos(psi), ca.sin(psi)
    lateral = []
    for X in (-half_spacing, half_spacing):
        # The column is the line through (x, y) + X (c, s) along the sensor's lateral (-s, c).
        x_in = x + (X + y * s) / c  # its crossing with the incoming ray's line
        sigma_out = (X + x * c + y * s) / ca.cos(corner - psi)  # along the outgoing ray
        px = ca.if_else(x_in <= 0, x_in, sigma_out * math.cos(corner))
        py = ca.if_else(x_in <= 0, 0, sigma_out * math.sin(corner))
        lateral.append(-s * (px - x) + c * (py - y))
    beta = ca.atan2(lateral[1] - lateral[0], 2 * half_spacing)
    return beta, ca.cos(beta) * (lateral[0] + lateral[1]) / 2


def least_error(
    corner: float,
    speed: float,
    half_spacing: float,
    bounds: TwistBounds,
    slack: float | None,
    guess: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[dict[str, float], tuple[np.ndarray, np.ndarray]]:
    """The optimal pass of one corner and its (states, twists): constant speed if ``slack`` is
    None, else v_x free in [0, speed] and ``slack`` times the constant-speed time to reach the
    same end point. ``guess``: a pass to start from, stretched over the longer time (the problem
    is not convex: from a standing start IPOPT finds a worse local optimum)."""
    duration = 2 * APPROACH_M / speed * (1.0 if slack is None else slack)
    n = round(duration / DT)
    opti = ca.Opti()
    state = opti.variable(3, n + 1)  # x, y, psi
    twist = opti.variable(3, n)  # v_x, v_y, w_z in the sensor frame
    cost = 0
    betas = []
    for k in range(n):
        x, y, psi = state[0, k], state[1, k], state[2, k]
        vx, vy, wz = twist[0, k], twist[1, k], twist[2, k]
        step = ca.vertcat(vx * ca.cos(psi) - vy * ca.sin(psi), vx * ca.sin(psi) + vy * ca.cos(psi), wz)
        opti.subject_to(state[:, k + 1] == state[:, k] + DT * step)
        beta, r = chord_features(x, y, psi, half_spacing, corner)
        betas.append(beta)
        cost += DT * ((beta / PAPER_RMSE["beta"]) ** 2 + (r / PAPER_RMSE["r"]) ** 2)
        opti.subject_to(opti.bounded(bounds.lower[1], vy, bounds.upper[1]))
        opti.subject_to(opti.bounded(bounds.lower[5], wz, bounds.upper[5]))
        if slack is None:
            opti.subject_to(vx == speed)
        else:
            opti.subject_to(opti.bounded(0.0, vx, speed))
    opti.subject_to(state[:, 0] == ca.vertcat(-APPROACH_M, 0, 0))
    if slack is not None:  # as far along the outgoing ray as the constant-speed pass gets
        end = state[0, n] * math.cos(corner) + state[1, n] * math.sin(corner)
        opti.subject_to(end >= APPROACH_M)
    opti.minimize(cost)
    if guess is None:
        opti.set_initial(twist[0, :], speed)
    else:
        states, twists = guess
        at = np.linspace(0.0, states.shape[1] - 1.0, n + 1).round().astype(int)
        opti.set_initial(state, states[:, at])
        opti.set_initial(
            twist,
            twists[:, np.minimum(at[:-1], twists.shape[1] - 1)] / [[slack or 1.0], [1.0], [slack or 1.0]],
        )
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "max_iter": 3000, "sb": "yes"})
    sol = opti.solve()
    beta_values = np.array([float(sol.value(b)) for b in betas])
    vx_values = np.atleast_1d(sol.value(twist[0, :]))
    figures = {
        "beta_sq_integral_rad2s": float(np.sum(beta_values**2) * DT),
        "peak_beta_rad": float(np.max(np.abs(beta_values))),
        "min_forward_speed_m_per_s": float(np.min(vx_values)),
    }
    return figures, (np.atleast_2d(sol.value(state)), np.atleast_2d(sol.value(twist)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--corner-deg", type=float, default=60.0, help="the contour's turn at the vertex")
    parser.add_argument("--speed", type=float, default=0.01, help="forward speed [m/s]")
    parser.add_argument("--slack", type=float, nargs="*", default=[1.1], help="time factors, v_x free")
    parser.add_argument("--scenario", default="hexagon", help="whose contour length sets the budget")
    parser.add_argument("--corners", type=int, default=6, help="corners of that turn on the contour")
    parser.add_argument("--delta", type=float, default=0.020, help="the sensor's depth delta [m]")
    args = parser.parse_args(argv)
    if not 0.0 < args.corner_deg < 90.0:
        parser.error("--corner-deg must be in (0, 90): sharper corners are turned at, not passed")
    if args.speed <= 0.0 or args.corners < 1 or args.delta <= 0.0 or any(s < 1.0 for s in args.slack):
        parser.error("--speed and --delta must be positive, --corners >= 1, each --slack >= 1")

    k = SensorIntrinsics()
    half_spacing = 0.5 * (k.columns[1] - k.columns[0]) / k.f * args.delta
    corner = math.radians(args.corner_deg)
    bounds = TwistBounds()
    try:
        length = load_scenario(args.scenario).build_object().contour.length
    except ValueError as exc:
        parser.error(str(exc))
    budget = PAPER_RMSE["beta"] ** 2 * length / args.speed  # [rad^2 s] over one trial at that speed

    constant, path = least_error(corner, args.speed, half_spacing, bounds, None)
    passes = {"constant": constant}
    for slack in args.slack:
        try:
            passes[f"free_vx_{slack:g}x_time"] = least_error(
                corner, args.speed, half_spacing, bounds, slack, guess=path
            )[0]
        except RuntimeError as exc:  # IPOPT found no optimum from this start: say so, go on
            print(f"  v_x free in {slack:g}x the time: no solution ({str(exc).splitlines()[-1]})")
    spacing_mm = 1e3 * half_spacing
    print(f"{args.corner_deg:g} deg corner at {100 * args.speed:g} cm/s, columns +-{spacing_mm:.2f} mm")
    for name, p in passes.items():
        p["budget_share"] = args.corners * p["beta_sq_integral_rad2s"] / budget
        print(
            f"  {name:>20}: int beta^2 dt {p['beta_sq_integral_rad2s']:.5f} rad^2 s, peak beta"
            f" {p['peak_beta_rad']:.3f} rad, min v_x {100 * p['min_forward_speed_m_per_s']:.2f} cm/s,"
            f" {args.corners} corners = {100 * p['budget_share']:.0f} % of {args.scenario}'s beta budget"
        )
    print(json.dumps({"corner_deg": args.corner_deg, "speed_m_per_s": args.speed, "passes": passes}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
