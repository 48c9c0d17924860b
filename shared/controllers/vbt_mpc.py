"""VBT-MPC: the paper's nonlinear MPC in feature space (section III.B, eqs. 7-12).

The prediction model is the tactile model's 10-state ``dynamics_fn`` discretised with RK4 (the
model's ``rk4_step_fn``), over N = 25 steps of dt = 0.02 s (0.5 s), in multiple shooting. The
cost is

    sum_k |xi_d - xi_k|_Q^2 + |u_d - u_k|_R^2 + |u_k - u_{k-1}|_Rd^2 + slack penalties
    + |xi_d - xi_N|_QN^2,

with u_d = (v_xd, 0, 0, 0, 0, 0) and v_xd from eq. 10 at the current estimate. The twist bounds
are hard; the contact band on delta, the points' image rows v (field of view, with a margin) and
the points' depths Z are soft (a slack per group and stage, L1 + L2 penalties), so the problem
stays feasible from any state. v and Z are bounded, not u: the points sit on fixed image columns
(docs/design.md, "Correspondence"), so their u never moves.

Curves: an absolute weight on w_z pulls the yaw rate to zero and leaves a steady beta error on a
curve. By default w_z has no weight on (u - u_d) but one on its change, Rd (w_z,k - w_z,k-1): a
constant turn rate costs nothing, a jerky one does. That alone is not enough: the model knows
straight contours only, so it predicts that holding the turn rate overshoots beta, and a steady
error remains (measured on a 5 cm radius at 2 cm/s: 0.073 rad with the change penalty, 0.059 rad
with an absolute one). The fix: the predictions know the curve. The plant acts as if the yaw rate
were w_z - v_x kappa (the tactile model's curved twist), with kappa the estimator's curvature
state (``step(..., curvature=)``): by default the turn rate kappa v_x at the current speed is
held over the horizon (``curvature_prediction``; "per_stage" uses each stage's planned v_x
instead, and slows the sensor in curves), so the MPC turns with the curve before beta shows it.
A caller without a curvature estimate gets the older offset-free correction instead: a yaw
disturbance d learned from beta's one-step prediction error (``VbtMpc._update_yaw_disturbance``);
either removes the steady error (below 1e-3 rad on the 5 cm radius).

QP layout. The stage state is (v1, Z1, v2, Z2, xi) plus the previous value of each twist
component whose change is penalised (w_z by default); the points' u are the columns, constant
under the column-sliding model (du/dt = 0), so they enter as parameters. The stage input is the
twist's free components (a component with equal bounds, w_x by default, is a constant) and the
slacks. This is HPIPM's stage-wise OCP form; all variables are normalised (pixels by 100, depths
and r by 1 mm, angles by 0.1 rad, twists by 1 cm/s and 0.5 rad/s).

Solvers (``VbtMpcConfig.solver``):
- ``"rti"`` (default): one real-time iteration a step (SQP-RTI). The cost is quadratic in the
  decision variables, so its (Gauss-Newton) Hessian is constant; the dynamics are linearised at
  the previous solution shifted by one step (with the new estimate as x_0), and one structured QP
  is solved (HPIPM, warm-started from that guess).
- ``"sqp"``: the same QP iterated with full steps until the step is small (bounded iterations).
- ``"ipopt"``: IPOPT on the same NLP, warm-started, for the benchmark comparison.

Speed (``VbtMpcConfig.codegen``, on by default). An RTI step is one QP: its data (25 RK4 steps
and their Jacobians, put into the sparse constraint matrix) and HPIPM's solve. With a C compiler
both are generated as C by CasADi and compiled into one library (shared/codegen.py,
cached on disk), so a step is one call from Python with numbers in and the solution out; without
one, or if compiling fails, the same functions run interpreted (one log line says so). HPIPM's
"speed" mode needs 4 to 13 interior-point iterations a QP from the shifted solution ("speed_abs",
an option, 4 to 7, but it failed a QP in closed loop: see ``VbtMpcConfig.hpipm_mode``).
The compiled step is called through numpy arrays bound to it once (``Function.buffer``): CasADi's
conversion of numpy arguments alone costs about 0.25 ms a step. On a 2-core machine that does
other work (benchmarks/mpc_step_quick.py): 0.7 ms median and 1.1-1.2 ms p99 a step, against
1.6-1.8 ms and 2.7-3.2 ms before (interpreted, HPIPM "speed"). HPIPM's solve is about 0.45 ms
of the 0.7 (the BLASFEO that ships with CasADi is its generic build), the compiled QP data
0.05 ms, Python 0.1 ms.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import casadi as ca
import numpy as np

from shared.codegen import compile_functions, report_once
from shared.controllers.base import (
    FEATURE_SCALES,
    Controller,
    ControllerConfig,
    ControllerError,
    _floats,
    _six_floats,
)
from shared.controllers.codegen import compile_hpipm_function
from shared.safety import CONTACT_BAND_M
from shared.tactile_model import N_INPUTS, N_STATES, TactileModel

SOLVERS = ("rti", "sqp", "ipopt")
CURVATURE_PREDICTIONS = ("turn_rate", "per_stage")
QP_SOLVERS = ("hpipm", "qrqp", "osqp")
HPIPM_MODES = ("speed_abs", "speed", "balance", "robust")
# The MPC's model state: x without the points' u (indices into x = (s1, s2, xi)).
MPC_STATE = (1, 2, 4, 5, 6, 7, 8, 9)  # v1, Z1, v2, Z2, r, beta, alpha, delta
COLUMNS = (0, 3)  # u1, u2
N_MPC_STATES = len(MPC_STATE)
N_MODEL_PARAMS = 4  # u1, u2 (the columns) [px], curvature [1/m], yaw disturbance [rad/s]
MPC_XI = slice(4, 8)
# Soft constraints: one slack per group and stage, shared by the group's states (x indices).
SOFT_NAMES = ("delta", "v", "Z")
SOFT_GROUPS = ((9,), (1, 4), (2, 5))  # delta; v of s1, s2 (image rows); Z of s1, s2
N_SOFT = len(SOFT_NAMES)
N_SOFT_ROWS = 2 * sum(len(g) for g in SOFT_GROUPS)  # a lower and an upper row per state
# Scales of the QP's normalised variables.
STATE_SCALES = np.array([100.0, 1e-3, 100.0, 1e-3, *FEATURE_SCALES])  # over MPC_STATE
TWIST_SCALES = np.array([0.01, 0.01, 0.01, 0.5, 0.5, 0.5])


def _q_over(scale: tuple[float, ...], gain: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(g / s**2 for g, s in zip(gain, scale, strict=True))


# v_x's bound in the QP, as a multiple of vmax (where bound_forward_speed holds it): see _build.
QP_FORWARD_SPEED_MARGIN = 1.5


@dataclass(frozen=True)
class VbtMpcConfig(ControllerConfig):
    """Weights, constraints and solver of VBT-MPC.

    Weights are in SI units; they read as gain / scale^2. Q: scales 1 mm, 0.1 rad, 0.1 rad, 1 mm
    with unit gains. R on (u - u_d): 1/25 of the matching feature weight for v_y (r), v_z (delta),
    w_y (alpha), so that an unconstrained error decays at about sqrt(Q/R) = 5 1/s, well inside
    the 0.5 s horizon; v_x tracks v_xd with scale 10 mm/s; w_x's weight is moot (bounded to 0,
    so a constant). Rd on the twist's change (u_k - u_{k-1}, u_{-1} the twist last sent): on w_z
    it replaces the absolute weight (curves, see the module doc), sized so that beta's response
    is a double integrator with natural frequency (Q_beta / (Rd dt^2))^(1/4) = 5 rad/s; zero
    elsewhere by default (each non-zero entry adds a state to the QP). QN = 10 Q stands in for
    the cost beyond the horizon. Slacks: L1 makes a soft constraint exact while it can be met,
    L2 keeps the QP strictly convex; both are large against Q's unit gains.
    """

    horizon: int = 25
    solver: str = "rti"
    qp_solver: str = "hpipm"
    Q: tuple[float, ...] = _q_over(FEATURE_SCALES, (1.0, 1.0, 1.0, 1.0))
    Q_terminal: tuple[float, ...] = _q_over(FEATURE_SCALES, (10.0, 10.0, 10.0, 10.0))
    R: tuple[float, ...] = (1e4, 4e4, 4e4, 1.0, 4.0, 0.0)
    R_delta: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 4e2)
    delta_band: tuple[float, ...] = CONTACT_BAND_M  # contact band on delta [m]
    image_margin_px: float = 20.0  # the points' v stays this far inside the image [px]
    depth_range: tuple[float, ...] = (0.0172, 0.023)  # sane range of the points' Z [m]
    # Slack units (delta, v, Z): 1 mm, 10 px, 1 mm; penalties per unit and stage (a feature error of
    # one scale costs Q's gain, 1, per stage).
    slack_scales: tuple[float, ...] = (1e-3, 10.0, 1e-3)
    slack_l1: float = 1e2
    slack_l2: float = 1e3
    # Curves: per-step gain of the yaw disturbance estimate (0 disables it), see
    # ``VbtMpc._update_yaw_disturbance``.
    yaw_disturbance_gain: float = 0.1
    # How the estimator's curvature kappa enters the predictions: "turn_rate", kappa times the
    # current forward speed, held over the horizon; "per_stage", kappa times each stage's planned
    # v_x, so that slowing down turns less: the MPC then slows in curves and at corners (feature
    # level, 5 trials: hexagon at 0.4 cm/s 0.25 cm/s on average, 2 of 5 trials out of time;
    # s-shape at 2 cm/s beta RMSE 0.048 against 0.046 with "turn_rate").
    curvature_prediction: str = "turn_rate"
    exact_jacobians: bool | None = None  # None: approximate for "rti", exact for "sqp"
    rti_initial_iterations: int = 3  # full iterations on the first step after a reset
    sqp_max_iter: int = 10
    sqp_tol: float = 1e-6  # on the step, in the variables' scales
    ipopt_max_iter: int = 200
    # HPIPM's mode (None: "speed"). "speed_abs" tests convergence on the complementarity alone:
    # in the benchmark's closed loop 4.6 iterations a QP on average and at most 7, against 5.3
    # and 13 with "speed", the twists within 2e-3 in normalised units; but with the gains tuned
    # for the curvature state it failed the second QP of the image-level straight edge (a solver
    # failure: a safety stop), which "speed" solves. The SQP's convergence test wants "speed" too.
    hpipm_mode: str | None = None
    # Compile the QP's data (the stage linearisations and the constraint matrix) and, with HPIPM,
    # its solve to C: 0.7 ms median a step against 1.6 interpreted. Needs a C compiler; without
    # one (or if compiling fails) the interpreted functions are used, with one log line. Libraries
    # are cached (shared/codegen.py). codegen=False, hpipm_mode="speed" is the MPC as
    # it was before code generation, to 1e-7 in its twists.
    codegen: bool = True
    codegen_compiler: str = "gcc"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.qp_solver not in QP_SOLVERS:
            raise ValueError(f"qp_solver must be one of {QP_SOLVERS}, got {self.qp_solver!r}")
        if not (isinstance(self.horizon, int) and self.horizon >= 2):
            raise ValueError(f"horizon must be an int >= 2, got {self.horizon!r}")
        for name in ("Q", "Q_terminal"):
            object.__setattr__(self, name, _floats(name, getattr(self, name), 4, positive=True))
        for name in ("R", "R_delta"):
            values = _six_floats(name, getattr(self, name))
            if min(values) < 0:
                raise ValueError(f"{name} must be non-negative, got {values}")
            object.__setattr__(self, name, values)
        for name in ("delta_band", "depth_range"):
            lo, hi = _floats(name, getattr(self, name), 2, positive=True)
            if lo >= hi:
                raise ValueError(f"{name} must be (low, high) with low < high, got {(lo, hi)}")
            object.__setattr__(self, name, (lo, hi))
        object.__setattr__(
            self, "slack_scales", _floats("slack_scales", self.slack_scales, N_SOFT, positive=True)
        )
        if min(self.slack_scales) <= 0:
            raise ValueError("slack_scales must be positive")
        if not (self.slack_l1 >= 0 and self.slack_l2 > 0):
            raise ValueError("slack_l1 must be >= 0 and slack_l2 > 0")
        if not (0 <= self.image_margin_px < 120):
            raise ValueError(f"image_margin_px must be in [0, 120), got {self.image_margin_px!r}")
        for name in ("rti_initial_iterations", "sqp_max_iter", "ipopt_max_iter"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"{name} must be an int >= 1")
        if self.curvature_prediction not in CURVATURE_PREDICTIONS:
            raise ValueError(
                f"curvature_prediction must be one of {CURVATURE_PREDICTIONS},"
                f" got {self.curvature_prediction!r}"
            )
        if not (0 <= self.yaw_disturbance_gain <= 1):
            raise ValueError(f"yaw_disturbance_gain must be in [0, 1], got {self.yaw_disturbance_gain!r}")
        if not self.sqp_tol > 0:
            raise ValueError("sqp_tol must be positive")
        if self.hpipm_mode is not None and self.hpipm_mode not in HPIPM_MODES:
            raise ValueError(f"hpipm_mode must be None or one of {HPIPM_MODES}, got {self.hpipm_mode!r}")
        if not isinstance(self.codegen, bool):
            raise ValueError(f"codegen must be a bool, got {self.codegen!r}")
        if not (isinstance(self.codegen_compiler, str) and self.codegen_compiler):
            raise ValueError(f"codegen_compiler must be a program name, got {self.codegen_compiler!r}")


class VbtMpc(Controller):
    """VBT-MPC (eqs. 7-12), built once with CasADi; see the module doc. ``compiled`` says what
    code generation achieved: "qp", "data" or "off"."""

    name: ClassVar[str] = "vbt-mpc"
    config_class: ClassVar[type[ControllerConfig]] = VbtMpcConfig
    config: VbtMpcConfig

    def __init__(self, model: TactileModel, config: VbtMpcConfig | None = None) -> None:
        super().__init__(model, config)
        cfg = self.config
        self.horizon = cfg.horizon
        self._exact = (cfg.solver != "rti") if cfg.exact_jacobians is None else cfg.exact_jacobians
        lower, upper = cfg.bounds.lower_array, cfg.bounds.upper_array
        # Twist components with equal bounds are constants; the rest are decision variables.
        self._free = [i for i in range(N_INPUTS) if lower[i] < upper[i]]
        self._fixed_twist = np.where(lower == upper, lower, 0.0)
        # Free components whose change is penalised: their previous values are extra states.
        self._du = [j for j, i in enumerate(self._free) if cfg.R_delta[i] > 0]
        self._layout()
        self._build(model)
        self._w: np.ndarray | None = None  # last solution, normalised
        self._predicted_next: np.ndarray | None = None  # x_1 of the last solution
        self.yaw_disturbance = 0.0  # d [rad/s]: the contour's turn rate under the sensor
        self._lam_g: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None
        self.last_iterations = 0

    # --- layout of the decision vector -----------------------------------------------------------

    def _layout(self) -> None:
        """w = [z_0 p_0 u_0 s_0 | ... | z_{N-1} p_{N-1} u_{N-1} s_{N-1} | z_N p_N], normalised.

        z: MPC state (MPC_STATE), p: previous values of the penalised twist components, u: free
        twist components, s: slacks. (z, p) is HPIPM's stage state, (u, s) its stage input.
        """
        N, nf, ndu = self.horizon, len(self._free), len(self._du)
        self._nx_aug = N_MPC_STATES + ndu
        self._nu_aug = nf + N_SOFT
        stage = self._nx_aug + self._nu_aug
        base = np.arange(N + 1)[:, None] * stage
        self._iz = base + np.arange(N_MPC_STATES)
        self._ip = base + N_MPC_STATES + np.arange(ndu)
        self._iu = base[:N] + self._nx_aug + np.arange(nf)
        self._is = base[:N] + self._nx_aug + nf + np.arange(N_SOFT)
        self._nw = N * stage + self._nx_aug
        self._u_scale = TWIST_SCALES[self._free]
        scale = np.ones(self._nw)
        scale[self._iz] = STATE_SCALES
        scale[self._ip] = self._u_scale[self._du]
        scale[self._iu] = self._u_scale
        self._scale = scale
        # Index arrays for the step, made once: gathering with them is the cheapest numpy can do.
        self._mpc_state = np.array(MPC_STATE)
        self._columns = np.array(COLUMNS)
        self._free_du = np.array(self._free, dtype=int)[self._du]
        shift = np.arange(self._nw)  # w[shift]: the solution moved one stage ahead, the last repeated
        for idx in (self._iz, self._ip, self._iu, self._is):
            shift[idx[:-1]] = idx[1:]
        self._shift = shift
        self._iz0, self._ip0 = self._iz[0], self._ip[0]

    def _full_state(self, z: ca.SX, columns: ca.SX) -> ca.SX:
        """x = (u1, v1, Z1, u2, v2, Z2, xi) from the MPC state and the columns."""
        return ca.vertcat(columns[0], z[0], z[1], columns[1], z[2], z[3], z[4:8])

    def _full_twist(self, u_free: ca.SX) -> ca.SX:
        entries = [ca.SX(float(v)) for v in self._fixed_twist]
        for j, i in enumerate(self._free):
            entries[i] = u_free[j]
        return ca.vertcat(*entries)

    def _stage_linearisation(self, model: TactileModel) -> ca.Function:
        """(z, u_free, model_params) -> (z_next, A, B) of the RK4 step, exact or approximate.

        The approximation (A = I + dt J + dt^2/2 J^2, B = dt Ju + dt^2/2 J Ju, with the continuous
        Jacobians at the RK4 midpoint) costs a quarter of the exact RK4 Jacobians and agrees with
        them to about 1e-4 relative; z_next is always the exact RK4 step, so the predictions and
        the constraint residuals are exact (an inexact-Jacobian RTI).
        """
        dt = self.config.dt
        z = ca.SX.sym("z", N_MPC_STATES)
        u = ca.SX.sym("u", len(self._free))
        # (columns, curvature, yaw disturbance): on a curve the contour turns under the sensor,
        # so the plant acts as if the yaw rate were w_z - v_x kappa (the model's curved twist,
        # with this stage's v_x), less the learned disturbance d where there is no kappa.
        params = ca.SX.sym("model_params", N_MODEL_PARAMS)
        columns, curvature, yaw_disturbance = params[0:2], params[2], params[3]
        rows = list(MPC_STATE)
        x = self._full_state(z, columns)
        nu = model.curved_twist_fn(self._full_twist(u), curvature) - ca.vertcat(
            ca.DM.zeros(5), yaw_disturbance
        )
        x_next = model.rk4_step_fn(x, nu, dt)[rows]
        if self._exact:
            A, B = ca.jacobian(x_next, z), ca.jacobian(x_next, u)
        else:
            f = model.dynamics_fn(x, nu)[rows]
            jac_fn = ca.Function("dynamics_jacobians", [z, u, params], [ca.jacobian(f, z), ca.jacobian(f, u)])
            Jz, Ju = jac_fn(z + dt / 2 * f, u, params)  # at the RK4 midpoint
            A = ca.SX.eye(N_MPC_STATES) + dt * Jz + dt**2 / 2 * (Jz @ Jz)
            B = dt * Ju + dt**2 / 2 * (Jz @ Ju)
        return ca.Function("vbt_mpc_stage_linearisation", [z, u, params], [x_next, A, B])

    def _build(self, model: TactileModel) -> None:
        cfg, N, nw = self.config, self.horizon, self._nw
        w = ca.SX.sym("w", nw)  # decision variables, normalised
        w_bar = ca.SX.sym("w_bar", nw)  # linearisation point, normalised
        # The points' u [px], the contour's curvature [1/m], the yaw disturbance [rad/s].
        model_params = ca.SX.sym("model_params", N_MODEL_PARAMS)
        scale = ca.DM(self._scale)
        w_phys, w_bar_phys = w * scale, w_bar * scale
        v_xd = ca.SX.sym("v_xd")
        xi_d = ca.SX.sym("xi_d", 4)
        cost_params = ca.vertcat(v_xd, xi_d)

        def at(v: ca.SX, idx: np.ndarray) -> ca.SX:
            return v[[int(i) for i in idx]]

        Q, QN = ca.DM(cfg.Q), ca.DM(cfg.Q_terminal)
        R = ca.DM([cfg.R[i] for i in self._free])
        Rd = ca.DM([cfg.R_delta[self._free[j]] for j in self._du])
        u_d = ca.vertcat(*[v_xd if i == 0 else ca.SX(0.0) for i in self._free])

        # --- cost (quadratic in w) ------------------------------------------------------------
        cost = 0
        for k in range(N):
            z_k, p_k = at(w_phys, self._iz[k]), at(w_phys, self._ip[k])
            u_k, s_k = at(w_phys, self._iu[k]), at(w_phys, self._is[k])
            if k > 0:  # z_0 is fixed: its cost is a constant
                cost += ca.dot(Q, (z_k[MPC_XI] - xi_d) ** 2)
            cost += ca.dot(R, (u_k - u_d) ** 2)
            if self._du:
                cost += ca.dot(Rd, (u_k[self._du] - p_k) ** 2)
            cost += cfg.slack_l1 * ca.sum1(s_k) + cfg.slack_l2 * ca.sumsqr(s_k)
        cost += ca.dot(QN, (at(w_phys, self._iz[N])[MPC_XI] - xi_d) ** 2)
        H = ca.hessian(cost, w)[0]
        if ca.depends_on(H, ca.vertcat(w, cost_params)):
            raise AssertionError("the MPC cost must be quadratic with a constant Hessian")
        # A tiny regularisation on the points' states (which carry no cost of their own) keeps
        # the stage Hessians positive definite for the QP solvers.
        self._H = ca.sparsify(ca.evalf(H) + 1e-8 * ca.DM.eye(nw))
        grad = ca.substitute(ca.gradient(cost, w), w, ca.DM.zeros(nw))
        # The gradient is affine in the cost parameters: g = G p + g_c, a numpy product a step.
        self._grad_matrix = ca.evalf(ca.jacobian(grad, cost_params)).full()
        self._grad_const = ca.evalf(ca.substitute(grad, cost_params, ca.DM.zeros(cost_params.numel())))
        self._grad_const = self._grad_const.full().ravel()

        # --- constraints: per stage [gap_k, soft rows_k] (HPIPM's order) ----------------------
        lin = self._stage_linearisation(model)
        # What code generation achieved: "off", "data" (the QP's data compiled), "qp" (the data and
        # HPIPM's solve compiled into one function, ``_qp_step_compiled``).
        self.compiled = "off"
        self._qp_step_compiled: ca.Function | None = None
        if cfg.solver == "ipopt":
            g_exact = self._constraints(w, lambda k, z_k, u_k: lin(z_k, u_k, model_params)[0])
        else:
            # The QP's data from the stage linearisations: the RK4 steps and their Jacobians at
            # the linearisation point, all stages at once (a map of one small function), then put
            # into the sparse constraint matrix. Both parts are plain SX functions, put together
            # (and compiled, ``codegen``) in ``_build_qp_step``.
            lin_map = lin.map(N)
            F_sym = ca.SX.sym("F", lin_map.sparsity_out(0))
            A_sym = ca.SX.sym("A", lin_map.sparsity_out(1))
            B_sym = ca.SX.sym("B", lin_map.sparsity_out(2))
            nz, nf = N_MPC_STATES, len(self._free)

            def gap(k: int, z_k: ca.SX, u_k: ca.SX) -> ca.SX:
                zb_k, ub_k = at(w_bar_phys, self._iz[k]), at(w_bar_phys, self._iu[k])
                A_k, B_k = A_sym[:, k * nz : (k + 1) * nz], B_sym[:, k * nf : (k + 1) * nf]
                return F_sym[:, k] + A_k @ (z_k - zb_k) + B_k @ (u_k - ub_k)

            g_lin = self._constraints(w, gap)
            A_qp = ca.jacobian(g_lin, w)
            g0 = ca.substitute(g_lin, w, ca.DM.zeros(nw))  # g_lin = A_qp w + g0
            assembly = ca.Function("vbt_mpc_qp_assembly", [F_sym, A_sym, B_sym, w_bar], [A_qp, g0])

        # --- bounds (normalised) --------------------------------------------------------------
        inf = np.inf
        lbx = np.full(nw, -inf)
        ubx = np.full(nw, inf)
        # The free components are the box's (v_x stays one at vmax 0). v_x's bound here is looser
        # than the clamp's +-vmax on the twist sent: on the contour v_x = v_xd = vmax exactly, and
        # a bound active at the optimum slowed HPIPM 2 to 5 times (mpc_step_quick.py --qp-vx-margin).
        held = cfg.held_bounds(QP_FORWARD_SPEED_MARGIN)
        lbx[self._iu] = held.lower_array[self._free] / self._u_scale
        ubx[self._iu] = held.upper_array[self._free] / self._u_scale
        lbx[self._is] = 0.0
        self._lbx, self._ubx = lbx, ubx

        # --- solvers -------------------------------------------------------------------------
        if cfg.solver == "ipopt":
            nlp = {"x": w, "p": ca.vertcat(cost_params, model_params), "f": cost, "g": g_exact}
            opts = {
                "ipopt.print_level": 0,
                "print_time": False,
                "ipopt.max_iter": cfg.ipopt_max_iter,
                "ipopt.tol": 1e-8,
                "ipopt.warm_start_init_point": "yes",
                "ipopt.mu_init": 1e-3,
                "ipopt.sb": "yes",
            }
            self._nlp = ca.nlpsol("vbt_mpc_ipopt", "ipopt", nlp, opts)
            return
        self._qp = self._make_qp(A_qp.sparsity())
        self._build_qp_step(lin, assembly, nz, nf)

    def _build_qp_step(self, lin: ca.Function, assembly: ca.Function, nz: int, nf: int) -> None:
        """The QP's data, and with code generation the QP's solution, as one function of numbers.

        Interpreted: an MX function (linearisation point, model parameters) -> (A, g0), then the
        QP solver called from Python (``_qp``). Compiled (``codegen``), best first: the data and
        HPIPM's solve in one C function (``_qp_step_compiled``, no CasADi interface in between);
        else the data function from compiled parts. Weights and bounds are arguments, not
        constants, so that controllers that differ only in those (tuning) share one library.
        """
        cfg, N, nw = self.config, self.horizon, self._nw

        def data_function(lin_fn: ca.Function, assembly_fn: ca.Function) -> ca.Function:
            w_bar = ca.MX.sym("w_bar", nw)
            params = ca.MX.sym("model_params", N_MODEL_PARAMS)
            w_bar_phys = w_bar * ca.DM(self._scale)
            z_bar = ca.reshape(w_bar_phys[[int(i) for i in self._iz[:N].ravel()]], nz, N)
            u_bar = ca.reshape(w_bar_phys[[int(i) for i in self._iu.ravel()]], nf, N)
            F, A, B = lin_fn.map(N)(z_bar, u_bar, params)
            A_qp, g0 = assembly_fn(F, A, B, w_bar)
            return ca.Function(
                "vbt_mpc_qp_data", [w_bar, params], [A_qp, g0], ["w_bar", "model_params"], ["a", "g0"]
            )

        self._qp_data_fn = data_function(lin, assembly)
        if not cfg.codegen:
            return
        if cfg.qp_solver == "hpipm":
            step = self._compiled_qp_step()
            if step is not None:
                self._qp_step_compiled = step
                self._bind_buffers(step)
                self.compiled = "qp"
                return
        parts = compile_functions([lin, assembly], "vbt_mpc_qp_parts", compiler=cfg.codegen_compiler)
        if parts is not None:
            self._qp_data_fn = data_function(parts[lin.name()], parts[assembly.name()])
            self.compiled = "data"

    def _bind_buffers(self, step: ca.Function) -> None:
        """Call the compiled step through numpy arrays bound to its arguments and results once:
        converting numpy arrays to CasADi's matrices costs about 30 us per vector of this size,
        more than the compiled QP data; a bound call copies nothing."""
        nw, na = self._nw, self._lbg.size
        self._args: list[np.ndarray] = [
            np.zeros(nw),  # w_bar
            np.zeros(N_MODEL_PARAMS),
            np.asarray(self._H.nonzeros(), dtype=float),  # constant
            np.zeros(nw),  # g
            np.ascontiguousarray(self._lbg, dtype=float),  # constant
            np.ascontiguousarray(self._ubg, dtype=float),  # constant
            np.zeros(nw),  # lbx
            np.zeros(nw),  # ubx
        ]
        self._results: list[np.ndarray] = [np.zeros(nw), np.zeros(na)]  # w, lam_a (unused)
        self._buffer, self._eval = step.buffer()
        for i, a in enumerate(self._args):
            self._buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self._results):
            self._buffer.set_res(i, memoryview(r))

    def _compiled_qp_step(self) -> ca.Function | None:
        """The QP data and HPIPM's solve compiled into one function, checked against the
        interpreted solver on one problem; None if compiling fails or the two disagree."""
        nw, na = self._nw, self._lbg.size
        w_bar = ca.MX.sym("w_bar", nw)
        params = ca.MX.sym("model_params", N_MODEL_PARAMS)
        h = ca.MX.sym("h", self._H.sparsity())
        g, lbg, ubg = ca.MX.sym("g", nw), ca.MX.sym("lbg", na), ca.MX.sym("ubg", na)
        lbx, ubx = ca.MX.sym("lbx", nw), ca.MX.sym("ubx", nw)
        A_qp, g0 = self._qp_data_fn(w_bar, params)
        sol = self._qp(h=h, g=g, a=A_qp, lba=lbg - g0, uba=ubg - g0, lbx=lbx, ubx=ubx, x0=w_bar)
        # lam_a is unused, but CasADi's HPIPM code writes it whether asked for or not.
        fn = ca.Function(
            "vbt_mpc_qp_step", [w_bar, params, h, g, lbg, ubg, lbx, ubx], [sol["x"], sol["lam_a"]]
        )
        compiled = compile_hpipm_function(fn, compiler=self.config.codegen_compiler)
        if compiled is None:
            return None
        # One problem solved both ways: a cold start at the desired features, moving at vmax.
        x = self.model.state_from_points(*self.model.points_on_columns(np.array(self.config.xi_desired)))
        lbx_v, ubx_v = self._bounds(x)
        w_bar_v = np.clip(self._initial_guess(x), lbx_v, ubx_v)
        params_v = np.array([*x[self._columns], 0.0, 0.0])
        g_v = self._grad_matrix @ np.r_[self.config.vmax, self.config.xi_desired] + self._grad_const
        try:
            w_ref = self._solve_qp_interpreted(w_bar_v, g_v, params_v, lbx_v, ubx_v)
            w_compiled = compiled(w_bar_v, params_v, self._H, g_v, self._lbg, self._ubg, lbx_v, ubx_v)[0]
        except (RuntimeError, ControllerError) as exc:
            reason = str(exc).strip().splitlines()[-1] if str(exc).strip() else repr(exc)
            report_once(("hpipm check", reason), f"compiled HPIPM off ({reason}); using CasADi's interface")
            return None
        w_compiled = w_compiled.full().ravel()
        if not np.allclose(w_compiled, w_ref, rtol=0.0, atol=1e-6):
            report_once(
                ("hpipm check", "differs"),
                "compiled HPIPM off: it differs from CasADi's HPIPM interface by"
                f" {np.max(np.abs(w_compiled - w_ref)):.3g}; using the interface",
            )
            return None
        return compiled

    def _constraints(self, w: ca.SX, gap: Callable[[int, ca.SX, ca.SX], ca.SX]) -> ca.SX:
        """g = [gap_0, soft rows_0 | ... ] (HPIPM's order) with gap(k, z_k, u_k) the prediction of
        z_{k+1} (physical units); sets the bounds ``_lbg``, ``_ubg``."""
        cfg, N, model = self.config, self.horizon, self.model
        w_phys = w * ca.DM(self._scale)

        def at(v: ca.SX, idx: np.ndarray) -> ca.SX:
            return v[[int(i) for i in idx]]

        z_scale = ca.DM(STATE_SCALES)
        p_scale = ca.DM(self._u_scale[self._du])
        v_lo = cfg.image_margin_px
        v_hi = model.intrinsics.height - cfg.image_margin_px
        limits = {9: cfg.delta_band, 1: (v_lo, v_hi), 4: (v_lo, v_hi), 2: cfg.depth_range, 5: cfg.depth_range}
        g, lbg, ubg = [], [], []
        inf = np.inf
        for k in range(N):
            z_k, u_k, s_k = at(w_phys, self._iz[k]), at(w_phys, self._iu[k]), at(w, self._is[k])
            z_next, p_next = at(w_phys, self._iz[k + 1]), at(w_phys, self._ip[k + 1])
            # Gaps scaled like the states, so that z_{k+1}'s coefficient is -I (HPIPM's form).
            gap_k = (gap(k, z_k, u_k) - z_next) / z_scale
            p_gap = (u_k[self._du] - p_next) / p_scale if self._du else ca.SX(0, 1)
            lower, upper, lo_b, hi_b = [], [], [], []
            for j, group in enumerate(SOFT_GROUPS):
                c = cfg.slack_scales[j]
                for i in group:
                    z_i = z_k[MPC_STATE.index(i)]
                    lower.append(z_i / c + s_k[j])
                    upper.append(z_i / c - s_k[j])
                    lo_b.append(limits[i][0] / c)
                    hi_b.append(limits[i][1] / c)
            g += [gap_k, p_gap, *lower, *upper]
            lbg += [np.zeros(self._nx_aug), lo_b, np.full(len(upper), -inf)]
            ubg += [np.zeros(self._nx_aug), np.full(len(lower), inf), hi_b]
        self._lbg = np.concatenate(lbg)
        self._ubg = np.concatenate(ubg)
        return ca.vertcat(*g)

    def _make_qp(self, a_sparsity: ca.Sparsity) -> ca.Function:
        cfg, N = self.config, self.horizon
        problem = {"h": self._H.sparsity(), "a": a_sparsity}
        if cfg.qp_solver == "hpipm":
            mode = cfg.hpipm_mode or "speed"
            opts = {
                "N": N,
                "nx": [self._nx_aug] * (N + 1),
                "nu": [self._nu_aug] * N + [0],
                "ng": [N_SOFT_ROWS] * N + [0],
                # HPIPM bounds every variable: "infinite" bounds become +-inf, in normalised units.
                "inf": 1e3,
                # Warm start from the shifted solution: about 4 interior-point iterations instead
                # of 19 in closed loop.
                "hpipm": {"mode": mode, "iter_max": 50, "warm_start": 1},
            }
        elif cfg.qp_solver == "qrqp":
            opts = {"print_iter": False, "print_header": False, "max_iter": 500}
        else:
            opts = {
                "osqp": {"verbose": False, "eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 20000},
                "warm_start_primal": True,
            }
        opts["error_on_fail"] = False  # ``_solve_qp`` reads the stats instead
        return ca.conic("vbt_mpc_qp", cfg.qp_solver, problem, opts)

    # --- the control step ------------------------------------------------------------------------

    def reset(self) -> None:
        super().reset()
        self._on_failure()
        self.yaw_disturbance = 0.0

    def _on_failure(self) -> None:
        self._w = None
        self._predicted_next = None
        self._lam_g = None
        self._lam_x = None

    def _initial_guess(self, x: np.ndarray) -> np.ndarray:
        """A cold start: hold the state, zero twist (a consistent trajectory: f(x, 0) = 0)."""
        w = np.zeros(self._nw)
        w[self._iz] = x[self._mpc_state] / STATE_SCALES
        return w

    def _shifted(self, w: np.ndarray) -> np.ndarray:
        """The previous solution moved one step ahead, the last stage repeated."""
        return w[self._shift]

    def _bounds(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The variables' bounds (normalised), z_0 fixed at the estimate x and the previous
        values of the penalised twist components at the twist sent last."""
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lbx[self._iz0] = ubx[self._iz0] = x[self._mpc_state] / STATE_SCALES
        lbx[self._ip0] = ubx[self._ip0] = self._last_twist[self._free_du] / self._u_scale[self._du]
        return lbx, ubx

    def _solve_qp(
        self, w_bar: np.ndarray, g: np.ndarray, model_params: np.ndarray, lbx: np.ndarray, ubx: np.ndarray
    ) -> np.ndarray:
        """The QP linearised at w_bar, solved: its solution w (normalised)."""
        if self._qp_step_compiled is None:
            return self._solve_qp_interpreted(w_bar, g, model_params, lbx, ubx)
        args = self._args
        args[0][:] = w_bar
        args[1][:] = model_params
        args[3][:] = g
        args[6][:] = lbx
        args[7][:] = ubx
        self._eval()
        if self._buffer.ret() != 0:  # the compiled HPIPM's failure: its status is not success
            raise ControllerError("QP failed")
        w = self._results[0].copy()
        if not np.all(np.isfinite(w)):
            raise ControllerError("QP returned non-finite numbers")
        return w

    def _solve_qp_interpreted(
        self, w_bar: np.ndarray, g: np.ndarray, model_params: np.ndarray, lbx: np.ndarray, ubx: np.ndarray
    ) -> np.ndarray:
        a, g0 = self._qp_data_fn(w_bar, model_params)
        g0 = g0.full().ravel()
        sol = self._qp(
            h=self._H, g=g, a=a, lba=self._lbg - g0, uba=self._ubg - g0, lbx=lbx, ubx=ubx, x0=w_bar
        )
        stats = self._qp.stats()
        if not stats.get("success", False):
            raise ControllerError(f"QP failed: {stats.get('return_status')}")
        w = sol["x"].full().ravel()
        if not np.all(np.isfinite(w)):
            raise ControllerError("QP returned non-finite numbers")
        return w

    def _control(
        self, t: float, x: np.ndarray, forward_speed_desired: float, curvature: float | None
    ) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        cost_params = np.concatenate([[forward_speed_desired], cfg.xi_desired])
        columns = x[self._columns]
        stage_curvature = 0.0  # the curvature each stage multiplies with its planned v_x
        if curvature is None:  # no estimate of the curve: learn its turn rate
            self._update_yaw_disturbance(x)
        elif cfg.curvature_prediction == "turn_rate":
            # The contour's turn rate at the speed the sensor moves now, held over the horizon.
            self.yaw_disturbance = curvature * max(self._last_twist[0], 0.0)
        else:
            self.yaw_disturbance = 0.0
            stage_curvature = curvature
        model_params = np.array([*columns, stage_curvature, self.yaw_disturbance])
        cold = self._w is None
        w_bar = self._initial_guess(x) if cold else self._shifted(self._w)
        lbx, ubx = self._bounds(x)
        w_bar = np.clip(w_bar, lbx, ubx)  # also puts the new estimate and previous twist in

        if cfg.solver == "ipopt":
            w = self._solve_ipopt(w_bar, np.concatenate([cost_params, model_params]), lbx, ubx)
        else:
            g = self._grad_matrix @ cost_params + self._grad_const
            max_iter = (
                cfg.sqp_max_iter if cfg.solver == "sqp" else (cfg.rti_initial_iterations if cold else 1)
            )
            w = w_bar
            for it in range(max_iter):
                w_new = self._solve_qp(w, g, model_params, lbx, ubx)
                self.last_iterations = it + 1
                if max_iter == 1:  # RTI: one iteration, no convergence test
                    w = w_new
                    break
                step = np.max(np.abs(w_new - w))
                w = w_new
                if step < cfg.sqp_tol:
                    break
        self._w = w
        twist = self._fixed_twist.copy()
        twist[self._free] = w[self._iu[0]] * self._u_scale
        predicted = self._predicted_states(w, columns)
        self._predicted_next = predicted[1].copy()
        return twist, predicted

    def _update_yaw_disturbance(self, x: np.ndarray) -> None:
        """Offset-free correction for curves: learn d from beta's one-step prediction error.

        The model knows straight contours only: dbeta/dt = -w_z. On a curve of curvature kappa,
        dbeta/dt = -(w_z - v_x kappa), so beta's prediction error over one step is
        (d - d_hat) dt. A low-gain integrator on it (``yaw_disturbance_gain`` per step) makes the
        MPC feed the turn rate forward and removes the steady beta error that a model without
        curvature would otherwise keep.
        """
        gain = self.config.yaw_disturbance_gain
        if gain <= 0 or self._predicted_next is None:
            return
        error = x[7] - self._predicted_next[7]
        error = (error + np.pi / 2) % np.pi - np.pi / 2  # beta is an undirected line's angle
        limit = self.config.bounds.upper[5] - self.config.bounds.lower[5]
        d = self.yaw_disturbance + gain * error / self.config.dt
        self.yaw_disturbance = float(np.clip(d, -limit, limit))

    def _predicted_states(self, w: np.ndarray, columns: np.ndarray) -> np.ndarray:
        states = np.empty((self.horizon + 1, N_STATES))
        states[:, self._mpc_state] = w[self._iz] * STATE_SCALES
        states[:, self._columns] = columns
        return states

    def _solve_ipopt(
        self, w_bar: np.ndarray, params: np.ndarray, lbx: np.ndarray, ubx: np.ndarray
    ) -> np.ndarray:
        args = {"x0": w_bar, "p": params, "lbx": lbx, "ubx": ubx, "lbg": self._lbg, "ubg": self._ubg}
        if self._lam_g is not None:
            args["lam_g0"] = self._lam_g
            args["lam_x0"] = self._lam_x
        sol = self._nlp(**args)
        stats = self._nlp.stats()
        self.last_iterations = int(stats.get("iter_count", 0))
        if not stats.get("success", False):
            raise ControllerError(f"IPOPT failed: {stats.get('return_status')}")
        self._lam_g = np.asarray(sol["lam_g"]).ravel()
        self._lam_x = np.asarray(sol["lam_x"]).ravel()
        return np.asarray(sol["x"]).ravel()

    # --- diagnostics -----------------------------------------------------------------------------

    def predicted_twists(self) -> np.ndarray | None:
        """The planned twists u_0..u_{N-1} of the last solve, N x 6 (None before the first)."""
        if self._w is None:
            return None
        twists = np.tile(self._fixed_twist, (self.horizon, 1))
        twists[:, self._free] = self._w[self._iu] * self._u_scale
        return twists

    def predicted_slacks(self) -> np.ndarray | None:
        """The soft constraints' slacks of the last solve, N x 3 (delta, v, Z), in slack units."""
        return None if self._w is None else self._w[self._is].copy()
