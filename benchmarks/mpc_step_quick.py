"""Quick timing of one VBT-MPC step in closed loop on the tactile model, for each solver.

Not a test. Runs each solver (rti, sqp, ipopt) for a few seconds of closed loop with the model
itself as the plant, from an offset start (r, beta, alpha, delta all off), and prints the median,
p99 and max of ``ControlOutput.solve_time_s`` (the whole step: linearisation, QP or NLP, bookkeeping),
leaving out the first (cold) step, which is reported apart. "codegen" says what was compiled
(``VbtMpc.compiled``: "qp" the QP's data and HPIPM's solve, "data" the data only, "off" none);
``--no-codegen`` runs the interpreted CasADi functions, for comparison. The first run on a
machine compiles (seconds, in "build s"); later ones load the cached library.

    .venv/bin/python benchmarks/mpc_step_quick.py [--steps 150] [--solvers rti sqp ipopt] [--no-codegen]
        [--qp-vx-margin 1.0]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from shared.controllers import VbtMpc, make_controller, vbt_mpc
from shared.tactile_model import XI, TactileModel


def closed_loop_times(
    model: TactileModel, solver: str, steps: int, xi0: np.ndarray, codegen: bool = True
) -> dict[str, float | int | str]:
    start = time.perf_counter()
    controller = make_controller("vbt-mpc", model, solver=solver, codegen=codegen)
    assert isinstance(controller, VbtMpc)
    build_s = time.perf_counter() - start
    x = model.state_from_points(*model.points_on_columns(xi0))
    times, failures = [], 0
    for k in range(steps):
        out = controller.step(k * controller.config.dt, x)
        failures += not out.ok
        times.append(out.solve_time_s)
        x = model.rk4_step(x, out.twist, controller.config.dt)
    warm = np.array(times[1:])
    return {
        "codegen": controller.compiled,
        "build_s": build_s,
        "cold_ms": times[0] * 1e3,
        "median_ms": float(np.median(warm) * 1e3),
        "p99_ms": float(np.percentile(warm, 99) * 1e3),
        "max_ms": float(warm.max() * 1e3),
        "failures": failures,
        "final_error": float(np.max(np.abs(x[XI] - np.array(controller.config.xi_desired)))),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=150, help="closed-loop steps per solver (50 Hz)")
    parser.add_argument("--solvers", nargs="+", default=["rti", "sqp", "ipopt"])
    parser.add_argument("--no-codegen", action="store_true", help="interpreted CasADi functions only")
    parser.add_argument(
        "--qp-vx-margin",
        type=float,
        default=None,
        help="v_x's bound in the QP as a multiple of vmax (shipped: 1.5; 1.0 is the clamp's own, active "
        "on the contour)",
    )
    args = parser.parse_args()
    if args.qp_vx_margin is not None:
        if not args.qp_vx_margin > 0:
            parser.error("--qp-vx-margin must be positive")
        vbt_mpc.QP_FORWARD_SPEED_MARGIN = args.qp_vx_margin  # read when each controller is built
    model = TactileModel()
    xi0 = np.array([1.5e-3, 0.4, -0.1, 0.0212])
    print(f"VBT-MPC step, N = 25, dt = 0.02 s, {args.steps} closed-loop steps from xi0 = {xi0.tolist()}")
    header = ("solver", "codegen", "build s", "cold ms", "median ms", "p99 ms", "max ms", "fails")
    print(" ".join(f"{h:>{w}}" for h, w in zip(header, (7, 7, 8, 8, 10, 8, 8, 6), strict=True)))
    for solver in args.solvers:
        r = closed_loop_times(model, solver, args.steps, xi0, codegen=not args.no_codegen)
        print(
            f"{solver:>7} {r['codegen']:>7} {r['build_s']:8.2f} {r['cold_ms']:8.2f} {r['median_ms']:10.2f}"
            f" {r['p99_ms']:8.2f} {r['max_ms']:8.2f} {r['failures']:6d}"
        )


if __name__ == "__main__":
    main()
