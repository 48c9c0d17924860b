"""Random contours nobody tuned for: polygons, polylines and smooth curves, seeded.

``generate(seed, count, spec)`` makes ``count`` contours, each from its own seed
(``SeedSequence([seed, index])``), so that contour ``i`` of a seed is the same whatever the count.
The kinds, in turn:

- ``polygon``: a closed polygon, star-shaped about its centre (so it never crosses itself), with
  3 to ``max_vertices`` corners; convex corners turn left (a closed contour runs
  counter-clockwise), concave ones right;
- ``polyline``: an open chain of 1 to ``max_vertices - 2`` corners, each turning either way;
- ``smooth-closed``: a closed curve ``r(theta) = R (1 + sum a_k cos(k theta + phi_k))``;
- ``smooth-open``: an open curve whose curvature is a sum of two sines along its length.

Every corner turns by ``corner_deg`` (default 30 to 150 degrees; the sensor's ``min``), every side
is ``size_m`` long (1 to 8 cm), a smooth curve bends no tighter than ``min_radius_m`` (the
radius the gel follows: the shipped ``s-shape`` and ``circle`` bend at 3 cm), and no two parts of a
contour that are not neighbours come closer than ``clearance_m``, so that the sensor never sees
two pieces of one contour at once (a feature of the touch, not of a controller, would fail
there). The start is random: a closed contour's first point is a vertex (the run starts at a
corner) or the middle of a side; an open one's first side is 1 cm (a start at its first corner)
or longer. All lengths in metres, angles in radians inside; CSV coordinates in metres.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

KINDS = ("polygon", "polyline", "smooth-closed", "smooth-open")
# An open contour's trial starts this far along it (shared/sim/scenarios.py's CSV default): a
# first side of this length puts the start at the first corner.
OPEN_START_M = 0.01
_MAX_TRIES = 20_000

__all__ = [
    "KINDS",
    "ContourSpec",
    "GeneratedContour",
    "corner_turns",
    "generate",
    "parse_range",
    "write_csv",
]


def parse_range(text: str, name: str, scale: float = 1.0) -> tuple[float, float]:
    """``"MIN:MAX"`` (or one number) times ``scale``, checked: finite, 0 < MIN <= MAX."""
    parts = text.split(":")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"{name} must be MIN:MAX (numbers), got {text!r}") from None
    if len(values) == 1:
        values = values * 2
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be MIN:MAX, got {text!r}")
    lo, hi = values
    if not 0.0 < lo <= hi:
        raise ValueError(f"{name} needs 0 < MIN <= MAX, got {text!r}")
    return lo * scale, hi * scale


@dataclass(frozen=True)
class ContourSpec:
    """What a generated contour may be (see the module doc); SI units."""

    corner_rad: tuple[float, float] = (math.radians(30.0), math.radians(150.0))
    size_m: tuple[float, float] = (0.01, 0.08)
    min_radius_m: float = 0.02
    clearance_m: float = 0.015
    max_vertices: int = 6
    kinds: tuple[str, ...] = KINDS

    def __post_init__(self) -> None:
        lo, hi = self.corner_rad
        if not 0.0 < lo <= hi < math.pi:
            raise ValueError(f"corner turns must satisfy 0 < MIN <= MAX < 180 degrees, got {self.corner_rad}")
        lo, hi = self.size_m
        if not 0.0 < lo <= hi:
            raise ValueError(f"side lengths must satisfy 0 < MIN <= MAX, got {self.size_m}")
        for name in ("min_radius_m", "clearance_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a positive length [m], got {value}")
        if self.max_vertices < 3:
            raise ValueError(f"max_vertices must be at least 3, got {self.max_vertices}")
        unknown = set(self.kinds) - set(KINDS)
        if not self.kinds or unknown:
            raise ValueError(f"kinds must be some of {KINDS}, got {self.kinds}")


@dataclass(frozen=True)
class GeneratedContour:
    """One generated contour: its points (N, 2) [m], whether it is closed, and how it was made."""

    name: str
    kind: str
    points: np.ndarray
    closed: bool
    start: str  # "corner" or "mid-edge" ("smooth" for a smooth curve)
    corners_rad: tuple[float, ...] = field(default=())  # each corner's signed turn (left > 0)

    @property
    def length_m(self) -> float:
        P = np.vstack([self.points, self.points[:1]]) if self.closed else self.points
        return float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))


def corner_turns(points: np.ndarray, closed: bool, min_turn_rad: float = math.radians(5.0)) -> np.ndarray:
    """Signed turns [rad] (left positive) at a polyline's vertices that turn by more than
    ``min_turn_rad`` (an open polyline's ends turn by nothing)."""
    P = np.asarray(points, dtype=float)[:, :2]
    n = len(P)
    if n < 3:
        return np.empty(0)
    idx = np.arange(n) if closed else np.arange(1, n - 1)
    d_in = P[idx] - P[(idx - 1) % n]
    d_out = P[(idx + 1) % n] - P[idx]
    turn = np.arctan2(d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0], np.einsum("ij,ij->i", d_in, d_out))
    return turn[np.abs(turn) > min_turn_rad]


