"""Labelled synthetic tactile images for the contour extractors (section V.B, Table I).

:func:`sample_scene` draws what is pressed into the gel and how (pure geometry, cheap);
:func:`render_sample` renders it with :class:`~shared.perception.render.TactileRenderer` and
derives the labels. Both take a ``numpy.random.Generator``; the dataset tools seed one per
sample as ``default_rng([seed, index])``, so that every sample is reproducible on its own.

Scene (all in the sensor camera frame C, see docs/design.md, "Frames and units"). Every shape is drawn in the
image plane first, in pixels at the gel's rest scale (0.0634 mm/px, sizes below in mm at that
scale), and lifted onto the object's (tilted) plane: a crest point at pixel (u, v) has depth
``Z = Z_c / (1 - tan(pitch) (u - cx) / f - tan(roll) (v - cy) / f)``, so straight image segments
stay straight in 3D and the crest's depth varies linearly along it (sensor pitch and roll up to
``MAX_TILT_RAD`` = 3 degrees each). ``Z_c`` is set by the press: the indentation
``z_rest - Z`` at the target crest's point nearest the image centre is ``press_m``, log-uniform
in [0.3, 2.0] mm (median 0.77 mm: light touches are the common case in contour following).
Ridge cross-sections (:class:`RidgeProfile`): rounded, trapezoid or triangular, height
``(deepest indentation in view) + U(0.3, 1.5) mm`` (so the ridge's base never touches),
half-width ``U(0.4, 1.2)`` times the height, asymmetry ``U(-0.3, 0.3)``. Orientation: with
probability ``FOLLOWING_SHARE`` = 0.5 the target heads along the image's x axis within +-0.6 rad
(either way, as while following it: then it crosses both columns and s1, s2, xi are defined),
otherwise in any direction. Positions: the shape's anchor (the point of a straight edge or a
wave nearest the centre, an arc's apex, a corner's vertex) within about 60 px of the centre
(corners: 100 x 70 px). Every contour leaves the image except the straight edges that end in it.

Kinds (``Sample.kind`` is the TARGET's shape) and their shares:

=========  =====  =====  ================================================================
kind       train  test   shape
=========  =====  =====  ================================================================
none       0.08   0.08   nothing touches the gel (no contour)
straight   0.32   0.20   a straight edge; 15 % of them end inside the image (flat end)
arc        0.32   0.20   a circular arc (span 60-150 degrees) continued by its tangents: a
                         rounded corner or a disc's rim. Radius: train 4-10 or 25-60 mm,
                         test 10-25 or 60-150 mm (log-uniform in each range)
corner     0.28   0.20   a polygon's vertex (two straight edges). Interior angle: train
                         60-100 or 145-165 degrees (triangles, squares, shallow bends), test
                         100-145 degrees (pentagon 108, hexagon 120, octagon 135)
wavy       --     0.16   a sinusoidal edge, amplitude 0.2-0.8 mm, wavelength 6-15 mm
ellipse    --     0.16   an ellipse's arc (semi-major 6-20 mm, axis ratio 0.35-0.7, span
                         60-150 degrees of parameter) continued by its tangents
=========  =====  =====  ================================================================

So the held-out test split differs from train in its seed (the dataset tools' ``--seed``) AND in
its object shapes: other radii, other polygon angles and two shape families train never shows.
Presses, tilts, profiles, distractors and render parameters follow the same distributions.

Multi-contact: a contact frame has a distractor with probability ``MULTI_CONTACT_SHARE`` = 0.3,
half of the time a second straight edge (its own profile, press 0.2-1.5 mm, orientation within
0.8 rad of the target's), half of the time a spherical bump (radius 1-4 mm, press 0.2-1.2 mm).
**The target is the contour nearest the image centre** (the one a follower keeps centred, r = 0):
a distractor is placed at least ``TARGET_MARGIN_PX`` = 20 px farther from the centre than the
target (distance of a contour = that of its nearest in-contact crest pixel), and its contact
footprint at least 12 px clear of the target's, so that the rule is unambiguous and the two
footprints do not merge. It may be deeper (brighter) than the target. ``multi_contact`` is True
when the distractor's own contact shows in the image (at least 20 px).

Render parameters (lights, colours, background, specks, gel, blur, noise) come from
:func:`~shared.perception.render.random_render_params`, one draw per sample.

Domains (``domain``, the dataset tools' ``--domain``): ``"mini"`` (the default, and the held-out
test split's of Table I) is all of the above, around the measured Mini. ``"wide"`` is the domain
randomisation NNaLF trains on, so that it holds on real frames: the wide render parameters of
``random_render_params`` (lights, gel tint and grain, exposure, blur, noise, gel response), ridge
asymmetries up to ``WIDE_ASYMMETRY`` = 0.75 (a 90-degree cube edge tilted up to about 25 degrees
about itself: one face shallow and wide, the other steep; corners keep 0.3, a stronger asymmetry
folds the flanks over at the vertex), and ``WIDE_END_IN_VIEW_SHARE`` = 0.4
of the straight edges ending in the image, half of those at both ends (a finite edge of
``WIDE_SEGMENT_PX`` = 100-220 px, a 6-14 mm cube's edge, its end faces as cliffs).

Labels (:class:`Sample`):

- ``depth``: the gel's depth Z [m] per pixel (``TactileFrame.depth``; ``z_rest`` at rest);
- ``contact_mask``: where any object reaches the gel's rest surface;
- ``target_mask``: the target contour's own contact footprint: the target ridge rendered alone,
  where it reaches the rest surface, intersected with ``contact_mask``;
- ``contour_px``: the target crest's pixels (int [u, v], in order along the crest, no repeats)
  inside ``target_mask``: the "labelled contour pixels" of Table I's discrepancy rate;
- ``line``: the ground-truth :class:`~shared.perception.lines.ContourLine`, the total least
  squares line (:func:`~shared.perception.lines.fit_line_weighted`) of the target crest's
  sub-pixel samples (every half pixel along it) inside ``target_mask``: the contour's main axis,
  what the extractors estimate. None without contact;
- ``s1``, ``s2``, ``xi``: the state's tactile points and contour features of the target crest
  (``TactileFrame``'s: the crest's exact crossings with the image columns u = 80 and u = 240, Z
  read from ``depth``, ``xi = E(s1, s2)``), NaN when the crest is not in contact on both columns.
  For a straight edge they agree with ``line_to_features(line, depth)``; on a curved or cornered
  contour the chord s1-s2 differs from the main axis by the contour's bend.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from shared.perception.lines import ContourLine, fit_line_weighted
from shared.perception.render import (
    Bump,
    RenderParams,
    RidgeProfile,
    TactileRenderer,
    random_render_params,
    ridge_depth_map,
)
from shared.tactile_model import SensorIntrinsics, TactileModel

SPLITS = ("train", "test")
#: Share of each target kind per split (see the module docstring).
KIND_SHARES: Mapping[str, Mapping[str, float]] = MappingProxyType(
    {
        "train": MappingProxyType({"none": 0.08, "straight": 0.32, "arc": 0.32, "corner": 0.28}),
        "test": MappingProxyType(
            {"none": 0.08, "straight": 0.20, "arc": 0.20, "corner": 0.20, "wavy": 0.16, "ellipse": 0.16}
        ),
    }
)
#: Arc radii [mm] per split: the union of the ranges, log-uniform within a range.
ARC_RADIUS_MM: Mapping[str, tuple[tuple[float, float], ...]] = MappingProxyType(
    {"train": ((4.0, 10.0), (25.0, 60.0)), "test": ((10.0, 25.0), (60.0, 150.0))}
)
#: Polygon interior angles [deg] per split, uniform within the union of the ranges.
CORNER_INTERIOR_DEG: Mapping[str, tuple[tuple[float, float], ...]] = MappingProxyType(
    {"train": ((60.0, 100.0), (145.0, 165.0)), "test": ((100.0, 145.0),)}
)
PRESS_RANGE_M = (0.3e-3, 2.0e-3)  # indentation of the target at its point nearest the image centre
MAX_TILT_RAD = math.radians(3.0)  # sensor pitch and roll against the object's plane, each
MULTI_CONTACT_SHARE = 0.3  # of the contact frames
END_IN_VIEW_SHARE = 0.15  # of the straight edges
DOMAINS = ("mini", "wide")  # see the module docstring
ASYMMETRY = 0.3  # ridge asymmetry U(-a, a), "mini"
WIDE_ASYMMETRY = 0.75  # "wide"
WIDE_END_IN_VIEW_SHARE = 0.4  # of the straight edges, "wide"; half of them end at both ends
WIDE_SEGMENT_PX = (100.0, 220.0)  # length of a straight edge that ends at both ends, "wide"
FOLLOWING_SHARE = 0.5  # of the targets: headed along x, as when the contour is being followed
FOLLOWING_SPREAD_RAD = 0.6
TARGET_MARGIN_PX = 20.0  # a distractor is at least this much farther from the centre than the target
CLEARANCE_PX = 12.0  # between the target's and a distractor's estimated contact footprints
MIN_CONTACT_SAMPLES = 80  # target crest samples (every half pixel) in contact in view: 40 px of contour
MIN_DISTRACTOR_PX = 20  # contact pixels of a distractor for the frame to count as multi-contact
_CONTACT_MARGIN_M = 30e-6  # a crest sample counts as in contact this much past the rest surface
_SAGITTA_PX = 0.2  # curve discretisation: largest chord-to-arc gap
_FAR_PX = 700.0  # tangent extensions and straight edges reach this far: out of the image
_MAX_TRIES = 200


@dataclass(frozen=True, eq=False)
class Scene:
    """What is pressed into the gel (all geometry in the camera frame C, metres).

    ``crests``: the ridges' crest polylines (N x 3), the target's first when there is one;
    ``profiles``: one per crest; ``bumps``: spherical distractors; ``target``: the target crest's
    index (0) or None (no contour); ``kind``: the target's shape (or "none"); ``distractor``:
    "none", "edge" or "bump"; ``press_m``, ``pitch_rad``, ``roll_rad``: see the module
    docstring; ``shape``: the target shape's parameters (``radius_mm``, ``interior_deg``, ...);
    ``domain``: "mini" or "wide" (the module docstring's domains).
    """

    split: str
    kind: str
    distractor: str
    crests: tuple[np.ndarray, ...]
    profiles: tuple[RidgeProfile, ...]
    bumps: tuple[Bump, ...]
    target: int | None
    params: RenderParams
    press_m: float
    pitch_rad: float
    roll_rad: float
    shape: Mapping[str, float] = field(default_factory=dict)
    domain: str = "mini"


@dataclass(eq=False)
class Sample:
    """One labelled tactile image (see the module docstring for the labels' definitions)."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 [m]
    contact_mask: np.ndarray  # (H, W) bool
    target_mask: np.ndarray  # (H, W) bool
    contour_px: np.ndarray  # (K, 2) int32 [u, v]
    line: ContourLine | None
    s1: np.ndarray  # (3,) (u, v, Z), NaN if undefined
    s2: np.ndarray
    xi: np.ndarray  # (4,) (r, beta, alpha, delta), NaN if undefined
    contact: bool
    multi_contact: bool
    kind: str
    scene: Scene

    @property
    def center_px(self) -> np.ndarray:
        """The ground-truth line's midpoint [x, y] (NaN without contact)."""
        return np.full(2, np.nan) if self.line is None else np.array(self.line.center_px)

    @property
    def angle_rad(self) -> float:
        """The ground-truth line's orientation, x right, y down, in (-pi/2, pi/2] (NaN without contact)."""
        return math.nan if self.line is None else float(self.line.angle_rad)


# --- shapes in the image plane (pixels) ---------------------------------------------------------


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _mm_to_px(mm: float, k: SensorIntrinsics) -> float:
    return mm * 1e-3 / k.metres_per_pixel


def _uniform_union(rng: np.random.Generator, ranges: tuple[tuple[float, float], ...], log: bool) -> float:
    widths = np.array([(math.log(b) - math.log(a)) if log else (b - a) for a, b in ranges])
    i = int(rng.choice(len(ranges), p=widths / widths.sum()))
    a, b = ranges[i]
    return float(math.exp(rng.uniform(math.log(a), math.log(b))) if log else rng.uniform(a, b))


def _curve_step(radius_px: float) -> float:
    """Chord length whose sagitta on a curve of this radius is _SAGITTA_PX."""
    return max(2.0, math.sqrt(8.0 * radius_px * _SAGITTA_PX))


def _with_tangents(points: np.ndarray) -> np.ndarray:
    """A curve continued straight along its end tangents, out of the image."""
    t0 = points[0] - points[1]
    t1 = points[-1] - points[-2]
    start = points[0] + _FAR_PX * t0 / np.linalg.norm(t0)
    end = points[-1] + _FAR_PX * t1 / np.linalg.norm(t1)
    return np.vstack([start, points, end])


def _place(local: np.ndarray, theta: float, anchor: np.ndarray) -> np.ndarray:
    """Rotate a shape drawn around its anchor (the origin) by theta and move it to ``anchor``."""
    return local @ _rot(theta).T + anchor


def _arc_local(radius_px: float, span: float, shift: float) -> np.ndarray:
    """An arc of a circle through the origin, apex at the origin, bulging toward -y."""
    n = max(3, math.ceil(radius_px * span / _curve_step(radius_px)) + 1)
    phi = np.linspace(-span / 2, span / 2, n) + shift
    return np.stack([radius_px * np.sin(phi), radius_px * (1.0 - np.cos(phi))], axis=1)


def _ellipse_local(a_px: float, b_px: float, t0: float, span: float) -> np.ndarray:
    """An ellipse's arc around parameter t0, that point at the origin with its tangent along +x."""
    radius_min = b_px * b_px / a_px  # smallest radius of curvature, at the ends of the major axis
    n = max(3, math.ceil(max(a_px, b_px) * span / _curve_step(radius_min)) + 1)
    t = np.linspace(t0 - span / 2, t0 + span / 2, n)
    pts = np.stack([a_px * np.cos(t), b_px * np.sin(t)], axis=1)
    mid = np.array([a_px * math.cos(t0), b_px * math.sin(t0)])
    tangent = math.atan2(b_px * math.cos(t0), -a_px * math.sin(t0))
    return (pts - mid) @ _rot(-tangent).T


def _wavy_local(amplitude_px: float, wavelength_px: float, phase: float) -> np.ndarray:
    radius_min = wavelength_px**2 / (4.0 * math.pi**2 * amplitude_px)
    step = _curve_step(radius_min)
    half = 330.0  # beyond the image's half-diagonal from any anchor near the centre
    x = np.arange(-half, half + step, step)
    y = amplitude_px * np.sin(2.0 * math.pi * x / wavelength_px + phase)
    return np.stack([x, y - amplitude_px * math.sin(phase)], axis=1)


def _heading(rng: np.random.Generator) -> float:
    """The target's direction at its anchor: along the image's x axis within +-FOLLOWING_SPREAD_RAD
    (either way) with probability FOLLOWING_SHARE, any direction otherwise."""
    if rng.uniform() < FOLLOWING_SHARE:
        flip = math.pi if rng.uniform() < 0.5 else 0.0
        return float(rng.uniform(-FOLLOWING_SPREAD_RAD, FOLLOWING_SPREAD_RAD)) + flip
    return float(rng.uniform(-math.pi, math.pi))


def _target_shape(
    rng: np.random.Generator, kind: str, split: str, k: SensorIntrinsics, domain: str = "mini"
) -> tuple[np.ndarray, dict[str, float], bool]:
    """The target's crest in pixels (N, 2), its shape parameters and whether its ends are flat."""
    centre = np.array([k.cx, k.cy])
    theta = _heading(rng)
    offset = rng.uniform(-60.0, 60.0, size=2)
    flat = False
    if kind == "straight":
        d = np.array([math.cos(theta), math.sin(theta)])
        anchor = centre + float(rng.uniform(-60.0, 60.0)) * np.array([-d[1], d[0]])
        if domain == "wide":
            ends = rng.uniform()
            if ends < 0.5 * WIDE_END_IN_VIEW_SHARE:  # a finite edge, like a cube's, both ends in view
                half = 0.5 * float(rng.uniform(*WIDE_SEGMENT_PX))
                mid = anchor + float(rng.uniform(-40.0, 40.0)) * d
                pts = np.stack([mid - half * d, mid + half * d])
                return pts, {"angle_rad": theta, "end_in_view": 2.0}, True
            if ends < WIDE_END_IN_VIEW_SHARE:
                end = anchor + float(rng.uniform(-60.0, 60.0)) * d
                pts = np.stack([end - _FAR_PX * d, end])
                return pts, {"angle_rad": theta, "end_in_view": 1.0}, True
            pts = np.stack([anchor - _FAR_PX * d, anchor + _FAR_PX * d])
            return pts, {"angle_rad": theta, "end_in_view": 0.0}, False
        if rng.uniform() < END_IN_VIEW_SHARE:
            end = anchor + float(rng.uniform(-60.0, 60.0)) * d
            pts = np.stack([end - _FAR_PX * d, end])
            flat = True
        else:
            pts = np.stack([anchor - _FAR_PX * d, anchor + _FAR_PX * d])
        return pts, {"angle_rad": theta, "end_in_view": float(flat)}, flat
    if kind == "arc":
        radius_mm = _uniform_union(rng, ARC_RADIUS_MM[split], log=True)
        span = math.radians(float(rng.uniform(60.0, 150.0)))
        local = _arc_local(_mm_to_px(radius_mm, k), span, float(rng.uniform(-0.25, 0.25)) * span)
        pts = _with_tangents(_place(local, theta, centre + offset))
        return pts, {"radius_mm": radius_mm, "span_deg": math.degrees(span)}, flat
    if kind == "corner":
        interior = math.radians(_uniform_union(rng, CORNER_INTERIOR_DEG[split], log=False))
        vertex = centre + rng.uniform([-100.0, -70.0], [100.0, 70.0])
        # Coming in along +x (the heading), turning left or right by the exterior angle.
        turn = float(rng.choice([-1.0, 1.0])) * (math.pi - interior)
        local = np.array([[-_FAR_PX, 0.0], [0.0, 0.0], [_FAR_PX * math.cos(turn), _FAR_PX * math.sin(turn)]])
        pts = _place(local, theta, vertex)
        return pts, {"interior_deg": math.degrees(interior)}, flat
    if kind == "wavy":
        amplitude_mm = float(rng.uniform(0.2, 0.8))
        wavelength_mm = float(rng.uniform(6.0, 15.0))
        local = _wavy_local(
            _mm_to_px(amplitude_mm, k), _mm_to_px(wavelength_mm, k), float(rng.uniform(0, 2 * math.pi))
        )
        pts = _place(local, theta, centre + offset)
        return pts, {"amplitude_mm": amplitude_mm, "wavelength_mm": wavelength_mm}, flat
    if kind == "ellipse":
        a_mm = float(rng.uniform(6.0, 20.0))
        b_mm = a_mm * float(rng.uniform(0.35, 0.7))
        span = math.radians(float(rng.uniform(60.0, 150.0)))
        local = _ellipse_local(
            _mm_to_px(a_mm, k), _mm_to_px(b_mm, k), float(rng.uniform(-math.pi, math.pi)), span
        )
        pts = _with_tangents(_place(local, theta, centre + offset))
        return pts, {"semi_major_mm": a_mm, "semi_minor_mm": b_mm, "span_deg": math.degrees(span)}, flat
    raise ValueError(f"unknown contour kind {kind!r}")


# --- lifting to 3D and checking contact ---------------------------------------------------------


@dataclass(frozen=True)
class _Plane:
    """The object's plane through the camera frame: Z = z_c + tan(pitch) X + tan(roll) Y."""

    tx: float
    ty: float

    def tilt_factor(self, uv: np.ndarray, k: SensorIntrinsics) -> np.ndarray:
        """1 - tx a - ty b per pixel (a, b the normalised ray): Z = z_c / factor on the plane's ray."""
        a = (uv[..., 0] - k.cx) / k.f
        b = (uv[..., 1] - k.cy) / k.f
        return 1.0 - self.tx * a - self.ty * b

    def lift(self, uv: np.ndarray, z_c: float, k: SensorIntrinsics) -> np.ndarray:
        z = z_c / self.tilt_factor(uv, k)
        return np.stack([(uv[:, 0] - k.cx) * z / k.f, (uv[:, 1] - k.cy) * z / k.f, z], axis=1)


def _densify(uv: np.ndarray, step: float = 0.5) -> np.ndarray:
    """Points every ``step`` px along a polyline (N, 2), the polyline's vertices included."""
    out = []
    for a, b in itertools.pairwise(uv):
        n = max(1, math.ceil(float(np.hypot(*(b - a))) / step))
        lam = np.arange(n)[:, None] / n
        out.append(a + lam * (b - a))
    out.append(uv[-1:])
    return np.concatenate(out)


def _in_view(uv: np.ndarray, k: SensorIntrinsics, margin: float = 0.0) -> np.ndarray:
    return (
        (uv[:, 0] >= -margin)
        & (uv[:, 0] <= k.width - 1 + margin)
        & (uv[:, 1] >= -margin)
        & (uv[:, 1] <= k.height - 1 + margin)
    )


def _trim(uv: np.ndarray, k: SensorIntrinsics, margin: float) -> np.ndarray:
    """The contiguous part of a polyline from its first to its last vertex near the image (with one
    vertex beyond each end), so that curves far outside cost nothing to render."""
    near = np.flatnonzero(_in_view(uv, k, margin))
    if near.size == 0:
        return uv[:2]
    lo, hi = max(int(near[0]) - 1, 0), min(int(near[-1]) + 2, len(uv))
    return uv[lo:hi] if hi - lo >= 2 else uv[max(hi - 2, 0) : hi]


def _contact_rho(profile: RidgeProfile, indentation: float) -> float:
    """Share of the half-width over which a ridge pressed ``indentation`` past the rest surface
    touches it (the inverse of ``height (1 - g(rho)) = indentation``)."""
    q = min(max(indentation / profile.height, 0.0), 1.0)
    if profile.shape == "triangular":
        return q
    if profile.shape == "rounded":
        return math.acos(1.0 - 2.0 * q) / math.pi
    return 1.0 - (1.0 - profile.top_fraction) * (1.0 - q)


def _half_width_px(profile: RidgeProfile, indentation: float, k: SensorIntrinsics) -> float:
    half = 0.5 * profile.width * (1.0 + abs(profile.asymmetry))
    return _contact_rho(profile, indentation) * half / k.metres_per_pixel


@dataclass(frozen=True)
class _Ridge:
    crest: np.ndarray
    profile: RidgeProfile
    contact_uv: np.ndarray  # half-pixel samples of the crest in contact and in view
    max_indentation: float


def _random_profile(
    rng: np.random.Generator,
    max_indentation: float,
    flat: bool,
    shape: str | None = None,
    asymmetry: float = ASYMMETRY,
) -> RidgeProfile:
    height = max_indentation + float(rng.uniform(0.3e-3, 1.5e-3))
    shape = shape or str(rng.choice(["rounded", "trapezoid", "triangular"]))
    return RidgeProfile(
        height=height,
        width=2.0 * height * float(rng.uniform(0.4, 1.2)),
        shape=shape,  # type: ignore[arg-type]
        asymmetry=float(rng.uniform(-asymmetry, asymmetry)),
        end_caps="flat" if flat else "round",
        top_fraction=float(rng.uniform(0.15, 0.6)),
    )


def _lift_ridge(
    rng: np.random.Generator,
    uv: np.ndarray,
    press_m: float,
    plane: _Plane,
    flat: bool,
    k: SensorIntrinsics,
    asymmetry: float = ASYMMETRY,
) -> _Ridge | None:
    """A ridge along the pixel polyline ``uv`` pressed ``press_m`` at its point nearest the image
    centre, on the tilted plane (profile asymmetry up to ``asymmetry``); None if too little of
    it touches the gel in view."""
    uv = _trim(uv, k, margin=200.0)
    dense = _densify(uv)
    nearest = dense[int(np.argmin(np.hypot(dense[:, 0] - k.cx, dense[:, 1] - k.cy)))]
    z_near = k.z_rest - press_m
    z_c = z_near * float(plane.tilt_factor(nearest, k))
    depth = z_c / plane.tilt_factor(dense, k)
    view = _in_view(dense, k)
    touching = view & (depth < k.z_rest - _CONTACT_MARGIN_M)
    if int(touching.sum()) < MIN_CONTACT_SAMPLES:
        return None
    max_indentation = float(k.z_rest - depth[view].min())
    profile = _random_profile(rng, max_indentation, flat, asymmetry=asymmetry)
    return _Ridge(plane.lift(uv, z_c, k), profile, dense[touching], max_indentation)


def _distance_from_centre(uv: np.ndarray, k: SensorIntrinsics) -> float:
    return float(np.hypot(uv[:, 0] - k.cx, uv[:, 1] - k.cy).min())


def _min_separation(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a[::4], b[::4]
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)
    return float(np.sqrt(d2.min()))


def _distractor_edge(
    rng: np.random.Generator, target: _Ridge, plane: _Plane, k: SensorIntrinsics, asymmetry: float
) -> _Ridge | None:
    centre = np.array([k.cx, k.cy])
    t_uv = target.contact_uv
    axis = fit_line_weighted(t_uv)
    theta = axis.angle_rad + float(rng.uniform(-0.8, 0.8))
    d = np.array([math.cos(theta), math.sin(theta)])
    n = np.array([-d[1], d[0]])
    offset = float(rng.choice([-1.0, 1.0])) * float(rng.uniform(40.0, 150.0))
    anchor = centre + offset * n + float(rng.uniform(-40.0, 40.0)) * d
    uv = np.stack([anchor - _FAR_PX * d, anchor + _FAR_PX * d])
    ridge = _lift_ridge(rng, uv, float(rng.uniform(0.2e-3, 1.5e-3)), plane, False, k, asymmetry)
    if ridge is None:
        return None
    if _distance_from_centre(ridge.contact_uv, k) < _distance_from_centre(t_uv, k) + TARGET_MARGIN_PX:
        return None
    clearance = (
        _half_width_px(target.profile, target.max_indentation, k)
        + _half_width_px(ridge.profile, ridge.max_indentation, k)
        + CLEARANCE_PX
    )
    if _min_separation(t_uv, ridge.contact_uv) < clearance:
        return None
    return ridge


def _distractor_bump(rng: np.random.Generator, target: _Ridge, k: SensorIntrinsics) -> Bump | None:
    radius = float(rng.uniform(1.0e-3, 4.0e-3))
    press = float(rng.uniform(0.2e-3, 1.2e-3))
    apex_uv = rng.uniform([15.0, 15.0], [k.width - 16.0, k.height - 16.0])
    t_uv = target.contact_uv
    contact_radius_px = math.sqrt(2.0 * radius * press) / k.metres_per_pixel
    if _distance_from_centre(apex_uv[None, :], k) < _distance_from_centre(t_uv, k) + TARGET_MARGIN_PX:
        return None
    clearance = _half_width_px(target.profile, target.max_indentation, k) + contact_radius_px + CLEARANCE_PX
    if float(np.hypot(*(t_uv - apex_uv).T).min()) < clearance:
        return None
    z = k.z_rest - press
    apex = ((apex_uv[0] - k.cx) * z / k.f, (apex_uv[1] - k.cy) * z / k.f, z)
    return Bump((float(apex[0]), float(apex[1]), float(apex[2])), radius)


# --- the public API -----------------------------------------------------------------------------


def sample_scene(
    rng: np.random.Generator,
    split: str,
    intrinsics: SensorIntrinsics | None = None,
    domain: str = "mini",
) -> Scene:
    """Draw one scene of the given split ("train" or "test") and domain ("mini" or "wide"), see
    the module docstring."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if domain not in DOMAINS:
        raise ValueError(f"domain must be one of {DOMAINS}, got {domain!r}")
    k = intrinsics or SensorIntrinsics()
    shares = KIND_SHARES[split]
    kinds = list(shares)
    kind = str(kinds[int(rng.choice(len(kinds), p=np.array([shares[x] for x in kinds])))])
    params = random_render_params(rng, domain=domain)
    asymmetry = WIDE_ASYMMETRY if domain == "wide" else ASYMMETRY
    if kind == "none":
        return Scene(split, kind, "none", (), (), (), None, params, 0.0, 0.0, 0.0, {}, domain)
    for _ in range(_MAX_TRIES):
        pitch = float(rng.uniform(-MAX_TILT_RAD, MAX_TILT_RAD))
        roll = float(rng.uniform(-MAX_TILT_RAD, MAX_TILT_RAD))
        plane = _Plane(math.tan(pitch), math.tan(roll))
        press = float(np.exp(rng.uniform(*np.log(PRESS_RANGE_M))))
        uv, shape, flat = _target_shape(rng, kind, split, k, domain)
        # A strongly asymmetric profile folds over itself at a polygon's vertex (the flanks'
        # widths jump there): corners keep the measured range.
        target = _lift_ridge(rng, uv, press, plane, flat, k, ASYMMETRY if kind == "corner" else asymmetry)
        if target is None:
            continue
        crests, profiles, bumps = [target.crest], [target.profile], []
        distractor = "none"
        if rng.uniform() < MULTI_CONTACT_SHARE:
            distractor = "edge" if rng.uniform() < 0.5 else "bump"
            for _ in range(_MAX_TRIES):
                if distractor == "edge":
                    other = _distractor_edge(rng, target, plane, k, asymmetry)
                    if other is not None:
                        crests.append(other.crest)
                        profiles.append(other.profile)
                        break
                else:
                    bump = _distractor_bump(rng, target, k)
                    if bump is not None:
                        bumps.append(bump)
                        break
            else:
                distractor = "none"  # no room for one beside this target
        return Scene(
            split,
            kind,
            distractor,
            tuple(crests),
            tuple(profiles),
            tuple(bumps),
            0,
            params,
            press,
            pitch,
            roll,
            dict(shape),
            domain,
        )
    raise RuntimeError(f"could not place a {kind} contour in contact after {_MAX_TRIES} tries")


def render_sample(
    scene: Scene,
    rng: np.random.Generator,
    model: TactileModel | None = None,
    intrinsics: SensorIntrinsics | None = None,
) -> Sample:
    """Render a scene (camera noise and dust from ``rng``) and derive its labels."""
    k = intrinsics or (model.intrinsics if model is not None else SensorIntrinsics())
    renderer = TactileRenderer(k, scene.params, rng, model=model)
    dm = ridge_depth_map(list(scene.crests), list(scene.profiles), k, bumps=scene.bumps)
    crest = None if scene.target is None else scene.crests[scene.target]
    frame = renderer.render(dm, target_contour_C=crest)
    contact = frame.contact_mask
    empty = np.zeros((0, 2), np.int32)
    if crest is None:
        target_mask = np.zeros_like(contact)
        return Sample(
            frame.rgb,
            frame.depth,
            contact,
            target_mask,
            empty,
            None,
            frame.s1,
            frame.s2,
            frame.xi,
            bool(contact.any()),
            False,
            scene.kind,
            scene,
        )
    if len(scene.crests) == 1 and not scene.bumps:
        alone = dm < k.z_rest
    else:
        alone = ridge_depth_map([crest], [scene.profiles[scene.target]], k) < k.z_rest
    target_mask = alone & contact
    samples = frame.contour_px.astype(np.float64)
    px = np.rint(samples).astype(np.int32)
    inside = target_mask[px[:, 1], px[:, 0]] if len(px) else np.zeros(0, bool)
    line = fit_line_weighted(samples[inside]) if int(inside.sum()) >= 2 else None
    px = px[inside]
    if len(px):
        _, first = np.unique(px, axis=0, return_index=True)
        px = px[np.sort(first)]
    else:
        px = empty
    others = int((contact & ~alone).sum())
    return Sample(
        frame.rgb,
        frame.depth,
        contact,
        target_mask,
        px.astype(np.int32),
        line,
        frame.s1,
        frame.s2,
        frame.xi,
        bool(target_mask.any()),
        others >= MIN_DISTRACTOR_PX,
        scene.kind,
        scene,
    )


def make_sample(
    seed: int, index: int, split: str, model: TactileModel | None = None, domain: str = "mini"
) -> Sample:
    """Sample ``index`` of the dataset ``(seed, split, domain)``: ``rng = default_rng([seed, index])``."""
    if index < 0 or seed < 0:
        raise ValueError(f"seed and index must be >= 0, got {seed}, {index}")
    rng = np.random.default_rng([seed, index])
    return render_sample(sample_scene(rng, split, domain=domain), rng, model)
