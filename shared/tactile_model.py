"""The tactile model of section III.A, defined once in CasADi.

Everything the estimator, the MPC and the servoing baselines know about the sensor comes from
the two maps defined here: the projection ``P`` of a camera-frame point to a tactile point
``s = (u, v, Z)`` and the contour operator ``E(s1, s2) -> xi = (r, beta, alpha, delta)``. Every
Jacobian is derived from them symbolically.

Frames and units (see docs/design.md, "Frames and units"): the sensor camera frame C has z along the optical
axis toward the gel, x along the direction of travel and y = z cross x, so y grows with the image
row v. u, v are pixels; Z, r, delta are metres; beta, alpha are radians. The twist
``nu = (v_x, v_y, v_z, w_x, w_y, w_z)`` is the sensor camera's, expressed in C (m/s, rad/s).

Correspondence: s1 and s2 are the contour's intersections with two fixed image columns
(``SensorIntrinsics.columns``), not points fixed on the object. Their rates use a column-sliding
model: the world-fixed point rate ``J_P nu`` minus the component along the contour's image
tangent that keeps u fixed. For a straight contour this is exact. The state's xi rows follow the
sliding points (so xi stays ``E(s1, s2)``); they equal the paper's ``J_E nu``
(``J_E = dE/ds1 J_P1 + dE/ds2 J_P2``) in r, beta and alpha, and add to delta the slope term that
moving along a sloped contour causes. ``J_E`` itself is what the servoing baselines use.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

N_STATES = 10  # x = (s1, s2, xi)
N_INPUTS = 6  # nu = (v, omega) in the sensor camera frame
FEATURE_NAMES = ("r", "beta", "alpha", "delta")
# Slices of the state vector x = (s1, s2, xi).
S1 = slice(0, 3)
S2 = slice(3, 6)
XI = slice(6, 10)
BETA_INDEX = XI.start + 1
N_MEASUREMENTS = 6  # y = (s1, s2)
# Indices of u1, u2 in x and y: pinned to the image columns.
U_INDICES = (0, 3)
# The informative measurement components (v, Z of each point).
INFORMATIVE = (1, 2, 4, 5)
# The estimator's augmented state x_aug = (s1, s2, xi, kappa): the contour's curvature after x.
CURVATURE_INDEX = N_STATES
N_AUG = N_STATES + 1


@dataclass(frozen=True)
class SensorIntrinsics:
    """Pinhole model of a GelSight Mini's internal camera, at 320 x 240 px.

    ``f`` is chosen so that a point on the gel's rest surface (``z_rest``) lands at the Mini's
    scale of about 0.0634 mm per pixel.
    """

    f: float = 347.0  # focal length [px]
    cx: float = 160.0  # principal point [px]
    cy: float = 120.0  # principal point [px]
    width: int = 320  # [px]
    height: int = 240  # [px]
    z_rest: float = 0.022  # camera-to-gel distance at rest [m], the far end of the contact band
    columns: tuple[float, float] = (80.0, 240.0)  # image columns of s1 (behind) and s2 (ahead) [px]

    @property
    def metres_per_pixel(self) -> float:
        """Image scale on the gel's rest surface [m/px]."""
        return self.z_rest / self.f

    def intrinsic_matrix(self) -> np.ndarray:
        """The 3 x 3 calibration matrix K."""
        return np.array([[self.f, 0.0, self.cx], [0.0, self.f, self.cy], [0.0, 0.0, 1.0]])


def _skew(w: ca.SX) -> ca.SX:
    return ca.vertcat(
        ca.horzcat(0, -w[2], w[1]),
        ca.horzcat(w[2], 0, -w[0]),
        ca.horzcat(-w[1], w[0], 0),
    )