def _segment_distance(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> float:
    """Least distance between two planar segments (they do not cross: checked apart)."""

    def point_segment(p: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> float:
        d = s1 - s0
        t = float(np.clip(np.dot(p - s0, d) / max(float(np.dot(d, d)), 1e-18), 0.0, 1.0))
        return float(np.linalg.norm(p - (s0 + t * d)))

    return min(
        point_segment(a0, b0, b1),
        point_segment(a1, b0, b1),
        point_segment(b0, a0, a1),
        point_segment(b1, a0, a1),
    )


def _cross(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> bool:
    def orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> float:
        return float((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))

    return (orient(a0, a1, b0) * orient(a0, a1, b1) < 0) and (orient(b0, b1, a0) * orient(b0, b1, a1) < 0)


def _clear(P: np.ndarray, closed: bool, clearance: float, step: float | None = None) -> bool:
    """No two segments that are not within ``clearance`` of each other along the contour come
    closer than ``clearance`` or cross. ``step``: resample to this spacing first (smooth curves)."""
    if step is not None:
        P = _resample(P, closed, step)
    ext = np.vstack([P, P[:1]]) if closed else P
    seg_len = np.linalg.norm(np.diff(ext, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = cum[-1]
    n = len(ext) - 1
    for i in range(n):
        for j in range(i + 1, n):
            # How far apart along the contour the two segments are (both ways round when closed).
            gap = cum[j] - cum[i + 1]
            if closed:
                gap = min(gap, total - cum[j + 1] + cum[i])
            if gap < 2.0 * clearance:
                continue
            if _cross(ext[i], ext[i + 1], ext[j], ext[j + 1]):
                return False
            if _segment_distance(ext[i], ext[i + 1], ext[j], ext[j + 1]) < clearance:
                return False
    return True


def _resample(P: np.ndarray, closed: bool, step: float) -> np.ndarray:
    ext = np.vstack([P, P[:1]]) if closed else P
    seg = np.linalg.norm(np.diff(ext, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(cum[-1] / step), 3)
    s = np.linspace(0.0, cum[-1], n, endpoint=not closed)
    return np.column_stack([np.interp(s, cum, ext[:, 0]), np.interp(s, cum, ext[:, 1])])


def _polygon(rng: np.random.Generator, spec: ContourSpec) -> tuple[np.ndarray, tuple[float, ...]] | None:
    n = int(rng.integers(3, spec.max_vertices + 1))
    # Star-shaped about the origin: vertices in order of angle, never crossing.
    gaps = rng.dirichlet(np.full(n, 4.0)) * 2.0 * math.pi
    theta = float(rng.uniform(0, 2 * math.pi)) + np.cumsum(gaps)
    radius = rng.uniform(0.5 * spec.size_m[0], spec.size_m[1], n)
    P = np.column_stack([radius * np.cos(theta), radius * np.sin(theta)])
    sides = np.linalg.norm(np.roll(P, -1, axis=0) - P, axis=1)
    if np.any(sides < spec.size_m[0]) or np.any(sides > spec.size_m[1]):
        return None
    turns = corner_turns(P, True, 0.0)
    if (
        len(turns) != n
        or np.any(np.abs(turns) < spec.corner_rad[0])
        or np.any(np.abs(turns) > spec.corner_rad[1])
    ):
        return None
    if not _clear(P, True, spec.clearance_m):
        return None
    return P, tuple(float(t) for t in turns)


def _polyline(
    rng: np.random.Generator, spec: ContourSpec, at_corner: bool
) -> tuple[np.ndarray, tuple[float, ...]] | None:
    corners = int(rng.integers(1, max(2, spec.max_vertices - 1)))
    sides = rng.uniform(spec.size_m[0], spec.size_m[1], corners + 1)
    if at_corner:
        sides[0] = OPEN_START_M
    turns = rng.uniform(spec.corner_rad[0], spec.corner_rad[1], corners) * rng.choice([-1.0, 1.0], corners)
    heading = np.concatenate([[0.0], np.cumsum(turns)])
    steps = np.column_stack([np.cos(heading), np.sin(heading)]) * sides[:, None]
    P = np.vstack([[0.0, 0.0], np.cumsum(steps, axis=0)])
    if not _clear(P, False, spec.clearance_m):
        return None
    return P, tuple(float(t) for t in turns)


def _smooth_closed(rng: np.random.Generator, spec: ContourSpec) -> np.ndarray | None:
    theta = np.linspace(0.0, 2.0 * math.pi, 720, endpoint=False)
    R = float(
        rng.uniform(
            max(spec.min_radius_m, 0.5 * spec.size_m[0]), max(spec.min_radius_m, 0.5 * spec.size_m[1])
        )
    )
    r = np.ones_like(theta)
    for k in (2, 3, 4):
        r += rng.uniform(0.0, 0.25 / k) * np.cos(k * theta + rng.uniform(0, 2 * math.pi))
    P = np.column_stack([R * r * np.cos(theta), R * r * np.sin(theta)])
    if _min_radius(P, True) < spec.min_radius_m or not _clear(P, True, spec.clearance_m, step=0.002):
        return None
    return P


def _smooth_open(rng: np.random.Generator, spec: ContourSpec) -> np.ndarray | None:
    length = float(rng.uniform(max(0.06, 2 * spec.size_m[0]), max(0.06, 2 * spec.size_m[1])))
    s = np.linspace(0.0, length, int(length / 0.0005) + 1)
    kappa = np.zeros_like(s)
    for _ in range(2):
        wavelength = rng.uniform(0.03, 0.12)
        kappa += (
            rng.uniform(-0.5, 0.5)
            / spec.min_radius_m
            * np.sin(2 * math.pi * s / wavelength + rng.uniform(0, 6.3))
        )
    heading = np.concatenate([[0.0], np.cumsum(kappa[:-1] * np.diff(s))])
    steps = np.column_stack([np.cos(heading), np.sin(heading)]) * np.diff(s, prepend=0.0)[:, None]
    P = np.cumsum(steps, axis=0)
    if _min_radius(P, False) < spec.min_radius_m or not _clear(P, False, spec.clearance_m, step=0.002):
        return None
    return P


def _min_radius(P: np.ndarray, closed: bool) -> float:
    """The least radius of curvature [m] of a finely sampled curve (from three points at a time)."""
    a = np.roll(P, 1, axis=0) if closed else P[:-2]
    b = P if closed else P[1:-1]
    c = np.roll(P, -1, axis=0) if closed else P[2:]
    ab, bc, ca = (np.linalg.norm(x - y, axis=1) for x, y in ((a, b), (b, c), (c, a)))
    area2 = np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    with np.errstate(divide="ignore"):
        radius = ab * bc * ca / np.maximum(2.0 * area2, 1e-30)
    return float(np.min(radius))


def _start_at(P: np.ndarray, at_corner: bool, rng: np.random.Generator) -> np.ndarray:
    """A closed polygon's vertices rotated so that the run starts at a vertex, or at the middle of
    a side (inserted as the first point)."""
    i = int(rng.integers(len(P)))
    P = np.roll(P, -i, axis=0)
    if at_corner:
        return P
    return np.vstack([0.5 * (P[0] + P[1]), P[1:], P[:1]])


def _one(name: str, kind: str, rng: np.random.Generator, spec: ContourSpec) -> GeneratedContour:
    at_corner = bool(rng.integers(2))
    for _ in range(_MAX_TRIES):
        if kind == "polygon":
            made = _polygon(rng, spec)
            if made is not None:
                P = _start_at(made[0], at_corner, rng)
                start = "corner" if at_corner else "mid-edge"
                turns = tuple(float(t) for t in corner_turns(P, True))  # in the order the run meets them
                return GeneratedContour(name, kind, P, True, start, turns)
        elif kind == "polyline":
            made = _polyline(rng, spec, at_corner)
            if made is not None:
                return GeneratedContour(
                    name, kind, made[0], False, "corner" if at_corner else "mid-edge", made[1]
                )
        elif kind == "smooth-closed":
            P = _smooth_closed(rng, spec)
            if P is not None:
                return GeneratedContour(
                    name, kind, np.roll(P, -int(rng.integers(len(P))), axis=0), True, "smooth"
                )
        else:
            P = _smooth_open(rng, spec)
            if P is not None:
                return GeneratedContour(name, kind, P, False, "smooth")
    raise ValueError(
        f"no {kind} contour meets the constraints in {_MAX_TRIES} tries"
        f" (corners {np.degrees(spec.corner_rad)}"
        f" deg, sides {spec.size_m} m, clearance {spec.clearance_m} m): widen the ranges"
    )


def generate(seed: int, count: int, spec: ContourSpec | None = None) -> Iterator[GeneratedContour]:
    """Contours ``0 .. count-1`` of ``seed``: the kinds in turn, each contour from its own seed."""
    spec = spec or ContourSpec()
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    for i in range(count):
        kind = spec.kinds[i % len(spec.kinds)]
        rng = np.random.default_rng(np.random.SeedSequence([seed, i]))
        yield _one(f"gen-{seed}-{i:03d}-{kind}", kind, rng, spec)


def write_csv(contour: GeneratedContour, folder: str | Path) -> Path:
    """``folder/NAME.csv``: ``x,y`` rows in metres (a closed contour ends at its first point), with
    a comment saying how it was made (what ``vbt run FILE.csv`` reads)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{contour.name}.csv"
    P = np.vstack([contour.points, contour.points[:1]]) if contour.closed else contour.points
    turns = " ".join(f"{math.degrees(t):+.1f}" for t in contour.corners_rad) or "none"
    start = {"corner": "at a corner", "mid-edge": "mid-edge"}.get(contour.start, "on a smooth curve")
    shape = "closed" if contour.closed else "open"
    lines = [
        f"# {contour.name}: {contour.kind}, {shape}, {contour.length_m * 100:.1f} cm, starts {start}",
        f"# corner turns [deg, left +]: {turns}",
        "x,y",
        *(f"{x:.6f},{y:.6f}" for x, y in P),
    ]
    path.write_text("\n".join(lines) + "\n")
    return path
