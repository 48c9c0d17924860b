"""Bring-up calibrations, the pure maths: arrays in, results out (the commands: services/tools/bringup.py).

1. **The colour-to-gradient model from ball presses** (`vbt calibrate-sensor`). A ball of known
   radius R pressed into the gel: inside the cap where the gel conforms to it, the gel's surface
   is the sphere's, and its gradient at a distance rho from the apex is rho / sqrt(R^2 - rho^2)
   whatever the press depth; so the gradients there are known from the apex's pixel and R alone.
   :func:`find_ball_press` finds the apex (the centroid of the colour change), the cap (inside the
   radius where the colour change peaks: the gel's steepest slope, still on the ball) and the
   visible contact circle (where the change falls to half its peak outside), and checks the press
   (found, radius plausible for R, not saturated, clear of the border). :func:`fit_ball_presses`
   fits the model of ``shared/perception/depth_from_rgb.py`` on the caps and on the pixels well
   outside the contact (gradient zero), leaving out the gel's rim between them, whose shape a real
   press does not reveal; :func:`check_ball_presses` reconstructs each press's depth with a model
   and compares it with the ball's shape in the cap.
2. **The contact band from a slow press** (`vbt identify-contact-band`). :func:`analyse_press`
   takes the commanded travel along the optical axis and the measured delta (NaN: no contour) and
   finds the first contact (the contour seen in ``min_run`` frames in a row), how delta follows the
   travel (a rigid edge: one for one), where the measurement stops following it (saturation) or
   the contour is lost, and the band of delta in between.
3. **The sensor-to-tool transform T_TC from touches of a known edge** (`vbt calibrate-mount`). Each
   touch gives the tool pose T_BT (joint states and the kinematics) and points of the edge in C
   (the tactile points, back-projected); every point mapped to B, T_BT T_TC p_C, must lie on the
   edge's line. :func:`solve_mount` is Gauss-Newton on the perpendicular distances from a first
   guess (the config's T_TC), with the residual, the parameters' standard errors and a warning
   when the poses leave a direction of T_TC unconstrained (the translation along the edge, when
   every touch has the same tool orientation).

Units: metres, radians; pixels only for image coordinates.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from shared.kinematics import check_transform
from shared.perception.depth_from_rgb import (
    ColourGradientModel,
    colour_change,
    depth_from_rgb,
    depth_gradients,
    fit_colour_to_gradient,
)
from shared.perception.render import TactileFrame, ball_depth_map
from shared.tactile_model import SensorIntrinsics

# --- 1. ball presses -------------------------------------------------------------------------------

MIN_PEAK_LEVELS = 12.0  # a press changes the colour by more than this (8-bit levels, after the blur)
MIN_CAP_PX = 4.0  # the cap (where the colour change peaks) must be this wide at least
MAX_CONTACT_TO_BALL = 0.9  # the contact radius stays below this share of the ball's radius
MAX_SATURATED = 0.2  # share of the contact's pixels at 0 or 255 in some channel (left out of the fit)
BORDER_MARGIN_PX = 8.0  # the contact circle keeps this far from the image's border
FAR_FACTOR = 2.2  # pixels beyond this many contact radii count as untouched (the gel's rim fades)


@dataclass(frozen=True)
class BallPress:
    """One press of the calibration ball as found in an image (see the module docstring).

    ``centre_px`` (u, v): the apex's pixel; ``cap_radius_px``: the cap used for the fit;
    ``contact_radius_px``: the visible contact circle; ``press_m``: the press depth that circle
    gives with the ball's radius; ``saturated``: the share of the contact's pixels clipped;
    ``problems``: why the press cannot be used (empty: it can).
    """

    centre_px: tuple[float, float]
    cap_radius_px: float
    contact_radius_px: float
    press_m: float
    peak_levels: float
    saturated: float
    problems: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return not self.problems


def _radial_profile(values: np.ndarray, centre: tuple[float, float], max_r: int) -> np.ndarray:
    h, w = values.shape
    v, u = np.mgrid[0:h, 0:w]
    r = np.hypot(u - centre[0], v - centre[1]).astype(np.int32).ravel()
    keep = r < max_r
    sums = np.bincount(r[keep], weights=values.ravel()[keep], minlength=max_r)
    counts = np.bincount(r[keep], minlength=max_r)
    profile = sums / np.maximum(counts, 1)
    return np.convolve(profile, np.ones(3) / 3.0, mode="same")  # against the pixel noise of thin rings


def find_ball_press(
    rgb: np.ndarray,
    background: np.ndarray,
    ball_radius_m: float,
    intrinsics: SensorIntrinsics | None = None,
    blur_sigma_px: float = 1.0,
) -> BallPress:
    """The press of a ball of radius ``ball_radius_m`` in ``rgb`` against ``background`` (both
    RGB uint8 of the sensor's size), with the reasons it cannot be used (``BallPress.problems``)."""
    k = intrinsics or SensorIntrinsics()
    if not (math.isfinite(ball_radius_m) and 0.0 < ball_radius_m < 0.05):
        raise ValueError(f"the ball's radius must be in (0, 0.05) m, got {ball_radius_m}")
    for name, img in (("rgb", rgb), ("background", background)):
        if np.shape(img) != (k.height, k.width, 3) or np.asarray(img).dtype != np.uint8:
            raise ValueError(f"{name} must be a {k.width} x {k.height} RGB uint8 image")
    _, levels = colour_change(rgb, background, blur_sigma_px)
    peak = float(np.quantile(levels, 0.999))
    nothing = BallPress((math.nan, math.nan), 0.0, 0.0, 0.0, peak, 0.0)
    if peak < MIN_PEAK_LEVELS:
        return _with(nothing, f"no contact found (the colour changed by {peak:.0f} levels at most)")
    blob = (levels > 0.3 * peak).astype(np.uint8)
    blob = cv2.morphologyEx(blob, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(blob)
    if n < 2:
        return _with(nothing, "no contact found (no region of changed colour)")
    # The ring of a ball press is one region; its centroid, weighted by the change, is the apex
    # (the three lights' asymmetry shifts it by a pixel or two, well inside the cap).
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    v, u = np.nonzero(labels == largest)
    weight = levels[v, u].astype(np.float64)
    centre = (float(np.sum(u * weight) / weight.sum()), float(np.sum(v * weight) / weight.sum()))
    max_r = int(min(k.width, k.height) // 2)
    profile = _radial_profile(levels, centre, max_r)
    r_peak = int(np.argmax(profile))
    below = np.flatnonzero(profile[r_peak:] < 0.5 * profile[r_peak])
    r_contact = float(r_peak + below[0]) if below.size else float(max_r)
    cap = 0.9 * r_peak  # inside the steepest ring the gel is on the ball
    a_m = r_contact * k.z_rest / k.f
    R = ball_radius_m
    press = R - math.sqrt(R * R - a_m * a_m) if a_m < R else math.nan
    h, w = levels.shape
    vv, uu = np.mgrid[0:h, 0:w]
    inside = np.hypot(uu - centre[0], vv - centre[1]) < r_contact
    img = np.asarray(rgb)
    clipped = ((img >= 255) | (img <= 0)).any(axis=2)
    saturated = float(clipped[inside].mean()) if inside.any() else 0.0
    problems = []
    if cap < MIN_CAP_PX:
        problems.append(f"the contact is too small ({r_contact:.0f} px): press harder")
    if a_m >= MAX_CONTACT_TO_BALL * R:
        problems.append(
            f"the contact circle ({a_m * 1e3:.2f} mm radius) is too large for a ball of "
            f"{R * 1e3:.2f} mm: press lighter, or check --ball-radius-mm"
        )
    if saturated > MAX_SATURATED:
        problems.append(f"saturated ({100 * saturated:.1f} % of the contact clipped): press lighter")
    m = r_contact + BORDER_MARGIN_PX
    if not (m <= centre[0] <= k.width - 1 - m and m <= centre[1] <= k.height - 1 - m):
        problems.append("too close to the image's border: press nearer the middle")
    return BallPress(centre, cap, r_contact, press, peak, saturated, tuple(problems))


def _with(press: BallPress, problem: str) -> BallPress:
    return BallPress(
        press.centre_px,
        press.cap_radius_px,
        press.contact_radius_px,
        press.press_m,
        press.peak_levels,
        press.saturated,
        (*press.problems, problem),
    )


def ball_truth(
    press: BallPress,
    ball_radius_m: float,
    intrinsics: SensorIntrinsics | None = None,
    rgb: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(the gel's depth Z [m] if it took the ball's shape, (H, W) float32; the cap's pixels; the
    pixels well outside the contact), for a usable press; with ``rgb``, its clipped pixels (and
    their neighbours) are left out of both masks: their colour says nothing."""
    k = intrinsics or SensorIntrinsics()
    if not press.ok:
        raise ValueError(f"an unusable press has no truth: {'; '.join(press.problems)}")
    ball = ball_depth_map(press.centre_px, ball_radius_m, press.press_m, k)
    depth = np.minimum(ball, np.float32(k.z_rest)).astype(np.float32)
    v, u = np.mgrid[0 : k.height, 0 : k.width]
    r = np.hypot(u - press.centre_px[0], v - press.centre_px[1])
    cap, far = r < press.cap_radius_px, r > FAR_FACTOR * press.contact_radius_px
    if rgb is not None:
        img = np.asarray(rgb)
        clipped = ((img >= 255) | (img <= 0)).any(axis=2).astype(np.uint8)
        usable = ~cv2.dilate(clipped, np.ones((3, 3), np.uint8)).astype(bool)
        cap, far = cap & usable, far & usable
    return depth, cap, far


@dataclass(frozen=True)
class PressCheck:
    """How a model's depth matches the ball's shape in one press's cap: the RMS error of the
    indentation [m] (the constant removed: the shape, not the absolute press), the press depth
    [m] and the reconstruction's peak indentation [m]."""

    rms_m: float
    press_m: float
    peak_m: float

    @property
    def relative(self) -> float:
        return self.rms_m / self.press_m if self.press_m > 0 else math.inf


@dataclass(frozen=True)
class SensorFit:
    """A fitted colour model and what was measured of it: the gradient residual on the caps
    (RMS, dimensionless, and as a share of the gradients' RMS), each press's in-sample depth
    check and, with three presses or more, each press's check with the model fitted without it."""

    model: ColourGradientModel
    gradient_rms: float
    gradient_relative: float
    checks: list[PressCheck]
    holdout: list[PressCheck] = field(default_factory=list)


def _frame(rgb: np.ndarray, depth: np.ndarray) -> TactileFrame:
    nan3 = np.full(3, np.nan)
    return TactileFrame(
        rgb=rgb,
        depth=depth,
        contact_mask=depth < depth.max(),
        contour_px=np.zeros((0, 2), np.float32),
        s1=nan3,
        s2=nan3.copy(),
        xi=np.full(4, np.nan),
    )


def _fit(
    images: Sequence[np.ndarray],
    background: np.ndarray,
    truths: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    k: SensorIntrinsics,
    degree: int,
) -> ColourGradientModel:
    frames = [_frame(np.asarray(img), t[0]) for img, t in zip(images, truths, strict=True)]
    known = [(t[1], t[2]) for t in truths]
    return fit_colour_to_gradient(
        frames, background, k, degree=degree, rng=np.random.default_rng(0), known=known
    )


def check_press(
    model: ColourGradientModel,
    rgb: np.ndarray,
    background: np.ndarray,
    truth: tuple[np.ndarray, np.ndarray, np.ndarray],
    intrinsics: SensorIntrinsics | None = None,
) -> PressCheck:
    """The model's depth of one press against the ball's shape in its cap (see :class:`PressCheck`)."""
    k = intrinsics or model.intrinsics
    depth_true, cap, _ = truth
    h = k.z_rest - depth_from_rgb(rgb, background, model, k).astype(np.float64)
    h_true = k.z_rest - depth_true.astype(np.float64)
    error = (h - h_true)[cap]
    error -= error.mean()  # the shape: the press depth itself comes from the contact circle
    return PressCheck(float(np.sqrt(np.mean(error**2))), float(h_true.max()), float(h.max()))


def fit_ball_presses(
    images: Sequence[np.ndarray],
    background: np.ndarray,
    presses: Sequence[BallPress],
    ball_radius_m: float,
    intrinsics: SensorIntrinsics | None = None,
    degree: int = 3,
) -> SensorFit:
    """The colour-to-gradient model fitted on usable ball presses, with its residuals and depth
    checks (see :class:`SensorFit`); ValueError with fewer than two usable presses."""
    k = intrinsics or SensorIntrinsics()
    if len(images) != len(presses):
        raise ValueError(f"{len(images)} images but {len(presses)} presses")
    bad = [i for i, p in enumerate(presses) if not p.ok]
    if bad:
        raise ValueError(f"presses {bad} are not usable: {'; '.join(presses[bad[0]].problems)}")
    if len(presses) < 2:
        raise ValueError(f"a fit needs at least 2 usable presses, got {len(presses)}")
    truths = [
        ball_truth(p, ball_radius_m, k, np.asarray(img)) for p, img in zip(presses, images, strict=True)
    ]
    model = _fit(images, background, truths, k, degree)
    predicted, wanted = [], []
    for img, (depth, cap, _) in zip(images, truths, strict=True):
        gx, gy = model.predict_gradients(np.asarray(img), background)
        tx, ty = depth_gradients(depth, k)
        predicted.append(np.stack([gx[cap], gy[cap]], axis=1))
        wanted.append(np.stack([tx[cap], ty[cap]], axis=1))
    P, T = np.concatenate(predicted), np.concatenate(wanted)
    gradient_rms = float(np.sqrt(np.mean((P - T) ** 2)))
    relative = gradient_rms / max(float(np.sqrt(np.mean(T**2))), 1e-12)
    checks = [
        check_press(model, np.asarray(img), background, t, k) for img, t in zip(images, truths, strict=True)
    ]
    holdout = []
    if len(presses) >= 3:
        for i in range(len(presses)):
            rest = [j for j in range(len(presses)) if j != i]
            m_i = _fit([images[j] for j in rest], background, [truths[j] for j in rest], k, degree)
            holdout.append(check_press(m_i, np.asarray(images[i]), background, truths[i], k))
    return SensorFit(model, gradient_rms, relative, checks, holdout)


# --- 2. the contact band -------------------------------------------------------------------------


@dataclass(frozen=True)
class ContactBand:
    """What a slow press shows (see :func:`analyse_press`). Travels [m] along the optical axis
    from the start; deltas [m]. ``band_m`` (lo, hi): the delta the measurement holds in;
    ``slope``: measured delta per commanded travel (-1 for a rigid edge and a true depth scale);
    ``end``: why the usable part ended ("deepest press", "saturated", "contour lost")."""

    first_contact_travel_m: float
    delta_at_contact_m: float
    deepest_usable_travel_m: float
    band_m: tuple[float, float]
    slope: float
    residual_rms_m: float
    end: str
    warnings: tuple[str, ...] = ()

    @property
    def delta_desired_m(self) -> float:
        return 0.5 * (self.band_m[0] + self.band_m[1])


def analyse_press(
    travel_m: Sequence[float] | np.ndarray,
    delta_m: Sequence[float] | np.ndarray,
    min_run: int = 3,
    window: int = 5,
    saturation_ratio: float = 0.5,
) -> ContactBand:
    """The contact band of a press recorded as the commanded travel (increasing, toward the
    surface) and the measured delta (NaN where no contour was found).

    First contact: the first of ``min_run`` samples in a row with a contour. The usable part runs
    from there until the contour is lost for ``min_run`` samples, or delta's local slope (over
    ``window`` samples) falls below ``saturation_ratio`` of the slope over the usable part's first
    half (the measurement no longer follows the press), or the press's end. ValueError when there
    is no contact or too little of it to fit.
    """
    s = np.asarray(travel_m, dtype=float)
    d = np.asarray(delta_m, dtype=float)
    if s.ndim != 1 or s.shape != d.shape or len(s) < min_run + window:
        raise ValueError(f"travel and delta must be 1D of the same length >= {min_run + window}")
    if not np.all(np.isfinite(s)) or np.any(np.diff(s) < 0.0):
        raise ValueError("the travel must be finite and never decrease (a press, not a retreat)")
    seen = np.isfinite(d)
    runs = np.convolve(seen.astype(int), np.ones(min_run, int), mode="valid") == min_run
    if not runs.any():
        raise ValueError(
            f"no contact: the contour was never seen in {min_run} frames in a row "
            f"(the press went {1e3 * (s[-1] - s[0]):.2f} mm)"
        )
    i0 = int(np.argmax(runs))
    end_reason, i1 = "deepest press", len(s)
    lost = np.convolve((~seen[i0:]).astype(int), np.ones(min_run, int), mode="valid") == min_run
    if lost.any():
        i1, end_reason = i0 + int(np.argmax(lost)), "contour lost"
    idx = np.arange(i0, i1)[seen[i0:i1]]
    if len(idx) < 2 * window:
        raise ValueError(
            f"too little contact to fit: {len(idx)} frames with a contour after the first contact "
            f"(press deeper or slower: at least {2 * window})"
        )
    half = idx[: max(window, len(idx) // 2)]
    slope0 = float(np.polyfit(s[half], d[half], 1)[0])
    # Saturation: the local slope (a sliding fit) falls well below the early slope.
    for j in range(len(half), len(idx) - window + 1):
        w = idx[j : j + window]
        local = float(np.polyfit(s[w], d[w], 1)[0])
        if abs(local) < saturation_ratio * abs(slope0):
            idx, end_reason = idx[:j], "saturated"
            break
    slope, intercept = np.polyfit(s[idx], d[idx], 1)
    residual = d[idx] - (slope * s[idx] + intercept)
    band = (float(np.min(d[idx])), float(np.max(d[idx[:min_run]])))
    warnings = []
    if not 0.7 <= -slope <= 1.3:
        warnings.append(
            f"delta follows the press at {-slope:.2f} mm per mm, not about 1: on a rigid edge this "
            "means the depth from RGB misreads the indentation (recalibrate: vbt calibrate-sensor), "
            "or the edge is compliant"
        )
    if band[1] - band[0] < 0.5e-3:
        warnings.append(f"the band is only {1e3 * (band[1] - band[0]):.2f} mm wide: press deeper")
    return ContactBand(
        first_contact_travel_m=float(s[i0]),
        delta_at_contact_m=float(d[i0]),
        deepest_usable_travel_m=float(s[idx[-1]]),
        band_m=band,
        slope=float(slope),
        residual_rms_m=float(np.sqrt(np.mean(residual**2))),
        end=end_reason,
        warnings=tuple(warnings),
    )


# --- 3. the sensor-to-tool transform ---------------------------------------------------------------


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _exp_so3(w: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(w))
    K = _skew(w)
    if theta < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + math.sin(theta) / theta * K + (1.0 - math.cos(theta)) / theta**2 * (K @ K)


@dataclass(frozen=True)
class EdgeTouch:
    """One touch of the edge: the tool pose T_BT (4 x 4, from the joint states) and points of the
    edge in the sensor frame C, (N, 3) [m] (the tactile points s1, s2 back-projected)."""

    T_BT: np.ndarray
    points_C: np.ndarray  # noqa: N815 (the frame's name)


@dataclass(frozen=True)
class MountFit:
    """The fitted T_TC, the RMS distance of the mapped points from the edge [m], each
    parameter's standard error (translation [m] x, y, z in T; rotation [rad] about x, y, z of T),
    the singular values of the scaled Jacobian, and the warnings (poorly constrained directions)."""

    T_TC: np.ndarray
    residual_rms_m: float
    std_error: np.ndarray
    singular_values: np.ndarray
    warnings: tuple[str, ...]
    iterations: int


def back_project(s: np.ndarray, intrinsics: SensorIntrinsics | None = None) -> np.ndarray:
    """A tactile point s = (u [px], v [px], Z [m]) as the point (X, Y, Z) in C [m]."""
    k = intrinsics or SensorIntrinsics()
    u, v, Z = (float(x) for x in s)
    return np.array([(u - k.cx) * Z / k.f, (v - k.cy) * Z / k.f, Z])


def _edge_basis(direction: np.ndarray) -> np.ndarray:
    d = direction / np.linalg.norm(direction)
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    n1 = np.cross(d, a)
    n1 /= np.linalg.norm(n1)
    return np.stack([n1, np.cross(d, n1)])  # (2, 3): the plane perpendicular to the edge


MOUNT_LEVER_M = 0.05  # a rotation's scale in the observability check: 1 mrad ~ 0.05 mm at this lever
_NAMES = ("x", "y", "z")


def solve_mount(
    touches: Sequence[EdgeTouch],
    edge_point_B: Sequence[float],
    edge_direction_B: Sequence[float],
    T_TC_guess: np.ndarray,
    max_iterations: int = 50,
    min_singular: float = 0.01,
) -> MountFit:
    """T_TC from touches of an edge whose line in B passes through ``edge_point_B`` along
    ``edge_direction_B`` (see the module docstring). ``min_singular``: the smallest singular value
    of the Jacobian, scaled per parameter (metres; radians times :data:`MOUNT_LEVER_M`, about C's axes) and by
    the square root of the number of points, below which a direction counts as unconstrained."""
    T0 = check_transform(T_TC_guess, "T_TC_guess")
    e0 = np.asarray(edge_point_B, dtype=float)
    d = np.asarray(edge_direction_B, dtype=float)
    if e0.shape != (3,) or d.shape != (3,) or not (np.all(np.isfinite(e0)) and np.all(np.isfinite(d))):
        raise ValueError("the edge needs a point and a direction in the base frame, 3 finite numbers each")
    if np.linalg.norm(d) < 1e-9:
        raise ValueError("the edge's direction is zero")
    N = _edge_basis(d)
    Ts, Ps = [], []
    for i, t in enumerate(touches):
        T = check_transform(t.T_BT, f"touch {i}: T_BT")
        P = np.asarray(t.points_C, dtype=float).reshape(-1, 3)
        if not np.all(np.isfinite(P)):
            raise ValueError(f"touch {i}: the edge's points are not finite")
        Ts.append(T)
        Ps.append(P)
    n_points = sum(len(P) for P in Ps)
    if n_points < 4:
        raise ValueError(f"the fit needs at least 4 edge points (2 touches), got {n_points}")

    def residuals(R: np.ndarray, p: np.ndarray) -> np.ndarray:
        out = []
        for T, P in zip(Ts, Ps, strict=True):
            Q = (P @ R.T + p) @ T[:3, :3].T + T[:3, 3] - e0
            out.append(Q @ N.T)
        return np.concatenate(out).ravel()

    def jacobian(R: np.ndarray) -> np.ndarray:
        # d/dp: R_BT; d/dw (R = R0 exp(w)), at w = 0: -R_BT R [P]x.
        rows = []
        for T, P in zip(Ts, Ps, strict=True):
            RB = T[:3, :3]
            for x in P:
                J3 = np.hstack([RB, -RB @ R @ _skew(x)])
                rows.append(N @ J3)
        return np.vstack(rows)

    R, p = T0[:3, :3].copy(), T0[:3, 3].copy()
    iterations = 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007 (the count is reported)
        r = residuals(R, p)
        J = jacobian(R)
        step = np.linalg.lstsq(J, -r, rcond=1e-10)[0]
        p = p + step[:3]
        R = R @ _exp_so3(step[3:])
        if np.linalg.norm(step[:3]) < 1e-10 and np.linalg.norm(step[3:]) < 1e-9:
            break
    r = residuals(R, p)
    J = jacobian(R)
    scale = np.r_[np.ones(3), np.full(3, MOUNT_LEVER_M)]  # parameters in metres of motion at the lever
    Js = J / scale / math.sqrt(n_points)
    _, sv, Vt = np.linalg.svd(Js, full_matrices=False)
    dof = max(len(r) - 6, 1)
    sigma2 = float(r @ r) / dof
    cov = np.linalg.pinv(J.T @ J) * sigma2
    warnings = []
    for value, vec in zip(sv, Vt, strict=True):
        if value < min_singular:
            parts = vec / np.max(np.abs(vec))
            what = ", ".join(
                f"{'translation' if j < 3 else 'rotation'} {_NAMES[j % 3]} ({parts[j]:+.2f})"
                for j in np.argsort(-np.abs(parts))[:2]
                if abs(parts[j]) > 0.3
            )
            warnings.append(
                f"the touches hardly constrain {what} of T_TC (singular value {value:.3f} < {min_singular}): "
                "touch again with the tool turned differently (about its z and tilted), at other places"
            )
    T_TC = np.eye(4)
    T_TC[:3, :3], T_TC[:3, 3] = R, p
    residual_rms = float(np.sqrt(np.mean(r.reshape(-1, 2).__pow__(2).sum(axis=1))))
    return MountFit(
        T_TC=T_TC,
        residual_rms_m=residual_rms,
        std_error=np.sqrt(np.maximum(np.diag(cov), 0.0)),
        singular_values=sv,
        warnings=tuple(warnings),
        iterations=iterations,
    )