class TactileModel:
    """Symbolic tactile model for one sensor, with numeric callables.

    The attributes ending in ``_fn`` are CasADi Functions; they accept CasADi SX/MX symbols (to
    build an estimator or an optimal control problem) as well as numbers. The plain methods take
    and return numpy arrays.
    """

    def __init__(self, intrinsics: SensorIntrinsics | None = None) -> None:
        self.intrinsics = k = intrinsics or SensorIntrinsics()
        f, cx, cy = k.f, k.cx, k.cy

        # --- projection P and its inverse -------------------------------------------------------
        X = ca.SX.sym("X", 3)
        s_of_X = ca.vertcat(f * X[0] / X[2] + cx, f * X[1] / X[2] + cy, X[2])
        self.project_fn = ca.Function("project", [X], [s_of_X], ["X"], ["s"])
        s = ca.SX.sym("s", 3)
        X_of_s = ca.vertcat((s[0] - cx) * s[2] / f, (s[1] - cy) * s[2] / f, s[2])
        self.back_project_fn = ca.Function("back_project", [s], [X_of_s], ["s"], ["X"])

        # --- point interaction matrix J_P (3 x 6) ------------------------------------------------
        # A point fixed in the world moves in C as dX/dt = -v - w x X = [-I, skew(X)] nu.
        dP_dX = ca.jacobian(s_of_X, X)
        point_rate_map = ca.horzcat(-ca.SX.eye(3), _skew(X))
        J_P_of_X = dP_dX @ point_rate_map
        J_P = ca.substitute(J_P_of_X, X, X_of_s)
        self.point_interaction_matrix_fn = ca.Function("point_interaction_matrix", [s], [J_P], ["s"], ["J_P"])

        # --- contour operator E -------------------------------------------------------------------
        s1 = ca.SX.sym("s1", 3)
        s2 = ca.SX.sym("s2", 3)
        xi = self._contour_operator(s1, s2)
        self.contour_features_fn = ca.Function("contour_features", [s1, s2], [xi], ["s1", "s2"], ["xi"])

        # --- contour interaction matrix J_E (4 x 6), the paper's ---------------------------------
        J_P1 = self.point_interaction_matrix_fn(s1)
        J_P2 = self.point_interaction_matrix_fn(s2)
        J_E = ca.jacobian(xi, s1) @ J_P1 + ca.jacobian(xi, s2) @ J_P2
        self.contour_interaction_matrix_fn = ca.Function(
            "contour_interaction_matrix", [s1, s2], [J_E], ["s1", "s2"], ["J_E"]
        )

        # --- column-sliding point rates --------------------------------------------------------
        nu = ca.SX.sym("nu", N_INPUTS)
        X1 = self.back_project_fn(s1)
        X2 = self.back_project_fn(s2)
        rates = []
        for s_i, X_i in ((s1, X1), (s2, X2)):
            # Image-space tangent of the contour at s_i: the projection's differential applied to
            # the 3D chord, so that sliding along it keeps the point on the (straight) contour.
            tangent = ca.substitute(dP_dX, X, X_i) @ (X2 - X1)
            fixed_rate = self.point_interaction_matrix_fn(s_i) @ nu
            rates.append(fixed_rate - tangent * fixed_rate[0] / tangent[0])
        self.sliding_point_rates_fn = ca.Function(
            "sliding_point_rates", [s1, s2, nu], rates, ["s1", "s2", "nu"], ["ds1", "ds2"]
        )

        # --- the 10-state model f(x, u) and its RK4 step ----------------------------------------
        x = ca.SX.sym("x", N_STATES)
        u = ca.SX.sym("u", N_INPUTS)
        ds1, ds2 = self.sliding_point_rates_fn(x[S1], x[S2], u)
        # xi's rate follows the sliding points, so that xi stays E(s1, s2) along predictions. It
        # equals J_E u in r, beta and alpha; delta differs by the slope term (alpha != 0: moving
        # along a sloped contour changes the depth under the fixed columns), which J_E misses.
        dxi = ca.jacobian(xi, s1) @ ds1 + ca.jacobian(xi, s2) @ ds2
        dxi = ca.substitute([dxi], [s1, s2], [x[S1], x[S2]])[0]
        xdot = ca.vertcat(ds1, ds2, dxi)
        self.dynamics_fn = ca.Function("dynamics", [x, u], [xdot], ["x", "u"], ["xdot"])
        dt = ca.SX.sym("dt")
        k1 = self.dynamics_fn(x, u)
        k2 = self.dynamics_fn(x + dt / 2 * k1, u)
        k3 = self.dynamics_fn(x + dt / 2 * k2, u)
        k4 = self.dynamics_fn(x + dt * k3, u)
        x_next = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.rk4_step_fn = ca.Function("rk4_step", [x, u, dt], [x_next], ["x", "u", "dt"], ["x_next"])
        self.rk4_jacobians_fn = ca.Function(
            "rk4_jacobians",
            [x, u, dt],
            [x_next, ca.jacobian(x_next, x), ca.jacobian(x_next, u)],
            ["x", "u", "dt"],
            ["x_next", "A", "B"],
        )
        # --- a curved contour: its turn rate under the sensor -------------------------------------
        # The model's contour is straight. On one of curvature kappa [1/m] (positive when it turns
        # toward positive beta), the contour's tangent turns in the world at kappa v_x as the sensor
        # moves along it, so relative to the sensor the contour moves as for a straight one under
        # the yaw rate w_z - kappa v_x. Beyond the paper; the estimator and the MPC use it (their
        # curvature state and predictions); kappa = 0 is the paper's model.
        kappa = ca.SX.sym("curvature")
        u_curved = u - ca.vertcat(ca.DM.zeros(5), kappa * u[0])
        self.curved_twist_fn = ca.Function(
            "curved_twist", [u, kappa], [u_curved], ["u", "curvature"], ["u_straight"]
        )
        x_next_curved = self.rk4_step_fn(x, u_curved, dt)
        self.rk4_curved_jacobians_fn = ca.Function(
            "rk4_curved_jacobians",
            [x, kappa, u, dt],
            [
                x_next_curved,
                ca.jacobian(x_next_curved, x),
                ca.jacobian(x_next_curved, kappa),
                ca.jacobian(x_next_curved, u),
            ],
            ["x", "curvature", "u", "dt"],
            ["x_next", "A", "A_curvature", "B"],
        )
        # Measurement model (eq. for y): the two tactile points.
        self.measurement_fn = ca.Function("measurement", [x], [x[0:6]], ["x"], ["y"])

    def _contour_operator(self, s1: ca.SX, s2: ca.SX) -> ca.SX:
        """E(s1, s2): the contour line's (r, beta, alpha, delta), see docs/design.md, "The tactile model"."""
        # Order the points so that the first has the smaller u (behind), the second the larger.
        swap = s1[0] > s2[0]
        X1 = self.back_project_fn(ca.if_else(swap, s2, s1))
        X2 = self.back_project_fn(ca.if_else(swap, s1, s2))
        dX = X2[0] - X1[0]
        dY = X2[1] - X1[1]
        planar = ca.sqrt(dX**2 + dY**2)
        beta = ca.atan2(dY, dX)
        # Orientation of an undirected line, in (-pi/2, pi/2].
        beta = ca.if_else(beta > np.pi / 2, beta - np.pi, ca.if_else(beta <= -np.pi / 2, beta + np.pi, beta))
        # Signed distance of the line from the optical axis: its normal (-sin beta, cos beta)
        # dotted with a point on it, so r grows with Y (with the image row v) at beta = 0.
        r = -ca.sin(beta) * X1[0] + ca.cos(beta) * X1[1]
        alpha = ca.atan2(X2[2] - X1[2], planar)
        delta = (X1[2] + X2[2]) / 2
        return ca.vertcat(r, beta, alpha, delta)

    # --- numeric conveniences (numpy in, numpy out) ---------------------------------------------

    def project(self, X: np.ndarray) -> np.ndarray:
        """Tactile point s = (u [px], v [px], Z [m]) of a camera-frame point X [m]."""
        return np.asarray(self.project_fn(X)).ravel()

    def back_project(self, s: np.ndarray) -> np.ndarray:
        """Camera-frame point X [m] of a tactile point s."""
        return np.asarray(self.back_project_fn(s)).ravel()

    def point_interaction_matrix(self, s: np.ndarray) -> np.ndarray:
        """J_P (3 x 6): ds/dt of a world-fixed point for a twist of the camera."""
        return np.asarray(self.point_interaction_matrix_fn(s))

    def contour_features(self, s1: np.ndarray, s2: np.ndarray) -> np.ndarray:
        """xi = E(s1, s2) = (r [m], beta [rad], alpha [rad], delta [m])."""
        return np.asarray(self.contour_features_fn(s1, s2)).ravel()

    def contour_interaction_matrix(self, s1: np.ndarray, s2: np.ndarray) -> np.ndarray:
        """J_E (4 x 6): dxi/dt for a twist of the camera."""
        return np.asarray(self.contour_interaction_matrix_fn(s1, s2))

    def state_from_points(self, s1: np.ndarray, s2: np.ndarray) -> np.ndarray:
        """The 10-state x = (s1, s2, E(s1, s2))."""
        return np.concatenate([s1, s2, self.contour_features(s1, s2)])

    def dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """f(x, u) = dx/dt."""
        return np.asarray(self.dynamics_fn(x, u)).ravel()

    def rk4_step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """One RK4 step of f over dt [s] with the twist u held."""
        return np.asarray(self.rk4_step_fn(x, u, dt)).ravel()

    def rk4_jacobians(
        self, x: np.ndarray, u: np.ndarray, dt: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The RK4 step and its Jacobians A = dx_next/dx (10 x 10), B = dx_next/du (10 x 6)."""
        x_next, A, B = self.rk4_jacobians_fn(x, u, dt)
        return np.asarray(x_next).ravel(), np.asarray(A), np.asarray(B)

    def curved_twist(self, u: np.ndarray, curvature: float) -> np.ndarray:
        """The twist under which a straight contour moves as one of this curvature [1/m] under u."""
        return np.asarray(self.curved_twist_fn(u, curvature)).ravel()

    def points_on_columns(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of E for a straight contour: s1, s2 on the two columns for given features.

        Useful to build a state or a desired state from features. Solved by Newton iteration on
        the two points' (v, Z) with u fixed at the columns.
        """
        k = self.intrinsics
        xi = np.asarray(xi, dtype=float)
        r, beta, _alpha, delta = xi
        # Start from the planar line geometry at depth delta, then correct on E directly.
        guess = []
        for u_col in k.columns:
            X = (u_col - k.cx) * delta / k.f
            Y = (r + np.sin(beta) * X) / np.cos(beta)
            guess.append([u_col, k.f * Y / delta + k.cy, delta])
        z = np.array([guess[0][1], guess[0][2], guess[1][1], guess[1][2]])
        for _ in range(30):
            s1 = np.array([k.columns[0], z[0], z[1]])
            s2 = np.array([k.columns[1], z[2], z[3]])
            residual = self.contour_features(s1, s2) - xi
            residual[1] = (residual[1] + np.pi / 2) % np.pi - np.pi / 2
            if np.max(np.abs(residual)) < 1e-13:
                break
            J = np.empty((4, 4))
            eps = np.array([1e-4, 1e-8, 1e-4, 1e-8])
            for j in range(4):
                dz = np.zeros(4)
                dz[j] = eps[j]
                s1p = np.array([k.columns[0], z[0] + dz[0], z[1] + dz[1]])
                s2p = np.array([k.columns[1], z[2] + dz[2], z[3] + dz[3]])
                J[:, j] = (self.contour_features(s1p, s2p) - self.contour_features(s1, s2)) / eps[j]
            z = z - np.linalg.solve(J, residual)
        return np.array([k.columns[0], z[0], z[1]]), np.array([k.columns[1], z[2], z[3]])
