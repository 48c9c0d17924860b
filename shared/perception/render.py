"""A GelSight Mini-like tactile image renderer (docs/design.md, "The simulator").

Three stages, each a plain function of numbers:

1. **Geometry** (:func:`ridge_depth_map`, :func:`ball_depth_map`): the object's surface depth Z in
   the sensor camera frame C (metres, z along the optical axis toward the gel) seen along each
   pixel's ray. Ridges are 3D crest polylines with a cross-section profile; the surface is a height
   field over the camera's x-y plane, intersected with each ray by a short fixed-point iteration
   (the lateral position of a ray depends on the depth it is evaluated at). ``np.inf`` marks rays
   that meet no surface.
2. **Gel** (:class:`TactileRenderer`): the object's penetration ``z_rest - Z`` loads an
   elastomer whose response is a sum of Gaussians (Taxim's idea); three projected steps of the
   contact problem add load where the gel has not yet reached the object (so a ridge's ends are
   pressed as its middle), with a slight bulge; the gel then conforms where the object touches
   it (so a sharp crest stays sharp), drapes down from cliffs at no more than a slope of 2, never
   passes through the object and falls off smoothly around the contact. Its gradients give the
   surface normals.
3. **Shading**: three coloured lights at low elevation (red from the top of the image, green from
   the right, blue from the bottom, as measured on real Mini frames), Lambertian with some colour
   cross-talk, as a ratio to the flat gel's shading applied to the sensor's background image (a
   parametric, vignetted fit of a real Mini background, or a real image), then the optics' blur
   and the camera's noise.

The default parameters were measured on the real frames in ``tests/data/gelsight-mini-real``
(see ``docs/img/real_vs_rendered.png`` and ``benchmarks/render_compare.py``): the background
polynomial fitted on ``background.png``; the noise std (2.4, 1.95, 3.2) per channel from the
high-pass residual of the contact frames away from the contact (white, channels uncorrelated);
the optics' blur sigma 0.7 px from the 10-90 % width (1.75 px) of the sharp crest transition;
lights and gel fitted (torch, offline) to cross-sections of the four straight edge frames.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import cv2
import numpy as np

from shared.tactile_model import SensorIntrinsics, TactileModel

ProfileShape = Literal["rounded", "trapezoid", "triangular"]
_SHAPES = ("rounded", "trapezoid", "triangular")

# Degree-6 polynomial of background.png (specks removed) per channel (R, G, B), in
# x = (u - cx) / 160, y = (v - cy) / 160; terms x^i y^j in the order of _POLY_TERMS. Residual std
# 1.1, 0.7, 1.4 levels.
_POLY_DEGREE = 6
_POLY_TERMS: tuple[tuple[int, int], ...] = tuple(
    (i, j) for i in range(_POLY_DEGREE + 1) for j in range(_POLY_DEGREE + 1 - i)
)
# fmt: off
_MINI_BACKGROUND: tuple[tuple[float, ...], ...] = (
    (156.64, 36.85, -301.76, 17.46, 346.59, -85.09, -110.12, -6.32, 7.95, 4.0, -11.23, 8.29, -0.15,
     -162.1, -58.84, 362.98, 47.48, -279.27, 13.43, -6.07, -8.87, 8.67, 97.45, 24.51, -110.7, -6.53, 1.05,
     -22.46),
    (165.08, -17.67, -12.49, -14.38, -87.04, 25.42, 87.17, 5.56, -0.02, 0.53, -3.75, -13.07, -8.59,
     -35.71, 11.7, -14.66, -2.05, 30.2, -35.41, -0.57, 15.26, 8.74, -32.55, -6.16, 6.94, 18.55, 1.89,
     38.82),
    (210.17, -64.95, -262.58, 21.77, 539.09, 58.32, -414.18, -2.18, 12.08, 21.01, -36.26, -29.31, 18.74,
     -49.9, 38.68, -6.07, -37.6, -41.71, 5.14, -12.45, -3.84, 16.99, -16.18, -4.29, 49.33, -1.73, 5.13,
     16.82),
)
# fmt: on


# --- geometry ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RidgeProfile:
    """Cross-section of a ridge, perpendicular to its crest (in the camera's x-y plane).

    ``height``: crest above the ridge's base [m]; ``width``: full base width [m]. The surface's
    depth at lateral distance d from the crest is ``Z_crest + height * (1 - g(d / half_width))``
    with g = 1 at the crest and 0 at the base. ``asymmetry`` in (-1, 1) widens the left flank
    (the side with positive image cross product of the crest direction) by ``1 + asymmetry`` and
    narrows the right one by ``1 - asymmetry``, like a tilted cube edge. ``end_caps``: "round"
    (the profile swept around the ends) or "flat" (the ridge stops square at its ends, like the
    end faces of a cube). ``top_fraction``: the flat top's share of the half-width (trapezoid).
    """

    height: float
    width: float
    shape: ProfileShape = "rounded"
    asymmetry: float = 0.0
    end_caps: Literal["round", "flat"] = "round"
    top_fraction: float = 0.3

    def __post_init__(self) -> None:
        if not (math.isfinite(self.height) and self.height > 0):
            raise ValueError(f"RidgeProfile.height must be positive, got {self.height}")
        if not (math.isfinite(self.width) and self.width > 0):
            raise ValueError(f"RidgeProfile.width must be positive, got {self.width}")
        if self.shape not in _SHAPES:
            raise ValueError(f"RidgeProfile.shape must be one of {_SHAPES}, got {self.shape!r}")
        if not -1.0 < self.asymmetry < 1.0:
            raise ValueError(f"RidgeProfile.asymmetry must be in (-1, 1), got {self.asymmetry}")
        if self.end_caps not in ("round", "flat"):
            raise ValueError(f"RidgeProfile.end_caps must be 'round' or 'flat', got {self.end_caps!r}")
        if not 0.0 <= self.top_fraction < 1.0:
            raise ValueError(f"RidgeProfile.top_fraction must be in [0, 1), got {self.top_fraction}")

    def shape_fn(self, rho: np.ndarray) -> np.ndarray:
        """g(rho), rho = distance / half-width >= 0: 1 at the crest, 0 at and beyond the base."""
        rho = np.minimum(rho, 1.0)
        if self.shape == "triangular":
            return 1.0 - rho
        if self.shape == "rounded":
            return 0.5 * (1.0 + np.cos(np.pi * rho))
        return np.clip((1.0 - rho) / (1.0 - self.top_fraction), 0.0, 1.0)


@dataclass(frozen=True)
class Bump:
    """A spherical cap: a sphere of ``radius`` [m] whose smallest-Z point is ``apex`` (in C, metres)."""

    apex: tuple[float, float, float]
    radius: float

    def __post_init__(self) -> None:
        if len(self.apex) != 3 or not all(math.isfinite(c) for c in self.apex) or self.apex[2] <= 0:
            raise ValueError(f"Bump.apex must be a finite 3D point with Z > 0, got {self.apex}")
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"Bump.radius must be positive, got {self.radius}")


def _pixel_rays(k: SensorIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Normalised ray coordinates (X/Z, Y/Z) of every pixel centre, float64 (H, W)."""
    v, u = np.mgrid[0 : k.height, 0 : k.width].astype(np.float64)
    return (u - k.cx) / k.f, (v - k.cy) / k.f


def _check_intrinsics(k: SensorIntrinsics) -> None:
    if k.width <= 2 or k.height <= 2 or not (k.f > 0 and k.z_rest > 0):
        raise ValueError(f"invalid sensor intrinsics {k}")


def _sphere_depth(ax: np.ndarray, ay: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Depth Z of the first intersection of each ray t (ax, ay, 1) with a sphere, inf if none."""
    dd = ax * ax + ay * ay + 1.0
    dc = ax * centre[0] + ay * centre[1] + centre[2]
    disc = dc * dc - dd * (float(centre @ centre) - radius * radius)
    with np.errstate(invalid="ignore"):
        t = (dc - np.sqrt(disc)) / dd
    return np.where(disc >= 0.0, t, np.inf)


def _segment_window(
    a: np.ndarray,
    b: np.ndarray,
    reach: float,
    z_span: tuple[float, float],
    ray0: tuple[float, float],
    f_u: float,
    shape: tuple[int, int],
) -> tuple[slice, slice] | None:
    """The pixel box (rows, columns) whose rays pass within ``reach`` of the segment a-b's x-y
    projection at depths in ``z_span``; ``ray0`` = (X/Z, Y/Z) of pixel (0, 0), ``f_u`` the focal
    length in pixels. None if the box is empty."""
    lo, hi = z_span
    h, w = shape
    ranges = []
    for lat_min, lat_max, r0, n in (
        (min(a[0], b[0]) - reach, max(a[0], b[0]) + reach, ray0[0], w),
        (min(a[1], b[1]) - reach, max(a[1], b[1]) + reach, ray0[1], h),
    ):
        rays = (lat_min / lo, lat_min / hi, lat_max / lo, lat_max / hi)
        i0 = max(int(np.floor((min(rays) - r0) * f_u)) - 1, 0)
        i1 = min(int(np.ceil((max(rays) - r0) * f_u)) + 2, n)
        ranges.append((i0, i1))
    (u0, u1), (v0, v1) = ranges
    if u0 >= u1 or v0 >= v1:
        return None
    return slice(v0, v1), slice(u0, u1)


def _crest_window(
    crest: np.ndarray, reach: float, z_span: tuple[float, float], k: SensorIntrinsics
) -> tuple[slice, slice] | None:
    """The union of the crest's segment windows (:func:`_segment_window`) over the full image."""
    ray0 = (-k.cx / k.f, -k.cy / k.f)
    boxes = [
        _segment_window(crest[i], crest[i + 1], reach, z_span, ray0, k.f, (k.height, k.width))
        for i in range(len(crest) - 1)
    ]
    boxes = [bx for bx in boxes if bx is not None]
    if not boxes:
        return None
    return (
        slice(min(bx[0].start for bx in boxes), max(bx[0].stop for bx in boxes)),
        slice(min(bx[1].start for bx in boxes), max(bx[1].stop for bx in boxes)),
    )


def _polyline_nearest(
    ax: np.ndarray,
    ay: np.ndarray,
    z_eval: np.ndarray,
    crest: np.ndarray,
    reach: float,
    z_span: tuple[float, float],
    flat_ends: bool,
    f_u: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each ray (ax, ay) at depth z_eval: the lateral distance of its point to the crest
    polyline's x-y projection, its side (+1 left, -1 right) and the crest depth at the nearest
    point (inf where farther than ``reach`` or cut off by a flat end). Each segment is evaluated
    only on the pixels whose rays pass within ``reach`` of it at depths in ``z_span``. The rays
    may be any box of the image; ``f_u`` is the focal length in pixels."""
    dtype = ax.dtype  # float32 from ridge_depth_map: the arrays' dtype throughout (scalars are floats)
    best = np.full(ax.shape, np.inf, dtype)
    side = np.ones(ax.shape, dtype)
    zc = np.full(ax.shape, np.inf, dtype)
    plus, minus = np.ones((), dtype), -np.ones((), dtype)
    ray0 = (float(ax[0, 0]), float(ay[0, 0]))
    n_seg = len(crest) - 1
    for i in range(n_seg):
        a, b = crest[i], crest[i + 1]
        a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
        dx, dy, dz = float(b[0]) - a0, float(b[1]) - a1, float(b[2]) - a2
        l2 = dx * dx + dy * dy
        if l2 <= 1e-18:
            continue
        win = _segment_window(a, b, reach, z_span, ray0, f_u, ax.shape)
        if win is None:
            continue
        ze = z_eval[win]
        px, py = ax[win] * ze - a0, ay[win] * ze - a1
        t = (px * dx + py * dy) / l2
        tc = np.clip(t, 0.0, 1.0)
        ex, ey = px - tc * dx, py - tc * dy
        dist = np.sqrt(ex * ex + ey * ey)
        if flat_ends and i == 0:
            dist = np.where(t < 0.0, np.inf, dist)
        if flat_ends and i == n_seg - 1:
            dist = np.where(t > 1.0, np.inf, dist)
        closer = dist < best[win]
        best[win] = np.where(closer, dist, best[win])
        # In image coordinates (v down), a positive cross product is the left of the direction.
        side[win] = np.where(closer, np.where(dx * py - dy * px >= 0.0, plus, minus), side[win])
        zc[win] = np.where(closer, a2 + tc * dz, zc[win])
    return best, side, zc


def _ridge_surface(
    ax: np.ndarray,
    ay: np.ndarray,
    z_eval: np.ndarray,
    crest: np.ndarray,
    profile: RidgeProfile,
    z_span: tuple[float, float],
    f_u: float,
) -> np.ndarray:
    """Depth of a ridge's surface at the lateral points where the rays cross depth z_eval."""
    reach = _ridge_reach(profile)
    dist, side, zc = _polyline_nearest(ax, ay, z_eval, crest, reach, z_span, profile.end_caps == "flat", f_u)
    left, right = (
        np.asarray(0.5 * profile.width * (1.0 + s * profile.asymmetry), dist.dtype) for s in (1, -1)
    )
    rho = dist / np.where(side > 0.0, left, right)
    with np.errstate(invalid="ignore"):
        z = zc + profile.height * (1.0 - profile.shape_fn(rho))
    return np.where(rho < 1.0, z, np.inf)


def _ridge_reach(profile: RidgeProfile) -> float:
    """The largest lateral distance [m] from the crest at which the ridge has a surface."""
    return 0.5 * profile.width * (1.0 + abs(profile.asymmetry))


def _as_crest(points: np.ndarray) -> np.ndarray:
    crest = np.asarray(points, dtype=np.float64)
    if crest.ndim != 2 or crest.shape[1] != 3 or len(crest) < 2:
        raise ValueError(f"a crest must be an (N >= 2, 3) array of points in C, got shape {crest.shape}")
    if not np.all(np.isfinite(crest)) or np.any(crest[:, 2] <= 0.0):
        raise ValueError("crest points must be finite with Z > 0 (in front of the camera)")
    if np.max(np.hypot(*np.diff(crest[:, :2], axis=0).T)) <= 1e-9:
        raise ValueError("a crest needs at least two distinct points in the camera's x-y plane")
    return crest


def ridge_depth_map(
    contours_C: Sequence[np.ndarray],
    profiles: RidgeProfile | Sequence[RidgeProfile],
    intrinsics: SensorIntrinsics | None = None,
    plane_depth: float | None = None,
    bumps: Sequence[Bump] = (),
    iterations: int = 4,
) -> np.ndarray:
    """The object's surface depth Z [m] in C along each pixel's ray, float32 (H, W).

    ``contours_C``: one crest polyline (N x 3, camera frame, metres) per ridge; ``profiles``: one
    :class:`RidgeProfile` for all or one per ridge; ``plane_depth``: depth of a flat base surface
    around the ridges (None: nothing but the ridges and bumps); ``bumps``: spherical caps. The
    surface is the nearest of all of them; rays that meet none get ``np.inf``. The ridges are
    height fields over the camera's x-y plane, intersected with the rays by ``iterations``
    fixed-point steps starting at the gel's rest depth (each step moves the lateral point to the
    depth just found; the error shrinks by about slope * |pixel - centre| / f a step).
    For a ridge standing on the plane without a step, give it ``height = plane_depth - crest Z``.
    """
    k = intrinsics or SensorIntrinsics()
    _check_intrinsics(k)
    if isinstance(contours_C, np.ndarray) and contours_C.ndim == 2:
        raise ValueError("contours_C must be a list of (N, 3) crest polylines, not one array")
    crests = [_as_crest(c) for c in contours_C]
    if isinstance(profiles, RidgeProfile):
        profile_list = [profiles] * len(crests)
    else:
        profile_list = list(profiles)
        if len(profile_list) != len(crests):
            raise ValueError(f"{len(crests)} crests but {len(profile_list)} profiles")
        if not all(isinstance(p, RidgeProfile) for p in profile_list):
            raise ValueError("profiles must be RidgeProfile instances")
    if plane_depth is not None and not (math.isfinite(plane_depth) and plane_depth > 0):
        raise ValueError(f"plane_depth must be a positive depth [m] or None, got {plane_depth}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    ax, ay = _pixel_rays(k)
    far = np.inf if plane_depth is None else float(plane_depth)
    surface = np.full(ax.shape, far)
    for b in bumps:
        if not isinstance(b, Bump):
            raise ValueError("bumps must be Bump instances")
        centre = np.array([b.apex[0], b.apex[1], b.apex[2] + b.radius])
        surface = np.minimum(surface, _sphere_depth(ax, ay, centre, b.radius))
    for crest, profile in zip(crests, profile_list, strict=True):
        lo, hi = float(crest[:, 2].min()), float(crest[:, 2].max()) + profile.height
        # Only the rays that can meet the ridge at a depth in its span: the same numbers, fewer pixels.
        box = _crest_window(crest, _ridge_reach(profile), (lo, hi), k)
        if box is None:
            continue
        # float32: 1e-9 m resolution at these depths, the map's own, at half the memory traffic.
        bx, by = ax[box].astype(np.float32), ay[box].astype(np.float32)
        z_eval = np.full(bx.shape, min(max(k.z_rest, lo), hi), np.float32)
        z = z_eval
        for _ in range(iterations):
            z = _ridge_surface(bx, by, z_eval, crest, profile, (lo, hi), k.f)
            # Where a ray misses the ridge, keep evaluating near the base; clip to the ridge's span.
            z_eval = np.clip(np.where(np.isfinite(z), z, hi), lo, hi)
        surface[box] = np.minimum(surface[box], z)
    return surface.astype(np.float32)


def ball_depth_map(
    center_px: tuple[float, float],
    radius_m: float,
    press_m: float,
    intrinsics: SensorIntrinsics | None = None,
) -> np.ndarray:
    """Depth Z [m] of a ball of radius ``radius_m`` pressed ``press_m`` past the gel's rest
    surface, its apex on the ray of pixel ``center_px`` = (u, v); float32 (H, W), inf off the ball."""
    k = intrinsics or SensorIntrinsics()
    _check_intrinsics(k)
    u, v = (float(c) for c in center_px)
    if not (math.isfinite(u) and math.isfinite(v)):
        raise ValueError(f"center_px must be finite, got {center_px}")
    if not (math.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"radius_m must be positive, got {radius_m}")
    if not (math.isfinite(press_m) and 0 <= press_m < k.z_rest):
        raise ValueError(f"press_m must be in [0, z_rest), got {press_m}")
    z_apex = k.z_rest - press_m
    apex = np.array([(u - k.cx) / k.f * z_apex, (v - k.cy) / k.f * z_apex, z_apex])
    # The apex (the ball's point nearest the gel, smallest Z) lies on the pixel's ray; the ball
    # is pressed along the optical axis, so its centre is straight behind the apex in z.
    centre = apex + np.array([0.0, 0.0, radius_m])
    ax, ay = _pixel_rays(k)
    return _sphere_depth(ax, ay, centre, radius_m).astype(np.float32)


# --- rendering ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class RenderParams:
    """Everything a dataset may randomise (see :func:`random_render_params`).

    Lights: azimuth in the image plane (rad, from +u toward +v, i.e. clockwise on screen; the
    light sits on that side of the gel), elevation above the gel (rad), and the RGB response of
    the camera to each light. ``ambient``: per channel, the share of the flat gel's brightness
    that no light's shading changes. Background: the degree-6 polynomial per channel (terms
    x^i y^j, i + j <= 6, x = (u - cx) / 160, y = (v - cy) / 160), an exposure gain, per-channel
    gains, a shift of its centre (same units), a number of dust specks and a fixed grain (the
    std [levels] and scale [px] of a smooth random field, 0 by default: the gel's own texture, which
    differs from gel to gel). Gel: the Gaussian
    scales [px] and weights of the elastomer's response to a load, the number and gain of the
    contact steps, the bulge (a negative, narrower Gaussian response: with the fitted values it
    steepens the fall-off more than it lifts the gel) and the steepest slope the gel drapes down
    from a cliff. Camera: the optics' blur sigma [px] and the per-channel noise std (8-bit
    levels).
    """

    # Lights and gel fitted (torch, on 1D cross-sections of the four straight real edges, with
    # each edge's depth, tilt and exposure free): profile RMS 3.9 levels.
    light_azimuth: tuple[float, float, float] = (
        math.radians(-103.8),
        math.radians(16.8),
        math.radians(106.1),
    )
    light_elevation: tuple[float, float, float] = (math.radians(26.1), math.radians(10.5), math.radians(15.4))
    light_rgb: tuple[tuple[float, float, float], ...] = (
        (1.186, 0.219, 0.187),
        (0.342, 0.9, 0.33),
        (0.168, 0.071, 0.548),
    )
    ambient: tuple[float, float, float] = (0.01, 0.364, 0.192)
    background_coeffs: tuple[tuple[float, ...], ...] = _MINI_BACKGROUND
    background_gain: float = 1.0
    background_channel_gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    background_shift: tuple[float, float] = (0.0, 0.0)
    n_specks: int = 40
    background_texture: float = 0.0
    background_texture_sigma_px: float = 1.5
    gel_sigmas_px: tuple[float, ...] = (7.3, 17.95)
    gel_weights: tuple[float, ...] = (0.41, 0.59)
    contact_iterations: int = 3
    contact_gain: float = 1.0
    bulge: float = 0.097
    bulge_sigma_px: float = 11.2
    max_gel_slope: float = 2.0
    blur_sigma_px: float = 0.7
    noise_std: tuple[float, float, float] = (2.4, 1.95, 3.2)

    def __post_init__(self) -> None:
        for name in ("light_azimuth", "light_elevation"):
            vals = getattr(self, name)
            if len(vals) != 3 or not all(math.isfinite(x) for x in vals):
                raise ValueError(f"RenderParams.{name} needs 3 finite angles, got {vals}")
        if not all(0.0 < e < math.pi / 2 for e in self.light_elevation):
            raise ValueError(f"light elevations must be in (0, pi/2), got {self.light_elevation}")
        if len(self.light_rgb) != 3 or any(len(c) != 3 or min(c) < 0 for c in self.light_rgb):
            raise ValueError("RenderParams.light_rgb must be 3 non-negative RGB triples")
        if len(self.ambient) != 3 or min(self.ambient) < 0:
            raise ValueError("RenderParams.ambient must be 3 non-negative numbers")
        coeffs = np.asarray(self.background_coeffs, dtype=float)
        if coeffs.shape != (3, len(_POLY_TERMS)) or not np.all(np.isfinite(coeffs)):
            raise ValueError(f"RenderParams.background_coeffs must be 3 x {len(_POLY_TERMS)} finite numbers")
        if not self.background_gain > 0 or min(self.background_channel_gain) <= 0:
            raise ValueError("background gains must be positive")
        if self.n_specks < 0:
            raise ValueError("n_specks must be >= 0")
        if not (self.background_texture >= 0.0 and self.background_texture_sigma_px > 0.0):
            raise ValueError("background_texture must be >= 0 and background_texture_sigma_px positive")
        if len(self.gel_sigmas_px) != len(self.gel_weights) or not self.gel_sigmas_px:
            raise ValueError("gel_sigmas_px and gel_weights must be non-empty and of the same length")
        if min(self.gel_sigmas_px) <= 0 or min(self.gel_weights) < 0 or sum(self.gel_weights) <= 0:
            raise ValueError("gel sigmas must be positive and weights non-negative (not all zero)")
        if not (math.isfinite(self.max_gel_slope) and self.max_gel_slope > 0):
            raise ValueError(f"max_gel_slope must be positive, got {self.max_gel_slope}")
        if not (0.0 <= self.bulge < 1.0 and self.bulge_sigma_px > 0):
            raise ValueError("bulge must be in [0, 1) and bulge_sigma_px positive")
        if not self.blur_sigma_px >= 0 or len(self.noise_std) != 3 or min(self.noise_std) < 0:
            raise ValueError("blur_sigma_px and noise_std must be non-negative (noise_std: 3 values)")


#: Render-parameter distributions of :func:`random_render_params`: "mini" around the measured
#: Mini (the held-out test split's, Table I's), "wide" the domain randomisation NNaLF trains on.
DOMAINS = ("mini", "wide")


def random_render_params(
    rng: np.random.Generator, base: RenderParams | None = None, domain: str = "mini"
) -> RenderParams:
    """A randomised copy of ``base`` (for dataset generation).

    ``domain="mini"``: around the measured Mini (the draws, and so every dataset made with them,
    are those of the first version). ``"wide"``: domain randomisation for training a segmenter
    that must hold on another Mini, gel or lighting than the one measured: lights +-0.35 rad in
    azimuth, +-0.15 rad in elevation and +-0.2 in each colour response, ambient +-40 %, exposure
    0.7-1.35, channel gains +-15 % (the gel's tint), the vignetting's centre +-0.15, 0-300 specks,
    a gel grain of 0-3 levels at 0.7-3 px, gel response scales +-35 % and weights +-30 %, cliff
    drape slopes 1.2-3.5, blur 0.55-1.4 px (less aliases a sharp crest) and noise 0.5-1.8 times
    the measured (+-15 % a channel).
    """
    if domain not in DOMAINS:
        raise ValueError(f"domain must be one of {DOMAINS}, got {domain!r}")
    p = base or RenderParams()

    def jitter(vals: Sequence[float], scale: float) -> tuple[float, ...]:
        return tuple(float(x) * float(rng.uniform(1 - scale, 1 + scale)) for x in vals)

    if domain == "wide":
        az = tuple(float(a + rng.uniform(-0.35, 0.35)) for a in p.light_azimuth)
        el = tuple(float(np.clip(e + rng.uniform(-0.15, 0.15), 0.1, 1.4)) for e in p.light_elevation)
        rgb = tuple(
            tuple(float(np.clip(c + rng.uniform(-0.2, 0.2), 0.0, 1.6)) for c in lc) for lc in p.light_rgb
        )
        noise_scale = float(rng.uniform(0.5, 1.8))
        return replace(
            p,
            light_azimuth=az,  # type: ignore[arg-type]
            light_elevation=el,  # type: ignore[arg-type]
            light_rgb=rgb,
            ambient=jitter(p.ambient, 0.4),  # type: ignore[arg-type]
            background_gain=float(p.background_gain * rng.uniform(0.7, 1.35)),
            background_channel_gain=jitter(p.background_channel_gain, 0.15),  # type: ignore[arg-type]
            background_shift=(float(rng.uniform(-0.15, 0.15)), float(rng.uniform(-0.15, 0.15))),
            n_specks=int(rng.integers(0, 301)),
            background_texture=float(rng.uniform(0.0, 3.0)),
            background_texture_sigma_px=float(rng.uniform(0.7, 3.0)),
            gel_sigmas_px=jitter(p.gel_sigmas_px, 0.35),
            gel_weights=jitter(p.gel_weights, 0.3),
            bulge=float(np.clip(p.bulge * rng.uniform(0.0, 2.0), 0.0, 0.5)),
            max_gel_slope=float(rng.uniform(1.2, 3.5)),
            blur_sigma_px=float(p.blur_sigma_px * rng.uniform(0.8, 2.0)),
            noise_std=jitter([noise_scale * x for x in p.noise_std], 0.15),  # type: ignore[arg-type]
        )
    az = tuple(float(a + rng.uniform(-0.15, 0.15)) for a in p.light_azimuth)
    el = tuple(float(np.clip(e + rng.uniform(-0.08, 0.08), 0.1, 1.4)) for e in p.light_elevation)
    rgb = tuple(
        tuple(float(np.clip(c + rng.uniform(-0.08, 0.08), 0.0, 1.5)) for c in lc) for lc in p.light_rgb
    )
    return replace(
        p,
        light_azimuth=az,  # type: ignore[arg-type]
        light_elevation=el,  # type: ignore[arg-type]
        light_rgb=rgb,
        ambient=jitter(p.ambient, 0.2),  # type: ignore[arg-type]
        background_gain=float(p.background_gain * rng.uniform(0.85, 1.2)),
        background_channel_gain=jitter(p.background_channel_gain, 0.06),  # type: ignore[arg-type]
        background_shift=(float(rng.uniform(-0.05, 0.05)), float(rng.uniform(-0.05, 0.05))),
        n_specks=int(rng.integers(0, 2 * p.n_specks + 1)),
        gel_sigmas_px=jitter(p.gel_sigmas_px, 0.25),
        bulge=float(np.clip(p.bulge * rng.uniform(0.0, 2.0), 0.0, 0.5)),
        blur_sigma_px=float(p.blur_sigma_px * rng.uniform(0.75, 1.4)),
        noise_std=jitter(p.noise_std, 0.3),  # type: ignore[arg-type]
    )


def background_from_params(
    params: RenderParams, intrinsics: SensorIntrinsics, rng: np.random.Generator
) -> np.ndarray:
    """The sensor's no-contact image, noiseless, float32 (H, W, 3) in 8-bit levels."""
    k = intrinsics
    # The polynomial is separable per term: powers of the column and row coordinates (built by
    # repeated products), combined per channel as Y^T C X with C the coefficient matrix.
    x = (np.arange(k.width, dtype=np.float64) - k.cx) / 160.0 - params.background_shift[0]
    y = (np.arange(k.height, dtype=np.float64) - k.cy) / 160.0 - params.background_shift[1]
    degree = max(max(i, j) for i, j in _POLY_TERMS)
    x_pow = np.cumprod(np.vstack([np.ones_like(x), np.tile(x, (degree, 1))]), axis=0)
    y_pow = np.cumprod(np.vstack([np.ones_like(y), np.tile(y, (degree, 1))]), axis=0)
    coeffs = np.asarray(params.background_coeffs, dtype=float)  # (3, terms)
    C = np.zeros((3, degree + 1, degree + 1))  # C[c, j, i]: the coefficient of x^i y^j
    for term, (i, j) in enumerate(_POLY_TERMS):
        C[:, j, i] += coeffs[:, term]
    bg = np.stack([y_pow.T @ C[c] @ x_pow for c in range(3)], axis=-1)
    bg *= params.background_gain * np.asarray(params.background_channel_gain)
    # Dust specks on the gel: small dark or bright blobs, fixed per sensor.
    if params.n_specks:
        specks = np.zeros((k.height, k.width), np.float32)
        for _ in range(params.n_specks):
            centre = (int(rng.uniform(0, k.width)), int(rng.uniform(0, k.height)))
            # As on the real gel: many tiny bright specks, fewer larger dark ones.
            if rng.uniform() < 0.88:
                cv2.circle(specks, centre, 0, float(rng.uniform(40, 100)), -1)
            else:
                cv2.circle(specks, centre, int(rng.integers(1, 3)), float(-rng.uniform(15, 40)), -1)
        specks = cv2.GaussianBlur(specks, (0, 0), 0.6)
        bg += specks[..., None]
    # The gel's grain: a smooth random field, the same in every channel (drawn only when asked
    # for, so that the default draws, and the datasets made with them, stay as they were).
    if params.background_texture > 0.0:
        grain = cv2.GaussianBlur(
            rng.standard_normal((k.height, k.width), dtype=np.float32),
            (0, 0),
            params.background_texture_sigma_px,
        )
        grain *= np.float32(params.background_texture / max(float(grain.std()), 1e-6))
        bg += grain[..., None]
    return np.clip(bg, 1.0, 255.0).astype(np.float32)


# Steps of the gel's drape from a cliff between checks whether anything still moves.
_DRAPE_CHECK = 4


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of a float32 image; large sigmas at half resolution (same result, faster)."""
    if sigma < 6.0:
        return cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    return _blur_half(cv2.pyrDown(img), sigma, img.shape)


def _blur_half(small: np.ndarray, sigma: float, shape: tuple[int, ...]) -> np.ndarray:
    """:func:`_blur`'s large-sigma path from the image's ``cv2.pyrDown`` (full size ``shape``)."""
    h, w = shape[:2]
    return cv2.pyrUp(_blur_small(small, sigma), dstsize=(w, h))


def _blur_small(small: np.ndarray, sigma: float) -> np.ndarray:
    """The half-resolution blur of :func:`_blur_half`, before its ``cv2.pyrUp`` (linear: a sum of
    such blurs may share one)."""
    # pyrDown / pyrUp each add about 1 px (full resolution) of Gaussian blur.
    return cv2.GaussianBlur(
        small, (0, 0), math.sqrt(max(sigma**2 - 2.0, 1.0)) / 2.0, borderType=cv2.BORDER_REFLECT
    )


@dataclass
class TactileFrame:
    """One rendered frame with its ground truth.

    ``rgb`` (H, W, 3) uint8; ``depth`` (H, W) float32: the gel surface's depth Z in C [m] (z_rest
    where undeformed, smaller where pressed), what the sensor's photometric depth would give;
    ``contact_mask`` (H, W) bool: where the object reaches the gel's rest surface; ``contour_px``
    (K, 2) float32 (u, v): the target crest's pixels in contact; ``s1``, ``s2``: the crest's
    tactile points on the image columns of ``SensorIntrinsics.columns`` (Z from ``depth``) and
    ``xi = E(s1, s2)``, NaN when the crest is not in contact on both columns.
    """

    rgb: np.ndarray
    depth: np.ndarray
    contact_mask: np.ndarray
    contour_px: np.ndarray
    s1: np.ndarray
    s2: np.ndarray
    xi: np.ndarray

    @property
    def has_line(self) -> bool:
        """Whether the ground-truth line (s1, s2, xi) is defined."""
        return bool(np.all(np.isfinite(self.xi)))


def bilinear(img: np.ndarray, u: float, v: float) -> float:
    """The image's value at (u, v) [px], bilinear between the pixel centres (clamped to the image)."""
    h, w = img.shape
    u = min(max(u, 0.0), w - 1.0)
    v = min(max(v, 0.0), h - 1.0)
    u0, v0 = min(int(u), w - 2), min(int(v), h - 2)
    du, dv = u - u0, v - v0
    p = img[v0 : v0 + 2, u0 : u0 + 2].astype(np.float64)
    return float(
        p[0, 0] * (1 - du) * (1 - dv) + p[0, 1] * du * (1 - dv) + p[1, 0] * (1 - du) * dv + p[1, 1] * du * dv
    )


class TactileRenderer:
    """Renders GelSight Mini-like frames of an object depth map (see the module's docstring).

    ``background``: optional real no-contact image (H, W, 3) uint8 RGB to use instead of the
    parametric one. ``model``: the tactile model for ``xi = E(s1, s2)`` (built once if omitted).
    The generator ``rng`` draws the dust specks (once) and the camera noise (every frame), so a
    seeded generator gives reproducible frames.
    """

    def __init__(
        self,
        intrinsics: SensorIntrinsics | None = None,
        params: RenderParams | None = None,
        rng: np.random.Generator | None = None,
        background: np.ndarray | None = None,
        model: TactileModel | None = None,
    ) -> None:
        self.intrinsics = k = intrinsics or SensorIntrinsics()
        _check_intrinsics(k)
        self.params = p = params or RenderParams()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._model = model
        shape = (k.height, k.width)
        if background is not None:
            bg = np.asarray(background)
            if bg.shape != (*shape, 3) or bg.dtype != np.uint8:
                raise ValueError(
                    f"background must be a {(*shape, 3)} uint8 RGB image, got {bg.shape} {bg.dtype}"
                )
            self.background = np.maximum(bg.astype(np.float32), 1.0)
        else:
            self.background = background_from_params(p, k, self.rng)
        # Lights: unit vectors from the gel toward each light, in C (toward the camera: z < 0).
        az = np.asarray(p.light_azimuth)
        el = np.asarray(p.light_elevation)
        self._lights = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)], axis=1)
        self._mix = np.asarray(p.light_rgb, dtype=np.float32).T  # (channel, light)
        self._ambient = np.asarray(p.ambient, dtype=np.float32)
        flat = self._ambient + self._mix @ np.sin(el).astype(np.float32)
        if np.any(flat <= 0):
            raise ValueError("every channel needs some ambient or light response")
        self._flat = flat.astype(np.float32)
        self._weights = np.asarray(p.gel_weights, dtype=np.float32) / float(sum(p.gel_weights))
        self._noise_std = np.asarray(p.noise_std, dtype=np.float32)
        self._shade = np.empty((*shape, 3), np.float32)
        self._img = np.empty((*shape, 3), np.float32)
        self._blurred = np.empty((*shape, 3), np.float32)
        self._noise_img = np.empty((*shape, 3), np.float32)
        self._lam = np.empty((*shape, 3), np.float32)
        self._lights_x = self._lights[:, 0].astype(np.float32)
        self._lights_y = self._lights[:, 1].astype(np.float32)
        self._lights_mz = (-self._lights[:, 2]).astype(np.float32)
        self._mix_scaled = (self._mix / self._flat[:, None]).T.astype(np.float32)  # (light, channel)
        self._ambient_scaled = (self._ambient / self._flat).astype(np.float32)
        # The same as cv2.transform matrices: per light (x, y, -z) of its direction; per channel
        # the lights' responses and the ambient share as the affine column.
        rows = np.stack([self._lights_x, self._lights_y, self._lights_mz], axis=1)
        self._light_rows = rows.astype(np.float32)
        self._mix_affine = np.hstack([self._mix_scaled.T, self._ambient_scaled[:, None]]).astype(np.float32)
        self._noise_gain = np.diag(self._noise_std).astype(np.float32)  # per channel, as a transform
        # Camera noise: a bank of several frames' worth of normal deviates, redrawn from ``rng``
        # every few frames; each frame takes a random window of it (drawing 230k normals per frame
        # would be a third of the frame's time).
        self._noise_bank = np.empty(0, np.float32)
        self._noise_frames_left = 0
        self._cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))

    @property
    def model(self) -> TactileModel:
        if self._model is None:
            self._model = TactileModel(self.intrinsics)
        return self._model

    # --- stages --------------------------------------------------------------------------------

    def gel_indentation(self, depth_map_object: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The gel's indentation h [m] (float32, z_rest - gel depth) and the contact mask."""
        k, p = self.intrinsics, self.params
        d = k.z_rest - depth_map_object  # signed: > 0 where the object passes the rest surface
        d = np.maximum(d, np.float32(-1.0))  # inf depth -> a finite gap
        pen = np.maximum(d, np.float32(0.0))
        contact = pen > 0.0
        if not contact.any():
            return np.zeros_like(pen), contact
        # The elastomer's response to a load: a sum of Gaussians (``kernel``). The load starts as
        # the penetration; a few projected steps of the contact problem add load where the gel
        # has not reached the object (at a ridge's ends, where it has fewer loaded neighbours).
        load = pen
        for it in range(p.contact_iterations + 1):
            # The last response has the bulge too (the load's pyramid level shared with it).
            smooth = self._kernel(load, bulge=it == p.contact_iterations)
            if it < p.contact_iterations:
                load = load + np.float32(p.contact_gain) * np.maximum(pen - smooth, np.float32(0.0))
        # The gel cannot follow a cliff (a cube's end face): around one it drapes down at no more
        # than ``max_gel_slope`` (a cone dilation, in 3 x 3 steps of one pixel).
        conform = pen.copy()
        step = np.float32(p.max_gel_slope * k.z_rest / k.f)
        n_steps = min(int(np.ceil(float(pen.max()) / float(step))), 32)
        draped = np.empty_like(conform)
        for i in range(n_steps):
            cv2.dilate(conform, self._cross, dst=draped)
            np.subtract(draped, step, out=draped)
            # No cliff (left): nothing to drape. Checked every few steps: steps past the fixed
            # point change nothing.
            if i % _DRAPE_CHECK == 0 and not (draped > conform).any():
                break
            np.maximum(conform, draped, out=conform)
        # The gel conforms where the object touches it (and drapes from cliffs), never passes
        # through the object (h >= d; away from the contact it may bulge out, h < 0, where the
        # object leaves room), and is nowhere pushed further than the object's deepest point.
        conform = np.where(conform > 0.0, conform, d)
        return np.minimum(np.maximum(conform, smooth), pen.max()), contact

    _NOISE_BANK_FRAMES = 8
    _NOISE_REUSE = 64

    def _noise(self, shape: tuple[int, ...]) -> np.ndarray:
        """Standard normal deviates of ``shape``, float32, from the renderer's generator."""
        n = int(np.prod(shape))
        if self._noise_frames_left <= 0 or self._noise_bank.size < 2 * n:
            self._noise_bank = self.rng.standard_normal(self._NOISE_BANK_FRAMES * n, dtype=np.float32)
            self._noise_frames_left = self._NOISE_REUSE
        self._noise_frames_left -= 1
        start = int(self.rng.integers(0, self._noise_bank.size - n + 1))
        return self._noise_bank[start : start + n].reshape(shape)

    def _kernel(self, load: np.ndarray, bulge: bool = False) -> np.ndarray:
        """The elastomer's response to ``load``: the weighted Gaussians (less the bulge's, if
        asked). The large scales are blurred at half resolution on one ``cv2.pyrDown`` of the
        load and brought back by one ``cv2.pyrUp`` of their sum (it is linear)."""
        p = self.params
        terms = [(float(w), sigma) for w, sigma in zip(self._weights, p.gel_sigmas_px, strict=True)]
        if bulge and p.bulge > 0:
            terms.append((-p.bulge, p.bulge_sigma_px))
        out: np.ndarray | None = None
        half: np.ndarray | None = None
        small = None
        for w, sigma in terms:
            if sigma < 6.0:
                part = np.float32(w) * _blur(load, sigma)
                out = part if out is None else np.add(out, part, out=out)
            else:
                small = cv2.pyrDown(load) if small is None else small
                part = np.float32(w) * _blur_small(small, sigma)
                half = part if half is None else np.add(half, part, out=half)
        if half is not None:
            h, w_ = load.shape[:2]
            up = cv2.pyrUp(half, dstsize=(w_, h))
            out = up if out is None else np.add(out, up, out=out)
        assert out is not None  # RenderParams has at least one scale
        return out

    def shading(self, h: np.ndarray) -> np.ndarray:
        """Per channel ratio of the shaded gel's brightness to the flat gel's, float32 (H, W, 3)
        (a buffer of the renderer's, overwritten by the next call)."""
        k = self.intrinsics
        z = k.z_rest - h
        scale = np.float32(k.f) / z  # d/du -> d/dX at the surface's depth
        # Gradient of the gel surface's depth Z over the camera's X, Y.
        zx = cv2.Sobel(z, cv2.CV_32F, 1, 0, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE) * scale
        zy = cv2.Sobel(z, cv2.CV_32F, 0, 1, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE) * scale
        inv_norm = 1.0 / np.sqrt(1.0 + zx * zx + zy * zy)
        # The unit normal toward the camera, (zx, zy, -1) / norm with its z negated, per pixel; a
        # Lambert term per light is one 3 x 3 transform of it (cv2.transform: numpy's broadcasting
        # over a trailing axis of 3 took 10 times as long as the rest of the frame).
        normal = cv2.merge([zx * inv_norm, zy * inv_norm, inv_norm])
        lam = cv2.transform(normal, self._light_rows, dst=self._lam)
        np.maximum(lam, 0.0, out=lam)
        # Each channel: its ambient share plus its response to each light, over the flat gel's.
        return cv2.transform(lam, self._mix_affine, dst=self._shade)

    def render(
        self,
        depth_map_object: np.ndarray,
        target_contour_C: np.ndarray | None = None,
    ) -> TactileFrame:
        """One frame of the object whose surface depth per pixel is ``depth_map_object`` [m]
        (inf where no surface), with the ground truth of the target crest ``target_contour_C``
        (N x 3 in C, metres), if given."""
        k, p = self.intrinsics, self.params
        dm = np.asarray(depth_map_object)
        if dm.shape != (k.height, k.width):
            raise ValueError(f"depth_map_object must be {(k.height, k.width)}, got {dm.shape}")
        if not np.issubdtype(dm.dtype, np.floating):
            raise ValueError(f"depth_map_object must be floating point metres, got {dm.dtype}")
        dm = dm.astype(np.float32, copy=False)
        if np.isnan(dm).any() or (dm <= 0).any():
            raise ValueError("depth_map_object must be positive depths [m] (inf for no surface), no NaN")
        crest = None if target_contour_C is None else _as_crest(target_contour_C)

        h, contact = self.gel_indentation(dm)
        # The image in the renderer's buffers (none of them is returned).
        img = self._img
        if contact.any():
            np.multiply(self.background, self.shading(h), out=img)
        else:
            np.copyto(img, self.background)
        if p.blur_sigma_px > 0:
            img = cv2.GaussianBlur(
                img, (0, 0), p.blur_sigma_px, dst=self._blurred, borderType=cv2.BORDER_REFLECT
            )
        img += cv2.transform(self._noise(img.shape), self._noise_gain, dst=self._noise_img)
        img += np.float32(0.5)
        rgb = np.clip(img, 0.0, 255.0, out=img).astype(np.uint8)
        depth = (np.float32(k.z_rest) - h).astype(np.float32)
        contour_px, s1, s2, xi = self._ground_truth(crest, depth)
        return TactileFrame(
            rgb=rgb, depth=depth, contact_mask=contact, contour_px=contour_px, s1=s1, s2=s2, xi=xi
        )

    def background_image(self, n_average: int = 8) -> np.ndarray:
        """A captured no-contact image as a calibration would take it: ``n_average`` noisy
        frames averaged, uint8 RGB."""
        if n_average < 1:
            raise ValueError("n_average must be >= 1")
        k = self.intrinsics
        empty = np.full((k.height, k.width), np.inf, np.float32)
        acc = np.zeros((k.height, k.width, 3), np.float64)
        for _ in range(n_average):
            acc += self.render(empty).rgb
        return np.clip(acc / n_average + 0.5, 0, 255).astype(np.uint8)

    # --- ground truth --------------------------------------------------------------------------

    def _ground_truth(
        self, crest: np.ndarray | None, depth: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        k = self.intrinsics
        nan3 = np.full(3, np.nan)
        if crest is None:
            return np.zeros((0, 2), np.float32), nan3, nan3.copy(), np.full(4, np.nan)
        # Crest pixels in contact, sampled about every half pixel along the projected polyline.
        pts = []
        for a, b in itertools.pairwise(crest):
            ua, ub = k.f * a[:2] / a[2], k.f * b[:2] / b[2]
            n = max(2, int(2 * np.hypot(*(ub - ua))) + 1)
            lam = np.linspace(0.0, 1.0, n)[:, None]
            pts.append(a + lam * (b - a))
        P = np.concatenate(pts)
        uv = k.f * P[:, :2] / P[:, 2:3] + np.array([k.cx, k.cy])
        keep = (
            (P[:, 2] < k.z_rest)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] <= k.width - 1)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] <= k.height - 1)
        )
        contour_px = uv[keep].astype(np.float32)
        points = []
        for col in k.columns:
            points.append(self._column_point(crest, col, depth))
        if any(s is None for s in points):
            return contour_px, nan3, nan3.copy(), np.full(4, np.nan)
        s1, s2 = points[0], points[1]
        assert s1 is not None and s2 is not None
        xi = self.model.contour_features(s1, s2)
        return contour_px, s1, s2, xi

    def _column_point(self, crest: np.ndarray, col: float, depth: np.ndarray) -> np.ndarray | None:
        """The crest's tactile point on image column ``col``: exact crossing of the 3D polyline
        with the column's plane, in contact and inside the image; Z read from the depth map.
        Of several crossings, the one nearest the image's centre row."""
        k = self.intrinsics
        best: np.ndarray | None = None
        for a, b in itertools.pairwise(crest):
            # Points X with f X_x / X_z + cx = col form a plane through the camera centre.
            ga = k.f * a[0] - (col - k.cx) * a[2]
            gb = k.f * b[0] - (col - k.cx) * b[2]
            if ga == gb or ga * gb > 0:
                continue
            lam = ga / (ga - gb)
            X = a + lam * (b - a)
            v = k.f * X[1] / X[2] + k.cy
            if X[2] >= k.z_rest or not 0.0 <= v <= k.height - 1:
                continue
            if best is None or abs(v - k.cy) < abs(best[1] - k.cy):
                best = np.array([col, v, bilinear(depth, col, v)])
        return best


def calibration_presses(
    n: int,
    rng: np.random.Generator,
    renderer: TactileRenderer | None = None,
    radius_range_m: tuple[float, float] = (0.002, 0.003),
    press_range_m: tuple[float, float] = (0.0003, 0.0012),
) -> tuple[list[TactileFrame], list[np.ndarray]]:
    """``n`` ball presses at random places, as a GelSight calibration records them, and the
    matching no-contact background images (one captured per press)."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    r = renderer or TactileRenderer(rng=rng)
    k = r.intrinsics
    frames, backgrounds = [], []
    bg = r.background_image()
    for _ in range(n):
        c = (float(rng.uniform(40, k.width - 40)), float(rng.uniform(40, k.height - 40)))
        dm = ball_depth_map(c, float(rng.uniform(*radius_range_m)), float(rng.uniform(*press_range_m)), k)
        frames.append(r.render(dm))
        backgrounds.append(bg)
    return frames, backgrounds
