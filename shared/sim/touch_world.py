"""The simulated touch world: ground-truth tactile features from a sensor pose.

An object is a raised ridge along a 3D contour (its crest) in the base/world frame B. Given the
sensor camera pose ``T_BC`` (C to B), :class:`TouchWorld` finds where the crest crosses the two
image columns that define s1 and s2 (``SensorIntrinsics.columns``), keeps the crossings where the
crest presses into the gel (depth below the gel's rest depth ``z_rest``), and returns the tactile
points and the contour features ``xi = E(s1, s2)``, as the segmenter would see them without noise.

Geometry, briefly: the crest is a polyline resampled at a fine spacing (0.25 mm by default), so
the column crossings are found exactly on that polyline by the sign change of ``X - k Z`` (the
plane through the camera origin and the column, ``k = (u_col - cx) / f``) and interpolated
linearly. A compliant crest (a zipper, a seam) sinks under the gel along the optical axis: a
crest point at depth Z < z_rest is seen at ``z_rest - (z_rest - Z) (1 - compliance)``.

Only the contour segments near the sensor are examined: the contour's segments are grouped in
chunks of consecutive segments with bounding spheres, and a chunk is examined only when its sphere
meets the sphere bounding the sensing volume (exact, no windowing heuristics).

Corners (vertices where the crest turns by more than ``CORNER_MIN_TURN_RAD``) are reported as
the image would show them (:class:`CornerReading`), and where one keeps a column from crossing the
crest, that column's point is the other point's edge extended past the vertex.

A reading's arc (progress along the contour) is the nearest contour point's, sought near the
previous reading's arc when there is one, so that it runs on continuously through a self-crossing
(a figure-8) instead of jumping to the other branch.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from shared.tactile_model import TactileModel

DEFAULT_SPACING = 0.25e-3  # [m] resampling spacing of contours, fine against the 0.063 mm/px scale
_CHUNK = 32  # consecutive segments per bounding sphere
_DUPLICATE_TOL = 1e-9  # [m] consecutive points closer than this are merged
# How far the gel centre may move between two readings [m]: 0.5 m/s at the loop's 50 Hz, far above
# any following speed. The arc window around the previous reading adds ARC_MARGIN_M, because the
# nearest point moves faster along a curve than a sensor beside it. Both stay far below the arc
# between the two branches at a crossing (half a figure-8).
MAX_STEP_M = 0.010
ARC_MARGIN_M = 0.003
# A crest vertex whose direction changes by more than this is a corner (docs/design.md, "Curves and
# corners"): a polygon's vertex, never a resampled smooth curve (0.01 rad a point on a 3 cm radius).
CORNER_MIN_TURN_RAD = 0.3

__all__ = [
    "ARC_MARGIN_M",
    "CORNER_MIN_TURN_RAD",
    "DEFAULT_SPACING",
    "MAX_STEP_M",
    "Contour",
    "CornerReading",
    "TouchObject",
    "TouchReading",
    "TouchWorld",
    "banana",
    "circle",
    "hexagon",
    "plate",
    "polyline",
    "s_shape",
    "scalar_contour_features",
    "seam",
    "shoe_last",
    "straight_edge",
    "zipper",
]


def _unit_rows(a: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    return a / np.where(n > 0.0, n, 1.0)


class _SegmentIndex:
    """Chunks of consecutive polyline segments with bounding spheres, for local queries."""

    def __init__(self, points: np.ndarray, closed: bool, pad: float = 0.0, chunk: int = _CHUNK) -> None:
        n = len(points)
        self.points = points
        self.n_segments = n if closed else n - 1
        self.chunk = chunk
        n_chunks = max(1, math.ceil(self.n_segments / chunk))
        first = np.arange(n_chunks)[:, None] * chunk
        offsets = np.arange(chunk + 1)[None, :]
        rows = first + offsets  # point indices, K + 1 per chunk (the next chunk's first closes it)
        self.valid = (first + offsets[:, :-1]) < self.n_segments  # (n_chunks, K) real segments
        rows = rows % n if closed else np.minimum(rows, n - 1)
        self.rows = rows
        self.segment_ids = first + offsets[:, :-1]  # (n_chunks, K)
        P = points[rows]
        self.centres = P.mean(axis=1)
        self.radii = np.linalg.norm(P - self.centres[:, None, :], axis=-1).max(axis=1) + pad
        self._reach_radius, self._reach2 = math.nan, self.radii  # chunks_near's, for its last radius
        # Per-segment tables for nearest-point queries; padding segments sit far away.
        self._seg_start = np.where(self.valid[..., None], P[:, :-1], 1e9)
        self._seg_dir = np.where(self.valid[..., None], P[:, 1:] - P[:, :-1], 0.0)
        len2 = np.einsum("ijk,ijk->ij", self._seg_dir, self._seg_dir)
        self._seg_inv_len2 = np.where(len2 > 0.0, 1.0 / np.where(len2 > 0.0, len2, 1.0), 0.0)

    def chunks_near(self, centre: np.ndarray, radius: float) -> np.ndarray:
        if radius != self._reach_radius:  # squared distances against squared reaches: no sqrt
            self._reach_radius, self._reach2 = radius, (radius + self.radii) ** 2
        w = self.centres - centre
        return np.flatnonzero(np.einsum("ij,ij->i", w, w) <= self._reach2)

    def nearest_segment(self, p: np.ndarray) -> tuple[int, float, float, np.ndarray]:
        """(segment index, fraction along it, distance, closest point) of the polyline to p."""
        d = np.sqrt(np.einsum("ij,ij->i", self.centres - p, self.centres - p))
        sel = np.flatnonzero(d - self.radii <= np.min(d + self.radii))
        A = self._seg_start[sel]
        D = self._seg_dir[sel]
        w = p - A
        frac = np.clip(np.einsum("ijk,ijk->ij", w, D) * self._seg_inv_len2[sel], 0.0, 1.0)
        e = w - frac[..., None] * D
        flat = int(np.argmin(np.einsum("ijk,ijk->ij", e, e)))
        i, j = divmod(flat, self.chunk)
        closest = A[i, j] + frac[i, j] * D[i, j]
        return int(self.segment_ids[sel[i], j]), float(frac[i, j]), float(np.linalg.norm(e[i, j])), closest


class Contour:
    """A 3D polyline in the base/world frame B [m] with the object's outward surface normals.

    The input polyline is subdivided so that no segment is longer than ``spacing`` (the input
    vertices are kept, so polygon corners stay sharp). Normals are interpolated along the
    subdivided segments and made orthogonal to the contour's tangent (a contour lies on its
    surface). Arc lengths are measured from the first point; a closed contour includes the
    closing segment and its arcs wrap modulo ``length``; an open contour's arcs are clipped to
    ``[0, length]``.
    """

    def __init__(
        self,
        points: np.ndarray | Sequence[Sequence[float]],
        closed: bool = False,
        normals: np.ndarray | Sequence[Sequence[float]] | None = None,
        spacing: float = DEFAULT_SPACING,
    ) -> None:
        P = np.array(points, dtype=float)
        if P.ndim != 2 or P.shape[1] != 3:
            raise ValueError(f"contour points must have shape (N, 3), got {P.shape}")
        if not np.all(np.isfinite(P)):
            raise ValueError("contour points must be finite")
        if normals is None:
            Nrm = np.tile([0.0, 0.0, 1.0], (len(P), 1))
        else:
            Nrm = np.array(normals, dtype=float)
            if Nrm.shape != P.shape:
                raise ValueError(f"normals must have the points' shape {P.shape}, got {Nrm.shape}")
            if not np.all(np.isfinite(Nrm)):
                raise ValueError("contour normals must be finite")
            if np.any(np.linalg.norm(Nrm, axis=1) < 1e-9):
                raise ValueError("contour normals must be non-zero")
        if not (math.isfinite(spacing) and spacing > 0.0):
            raise ValueError(f"spacing must be a positive length [m], got {spacing}")
        # Merge consecutive duplicates (and, for a closed contour, a repeated first point).
        keep = np.ones(len(P), dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(P, axis=0), axis=1) > _DUPLICATE_TOL
        P, Nrm = P[keep], Nrm[keep]
        if closed and len(P) > 1 and np.linalg.norm(P[-1] - P[0]) <= _DUPLICATE_TOL:
            P, Nrm = P[:-1], Nrm[:-1]
        if len(P) < 2:
            raise ValueError("a contour needs at least 2 distinct points")
        if closed and len(P) < 3:
            raise ValueError("a closed contour needs at least 3 distinct points")
        P, Nrm = self._subdivide(P, _unit_rows(Nrm), closed, spacing)

        self.closed = bool(closed)
        self.spacing = float(spacing)
        ext = np.vstack([P, P[:1]]) if closed else P  # the polyline's vertices, closing point included
        seg = np.diff(ext, axis=0)
        self._seg_len = np.linalg.norm(seg, axis=1)
        self._cum = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        # For the windowed nearest-point search: Python lists (bisect and scalar reads are far
        # cheaper on them than numpy's calls on one element) and the segments' vectors.
        self._cum_list = self._cum.tolist()
        self._seg_len_list = self._seg_len.tolist()
        self._seg = seg
        self._seg_len2 = self._seg_len**2
        self.length = float(self._cum[-1])
        dirs = seg / self._seg_len[:, None]
        # Vertex tangents: the mean of the adjacent segments' directions (a corner gets the bisector).
        if closed:
            T = dirs + np.roll(dirs, 1, axis=0)
        else:
            T = np.empty_like(P)
            T[0], T[-1] = dirs[0], dirs[-1]
            T[1:-1] = dirs[1:] + dirs[:-1]
        bad = np.linalg.norm(T, axis=1) < 1e-9  # a 180-degree reversal: take the incoming direction
        if np.any(bad):
            incoming = np.roll(dirs, 1, axis=0) if closed else np.vstack([dirs[:1], dirs])[: len(P)]
            T[bad] = incoming[bad]
        T = _unit_rows(T)
        Nrm = Nrm - np.sum(Nrm * T, axis=1, keepdims=True) * T
        nn = np.linalg.norm(Nrm, axis=1)
        if np.any(nn < 1e-6):
            i = int(np.argmin(nn))
            raise ValueError(f"contour normal {i} is parallel to the contour's tangent")
        Nrm = Nrm / nn[:, None]

        self.points = P
        self.normals = Nrm
        self.tangents = T
        self.arc_lengths = self._cum[: len(P)].copy()  # cumulative arc length at each point [m]
        self._ext = ext
        self._ext_T = np.vstack([T, T[:1]]) if closed else T
        self._ext_N = np.vstack([Nrm, Nrm[:1]]) if closed else Nrm
        for a in (self.points, self.normals, self.tangents, self.arc_lengths):
            a.flags.writeable = False
        self._index = _SegmentIndex(P, closed)

    @staticmethod
    def _subdivide(
        P: np.ndarray, Nrm: np.ndarray, closed: bool, spacing: float
    ) -> tuple[np.ndarray, np.ndarray]:
        ext_P = np.vstack([P, P[:1]]) if closed else P
        ext_N = np.vstack([Nrm, Nrm[:1]]) if closed else Nrm
        seg_len = np.linalg.norm(np.diff(ext_P, axis=0), axis=1)
        pieces = np.maximum(1, np.ceil(seg_len / spacing - 1e-9).astype(int))
        if np.all(pieces == 1):
            return P, Nrm
        starts = np.repeat(np.arange(len(seg_len)), pieces)
        frac = np.concatenate([np.arange(m) / m for m in pieces])[:, None]
        newP = ext_P[starts] + frac * (ext_P[starts + 1] - ext_P[starts])
        newN = ext_N[starts] + frac * (ext_N[starts + 1] - ext_N[starts])
        if not closed:
            newP = np.vstack([newP, P[-1:]])
            newN = np.vstack([newN, Nrm[-1:]])
        return newP, _unit_rows(newN)

    def __len__(self) -> int:
        return len(self.points)

    def __repr__(self) -> str:
        kind = "closed" if self.closed else "open"
        return f"Contour({len(self.points)} points, {kind}, length={self.length:.4f} m)"

    # --- arc-length parametrisation ---------------------------------------------------------------

    def wrap(self, arc: float | np.ndarray) -> float | np.ndarray:
        """An arc brought into the contour's range: modulo length (closed) or clipped (open)."""
        a = np.asarray(arc, dtype=float)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"arc length must be finite, got {arc}")
        a = np.mod(a, self.length) if self.closed else np.clip(a, 0.0, self.length)
        return float(a) if a.ndim == 0 else a

    def _locate(self, arc: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = np.asarray(self.wrap(arc))
        i = np.clip(np.searchsorted(self._cum, a, side="right") - 1, 0, len(self._seg_len) - 1)
        frac = (a - self._cum[i]) / self._seg_len[i]
        return i, frac

    def _interp(self, table: np.ndarray, arc: float | np.ndarray) -> np.ndarray:
        i, frac = self._locate(arc)
        return table[i] + frac[..., None] * (table[i + 1] - table[i])

    def point_at(self, arc: float | np.ndarray) -> np.ndarray:
        """Point(s) of the contour at arc length(s) arc [m]: (3,) or (M, 3)."""
        return self._interp(self._ext, arc)

    def tangent_at(self, arc: float | np.ndarray) -> np.ndarray:
        """Unit tangent(s) (direction of increasing arc) at arc: (3,) or (M, 3)."""
        return _unit_rows(self._interp(self._ext_T, arc))

    def normal_at(self, arc: float | np.ndarray) -> np.ndarray:
        """Unit outward surface normal(s) at arc, orthogonal to the tangent: (3,) or (M, 3)."""
        t = self.tangent_at(arc)
        n = self._interp(self._ext_N, arc)
        return _unit_rows(n - np.sum(n * t, axis=-1, keepdims=True) * t)

    def frame_at(self, arc: float) -> np.ndarray:
        """Rotation (3, 3) of the nominal sensor frame over the contour at arc, in B.

        Columns: x = tangent, y = z cross x, z = -normal (the camera looking into the object).
        """
        x = self.tangent_at(arc)
        z = -self.normal_at(arc)
        return np.column_stack([x, np.cross(z, x), z])

    def nearest(
        self, p: np.ndarray | Sequence[float]
    ) -> tuple[float | np.ndarray, float | np.ndarray, np.ndarray]:
        """(arc, distance, point) of the contour point nearest to p (3,) or to each row of p (M, 3).

        Exact on the polyline; closed contours return arcs in [0, length).
        """
        q = np.asarray(p, dtype=float)
        if q.shape[-1:] != (3,) or q.ndim not in (1, 2):
            raise ValueError(f"nearest() needs a point (3,) or points (M, 3), got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("nearest() needs finite points")
        if q.ndim == 1:
            seg, frac, dist, point = self._index.nearest_segment(q)
            arc = float(self._cum[seg] + frac * self._seg_len[seg])
            if self.closed and arc >= self.length:
                arc -= self.length
            return arc, dist, point
        arcs = np.empty(len(q))
        dists = np.empty(len(q))
        points = np.empty((len(q), 3))
        for k, qk in enumerate(q):
            arcs[k], dists[k], points[k] = self.nearest(qk)  # type: ignore[assignment]
        return arcs, dists, points

    def nearest_within(
        self, p: np.ndarray | Sequence[float], arc: float, reach: float
    ) -> tuple[float, float, np.ndarray]:
        """(arc, distance, point) of the contour point nearest to p (3,) among those within reach [m]
        of arc along the contour.

        Exact on the polyline, like :meth:`nearest`. Where a contour crosses itself (a figure-8),
        two points far apart in arc are close in space; searching around the last known arc keeps
        to the branch being followed. A closed contour's window wraps round its start (and is the
        whole contour once ``2 reach >= length``); an open contour's is clipped to [0, length].
        """
        q = np.asarray(p, dtype=float)
        if q.shape != (3,) or not all(map(math.isfinite, q.tolist())):
            raise ValueError(f"nearest_within() needs a finite point (3,), got {p!r}")
        if not math.isfinite(arc):
            raise ValueError(f"nearest_within() needs a finite arc, got {arc}")
        if not (math.isfinite(reach) and reach >= 0.0):
            raise ValueError(f"nearest_within() needs a reach >= 0 [m], got {reach}")
        L = self.length
        if self.closed and 2.0 * reach >= L:
            arc_all, dist_all, point_all = self.nearest(q)
            return float(arc_all), float(dist_all), point_all
        if self.closed:
            lo = float(np.mod(arc - reach, L))
            hi = lo + 2.0 * reach
            windows = [(lo, min(hi, L))] + ([(0.0, hi - L)] if hi > L else [])
        else:
            centre = min(max(arc, 0.0), L)
            windows = [(max(centre - reach, 0.0), min(centre + reach, L))]
        n_seg = len(self._seg_len)
        cum, seg_len = self._cum_list, self._seg_len_list
        best: tuple[float, float, np.ndarray] | None = None
        for a0, a1 in windows:
            i0 = min(max(bisect.bisect_right(cum, a0) - 1, 0), n_seg - 1)
            i1 = min(max(bisect.bisect_left(cum, a1) - 1, i0), n_seg - 1)
            A = self._ext[i0 : i1 + 1]
            D = self._seg[i0 : i1 + 1]
            w = q - A
            f = np.einsum("ij,ij->i", w, D) / self._seg_len2[i0 : i1 + 1]
            np.maximum(f, 0.0, out=f)
            np.minimum(f, 1.0, out=f)
            # Only the part of each segment inside the window counts: the end segments are cut
            # (the others lie inside it whole, their fractions clipped to [0, 1] as they are).
            for k, i in ((0, i0), (i1 - i0, i1)):
                lo = min(max((a0 - cum[i]) / seg_len[i], 0.0), 1.0)
                hi = min(max((a1 - cum[i]) / seg_len[i], 0.0), 1.0)
                f[k] = min(max(f[k], lo), hi)
            e = w - f[:, None] * D
            d2 = np.einsum("ij,ij->i", e, e)
            k = int(d2.argmin())
            dist = math.sqrt(float(d2[k]))
            if best is None or dist < best[1]:
                best = (cum[i0 + k] + float(f[k]) * seg_len[i0 + k], dist, A[k] + f[k] * D[k])
        assert best is not None  # windows is never empty
        found, dist, point = best
        if self.closed and found >= L:
            found -= L
        return found, dist, point

    def progress(self, arc_prev: float, arc_new: float) -> float:
        """Signed arc advance from arc_prev to arc_new [m]; the shorter way round if closed."""
        d = float(arc_new) - float(arc_prev)
        if self.closed and math.isfinite(d):
            d = (d + 0.5 * self.length) % self.length - 0.5 * self.length
        return d

    # --- placement ---------------------------------------------------------------------------------

    def transformed(self, R: np.ndarray, t: np.ndarray | Sequence[float]) -> Contour:
        """The contour moved rigidly: p -> R p + t (R a rotation)."""
        R = np.asarray(R, dtype=float)
        t = np.asarray(t, dtype=float)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
            raise ValueError("transformed() needs a 3 x 3 rotation matrix")
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError("transformed() needs a finite translation (3,)")
        return Contour(self.points @ R.T + t, self.closed, self.normals @ R.T, self.spacing)

    def placed(self, origin: Sequence[float] = (0.0, 0.0, 0.0), yaw: float = 0.0) -> Contour:
        """The contour rotated by yaw [rad] about z, then translated to origin [m]."""
        c, s = math.cos(yaw), math.sin(yaw)
        return self.transformed(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), origin)


@dataclass(frozen=True)
class TouchObject:
    """A raised ridge along a contour (its crest), with its contact properties.

    ``ridge_height`` and ``ridge_width`` shape the height field for rendering; the features use
    the crest only. ``compliance`` in [0, 1): 0 rigid; a compliant crest sinks under the gel (see
    the module docstring). ``texture_amplitude`` [m] adds a periodic height variation along the
    crest, ``a sin(2 pi arc / texture_period)`` along the normal (zipper teeth, stitches).
    """

    name: str
    contour: Contour
    ridge_height: float = 0.003
    ridge_width: float = 0.002
    compliance: float = 0.0
    texture_amplitude: float = 0.0
    texture_period: float = 0.003

    def __post_init__(self) -> None:
        if not isinstance(self.contour, Contour):
            raise ValueError("TouchObject.contour must be a Contour")
        for name in ("ridge_height", "ridge_width", "texture_period"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"TouchObject.{name} must be positive, got {value}")
        if not (math.isfinite(self.texture_amplitude) and self.texture_amplitude >= 0.0):
            raise ValueError(f"TouchObject.texture_amplitude must be >= 0, got {self.texture_amplitude}")
        if not (0.0 <= self.compliance < 1.0):
            raise ValueError(f"TouchObject.compliance must be in [0, 1), got {self.compliance}")

    def crest_offset(self, arc: float | np.ndarray) -> float | np.ndarray:
        """Height of the texture above the nominal crest at arc [m], along the normal."""
        a = np.asarray(arc, dtype=float)
        h = self.texture_amplitude * np.sin(2.0 * np.pi * a / self.texture_period)
        return float(h) if a.ndim == 0 else h

    def crest_points(self) -> np.ndarray:
        """The crest's polyline (N, 3) in B, texture included."""
        c = self.contour
        return c.points + np.asarray(self.crest_offset(c.arc_lengths))[:, None] * c.normals


def _nan3() -> np.ndarray:
    return np.full(3, np.nan)


def _wrap_angle(a: float) -> float:
    """An angle in (-pi, pi]."""
    a = (a + math.pi) % (2.0 * math.pi) - math.pi
    return math.pi if a <= -math.pi + 1e-15 else a


@dataclass(frozen=True, eq=False)
class CornerReading:
    """A corner of the crest in the field of view, as the tactile image shows it.

    ``uv_px`` the vertex (u, v) [px] and ``depth_m`` its depth Z as seen [m]; ``turn_rad`` the
    contour's change of direction there, from the incoming to the outgoing edge, measured like beta
    (from +u toward +v, so a left turn of a counter-clockwise contour is negative), in (-pi, pi];
    ``heading_rad`` the outgoing edge's direction away from the vertex in (-pi, pi], 0 when the
    sensor's x axis points along it (what is left to turn). Which edge is outgoing is what the image
    alone tells: the one pointing more along +u, ahead (docs/design.md, "Curves and corners").
    """

    uv_px: np.ndarray
    depth_m: float
    turn_rad: float
    heading_rad: float

    def as_array(self) -> np.ndarray:
        """(u [px], v [px], Z [m], turn [rad], heading [rad]): ContourMeasurement's ``corner``."""
        return np.array([self.uv_px[0], self.uv_px[1], self.depth_m, self.turn_rad, self.heading_rad])


@dataclass(frozen=True, eq=False)
class TouchReading:
    """Ground truth of one touch: the tactile points and features, or NaNs when not in contact.

    ``contact_point`` is the gel centre in B: the camera origin plus delta (z_rest without
    contact) along the optical axis. ``corner``: the crest's corner in view (see
    :class:`CornerReading`), None without one. ``arc`` is the arc length of the contour point nearest to it
    (near the previous reading's arc when one was given, see :meth:`TouchWorld.sense`; NaN when
    the contour is farther than the gel's half-diagonal), ``path_error`` that distance.
    """

    contact: bool
    s1: np.ndarray = field(default_factory=_nan3)
    s2: np.ndarray = field(default_factory=_nan3)
    xi: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))
    arc: float = math.nan
    contact_point: np.ndarray = field(default_factory=_nan3)
    path_error: float = math.nan
    # The corner in view, if any; ``extrapolated``: a column crosses no crest (a corner between
    # the columns) and its point lies on the other point's edge extended past the vertex (on the
    # outgoing edge's line when neither column crosses one; then a row may lie outside the image).
    corner: CornerReading | None = None
    extrapolated: bool = False


def scalar_contour_features(s1: np.ndarray, s2: np.ndarray, f: float, cx: float, cy: float) -> np.ndarray:
    """Scalar port of ``TactileModel.contour_features`` (E), 10x faster than a CasADi call: for
    the simulator's nodes, which evaluate it at every reading (the touch world, the simulated
    features). Tested against the model (tests/test_touch_world.py); keep the two in step.
    """
    if s1[0] > s2[0]:
        s1, s2 = s2, s1
    X1 = (s1[0] - cx) * s1[2] / f
    Y1 = (s1[1] - cy) * s1[2] / f
    X2 = (s2[0] - cx) * s2[2] / f
    Y2 = (s2[1] - cy) * s2[2] / f
    dX, dY = X2 - X1, Y2 - Y1
    beta = math.atan2(dY, dX)
    if beta > math.pi / 2:
        beta -= math.pi
    elif beta <= -math.pi / 2:
        beta += math.pi
    r = -math.sin(beta) * X1 + math.cos(beta) * Y1
    alpha = math.atan2(s2[2] - s1[2], math.hypot(dX, dY))
    return np.array([r, beta, alpha, 0.5 * (s1[2] + s2[2])])


class TouchWorld:
    """An object to touch and the sensor's tactile model: ``sense(T_BC) -> TouchReading``."""

    def __init__(self, obj: TouchObject, model: TactileModel) -> None:
        self.obj = obj
        self.model = model
        self.contour = obj.contour
        k = model.intrinsics
        self._f, self._cx, self._cy = k.f, k.cx, k.cy
        self._height = float(k.height)
        self._z_rest = k.z_rest
        self._columns = tuple(float(u) for u in k.columns)
        self._slopes = tuple((u - k.cx) / k.f for u in self._columns)  # X / Z on each column
        self._columns_arr = np.array(self._columns)
        self._slopes_arr = np.array(self._slopes)[:, None, None]
        self._crest = obj.crest_points()
        self._index = _SegmentIndex(self._crest, self.contour.closed, pad=0.0)
        self._chunk_points = self._crest[self._index.rows]  # (chunks, K + 1, 3)
        # The sensing volume: crossings have 0 < Z < z_rest, |X| = |k| Z_eff, v inside the image;
        # the sphere around its box's centre bounds it.
        half_x = max(abs(s) for s in self._slopes) * k.z_rest
        half_y = max(k.cy, k.height - k.cy) * k.z_rest / k.f
        self._zc = 0.5 * k.z_rest
        self._sense_radius = math.sqrt(half_x**2 + half_y**2 + self._zc**2) + 2.0 * self.contour.spacing
        gel_half_x = max(k.cx, k.width - k.cx) * k.z_rest / k.f
        self._footprint = math.hypot(gel_half_x, half_y)  # the gel's half-diagonal at rest [m]
        self._width = float(k.width)
        self._corner_ids = self._corner_vertices()

    def _corner_vertices(self) -> np.ndarray:
        """Indices of the crest's vertices where its direction turns by more than
        ``CORNER_MIN_TURN_RAD`` (an open contour's ends are none)."""
        P = self._crest
        n = len(P)
        if n < 3:
            return np.empty(0, dtype=int)
        idx = np.arange(n) if self.contour.closed else np.arange(1, n - 1)
        d_in = _unit_rows(P[idx] - P[(idx - 1) % n])
        d_out = _unit_rows(P[(idx + 1) % n] - P[idx])
        cos_turn = np.clip(np.einsum("ij,ij->i", d_in, d_out), -1.0, 1.0)
        return idx[np.arccos(cos_turn) > CORNER_MIN_TURN_RAD]

    def corner_in_view(self, T_BC: np.ndarray) -> CornerReading | None:
        """The crest's corner in the image nearest its centre, pressing into the gel; None if none."""
        R, t = self._pose(T_BC)
        found = self._corner(R, t)
        return None if found is None else found[0]

    def _seen_depth(self, Z: float) -> float:
        c = self.obj.compliance
        return self._z_rest - (self._z_rest - Z) * (1.0 - c) if (c > 0.0 and Z < self._z_rest) else Z

    def _corner(self, R: np.ndarray, t: np.ndarray) -> tuple[CornerReading, np.ndarray, np.ndarray] | None:
        """The corner in view (nearest the image centre) with, in C, its vertex and the unit
        directions of its incoming and outgoing edges away from it (3, 3): None without one."""
        ids = self._corner_ids
        if ids.size == 0:
            return None
        centre = t + R[:, 2] * self._zc
        near = ids[np.linalg.norm(self._crest[ids] - centre, axis=1) <= self._sense_radius]
        best: tuple[float, int, float, float, float] | None = None
        for i in near:
            V = (self._crest[i] - t) @ R
            Z = self._seen_depth(float(V[2]))
            if not (0.0 < Z < self._z_rest and V[2] > 0.0):
                continue
            u = self._f * V[0] / Z + self._cx
            v = self._f * V[1] / Z + self._cy
            if not (0.0 <= u < self._width and 0.0 <= v < self._height):
                continue
            dist = math.hypot(u - self._cx, v - self._cy)
            if best is None or dist < best[0]:
                best = (dist, int(i), u, v, Z)
        if best is None:
            return None
        _, i, u, v, Z = best
        n = len(self._crest)
        V = (self._crest[i] - t) @ R
        rays = [(self._crest[(i + step) % n] - t) @ R - V for step in (-1, 1)]
        rays = [r / np.linalg.norm(r) for r in rays]
        angles = [math.atan2(r[1], r[0]) for r in rays]
        # The outgoing edge is the one pointing more along +u (ahead), as the image tells.
        k_out = 1 if math.cos(angles[1]) >= math.cos(angles[0]) else 0
        heading_out = angles[k_out]
        heading_in = _wrap_angle(angles[1 - k_out] + math.pi)  # the direction of travel into the vertex
        corner = CornerReading(np.array([u, v]), Z, _wrap_angle(heading_out - heading_in), heading_out)
        return corner, V, np.stack([rays[1 - k_out], rays[k_out]])

    def _edge_of(self, s: np.ndarray, V: np.ndarray, rays: np.ndarray) -> np.ndarray | None:
        """The edge (a ray from the vertex V, in C) tactile point s lies on: the one pointing most
        toward it."""
        X = np.array([(s[0] - self._cx) * s[2] / self._f, (s[1] - self._cy) * s[2] / self._f, s[2]])
        w = X[:2] - V[:2]
        if np.linalg.norm(w) < 1e-9:
            return None
        return rays[int(np.argmax(rays[:, :2] @ w))]

    def _edge_point(self, column: int, V: np.ndarray, d: np.ndarray | None) -> np.ndarray | None:
        """Where the line through the vertex V along edge d (in C) crosses a column's plane: what
        the column would cross had the contour gone on straight. Its row may lie outside the image
        (a steep edge during a turn in place); within five image heights of the centre."""
        if d is None:
            return None
        k = self._slopes[column]
        denom = d[0] - k * d[2]
        if abs(denom) < 1e-9:
            return None
        q = V + (-(V[0] - k * V[2]) / denom) * d
        Z = self._seen_depth(float(q[2]))
        if not (q[2] > 0.0 and Z > 0.0):
            return None
        v = self._f * q[1] / Z + self._cy
        if abs(v - self._cy) > 5.0 * self._height:
            return None
        return np.array([self._columns[column], v, Z])

    # --- sensing ---------------------------------------------------------------------------------

    def column_crossings(self, T_BC: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All crossings (M_i, 3) of the pressing crest with each column, as tactile points s."""
        R, t = self._pose(T_BC)
        return self._crossings(R, t)

    def _pose(self, T_BC: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        T = np.asarray(T_BC, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_BC must be a finite 4 x 4 homogeneous transform, got shape {T.shape}")
        return T[:3, :3], T[:3, 3]

    def _crossings(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        centre = t + R[:, 2] * self._zc
        sel = self._index.chunks_near(centre, self._sense_radius)
        if sel.size == 0:
            return np.empty((0, 3)), np.empty((0, 3))
        # Crest points in C, and the crest's depth as seen (sunk if compliant).
        Pc = (self._chunk_points[sel] - t) @ R
        zr = self._z_rest
        c = self.obj.compliance
        Zg = Pc[..., 2]
        Zs = np.where(Zg < zr, zr - (zr - Zg) * (1.0 - c), Zg) if c > 0.0 else Zg
        # Signed distance (scaled) to each column's plane X = k Z_seen; crossings where it changes sign.
        G = Pc[None, ..., 0] - self._slopes_arr * Zs[None]
        pos = G > 0.0
        col, i, j = np.nonzero((pos[..., :-1] != pos[..., 1:]) & self._index.valid[sel])
        # A crossing or two per column: the interpolation in Python floats (numpy's calls on a
        # handful of values cost more than the arithmetic), the same operations as on arrays.
        g0s, g1s = G[col, i, j].tolist(), G[col, i, j + 1].tolist()
        As, Bs = Pc[i, j].tolist(), Pc[i, j + 1].tolist()
        if c > 0.0:
            zsa, zsb = Zs[i, j].tolist(), Zs[i, j + 1].tolist()
        else:
            zsa, zsb = [a[2] for a in As], [b[2] for b in Bs]
        f, cy, height = self._f, self._cy, self._height
        found: tuple[list[list[float]], list[list[float]]] = ([], [])
        for k, column in enumerate(col.tolist()):
            g0 = g0s[k]
            a = g0 / (g0 - g1s[k])
            A, B = As[k], Bs[k]
            Y = A[1] + a * (B[1] - A[1])
            Zgeo = A[2] + a * (B[2] - A[2])
            Z = zsa[k] + a * (zsb[k] - zsa[k])
            v = f * Y / (Z if Z > 0.0 else 1.0) + cy
            if Z > 0.0 and Zgeo > 0.0 and Z < zr and 0.0 <= v < height:
                found[column != 0].append([self._columns[column], v, Z])
        return np.array(found[0]).reshape(-1, 3), np.array(found[1]).reshape(-1, 3)

    def sense(
        self, T_BC: np.ndarray, previous: TouchReading | None = None, max_step_m: float = MAX_STEP_M
    ) -> TouchReading:
        """Ground-truth touch for the sensor camera pose T_BC (C to B, 4 x 4).

        Tie-break when a column crosses the pressing crest more than once (near a corner, on a
        tight curve): the crossing whose v is nearest the previous reading's v on that column,
        when a previous reading in contact is given, else the one nearest the image centre row.

        Corners: the reading carries the crest's corner in view (``corner``, see
        :class:`CornerReading`); with one in view, a column that crosses no crest gets the other
        point's edge extended past the vertex, and when neither column crosses one, both get the
        outgoing edge's line (``extrapolated``; docs/design.md, "Curves and corners").

        The reading's arc follows the contour continuously: given a previous reading with a finite
        arc, the nearest contour point is sought only within ``max_step_m`` (the farthest the gel
        centre moves between two readings [m]) plus ``ARC_MARGIN_M`` of that arc, so that at a
        self-crossing it stays on the branch being followed. Without one, or when that window's
        nearest point is off the gel (the sensor jumped, or followed another branch than the
        previous arc's), anywhere on the contour. A caller that knows where a run starts may pass
        ``TouchReading(False, arc=start_arc)`` as the first previous reading, which settles a start
        on a crossing.
        """
        if not (math.isfinite(max_step_m) and max_step_m >= 0.0):
            raise ValueError(f"max_step_m must be a length >= 0 [m], got {max_step_m}")
        R, t = self._pose(T_BC)
        c1, c2 = self._crossings(R, t)
        axis = R[:, 2]
        found = self._corner(R, t)
        corner = None if found is None else found[0]
        prev_ok = previous is not None and previous.contact
        s1 = s2 = None
        if len(c1):
            s1 = self._pick(c1, previous.s1[1] if prev_ok else self._cy)  # type: ignore[union-attr]
        if len(c2):
            s2 = self._pick(c2, previous.s2[1] if prev_ok else self._cy)  # type: ignore[union-attr]
        extrapolated = False
        if found is not None and (s1 is None or s2 is None):
            # A corner in view and a column that crosses no crest: it gets the other point's edge
            # extended past the vertex, or, when neither column crosses one (the middle of a sharp
            # turn in place), both get the outgoing edge's line (docs/design.md, "Curves and corners").
            _, V, rays = found
            if s1 is None and s2 is None:
                s1, s2 = self._edge_point(0, V, rays[1]), self._edge_point(1, V, rays[1])
            elif s1 is None:
                s1 = self._edge_point(0, V, self._edge_of(s2, V, rays))  # type: ignore[arg-type]
            else:
                s2 = self._edge_point(1, V, self._edge_of(s1, V, rays))
            extrapolated = s1 is not None and s2 is not None
        if s1 is not None and s2 is not None:
            xi = scalar_contour_features(s1, s2, self._f, self._cx, self._cy)
            contact_point = t + axis * xi[3]
            contact = True
        else:
            s1 = s2 = _nan3()
            xi = np.full(4, np.nan)
            contact_point = t + axis * self._z_rest
            contact = False
        dist = math.inf
        if previous is not None and math.isfinite(previous.arc):
            arc, dist, _ = self.contour.nearest_within(contact_point, previous.arc, max_step_m + ARC_MARGIN_M)
        if dist > self._footprint:  # no previous arc, or the window lost the contour: look anywhere
            arc, dist, _ = self.contour.nearest(contact_point)
        if dist > self._footprint:
            arc = math.nan
        return TouchReading(contact, s1, s2, xi, float(arc), contact_point, float(dist), corner, extrapolated)

    @staticmethod
    def _pick(candidates: np.ndarray, v_ref: float) -> np.ndarray:
        if len(candidates) == 1:
            return candidates[0]
        return candidates[int(np.argmin(np.abs(candidates[:, 1] - v_ref)))]

    def progress(self, arc_prev: float, arc_new: float) -> float:
        """Signed arc advance [m] along the object's contour (wraps on a closed contour)."""
        return self.contour.progress(arc_prev, arc_new)

    # --- inverse: a pose for given features ------------------------------------------------------

    def sensor_pose_for_features(self, arc: float, xi: np.ndarray, refine: bool = True) -> np.ndarray:
        """Sensor camera pose T_BC (4 x 4) above contour point arc that sees features xi.

        The nominal frame is x = tangent, z = -normal, y = z cross x; the pose is the one for which
        a straight contour through the crest point at arc, with that frame's tangent, has exactly
        features xi (r: lateral offset, beta: yaw, alpha: pitch, delta: depth; no roll about the
        contour, which the features cannot see). With ``refine``, the requested features are then
        corrected a few times by what :meth:`sense` reports, so that curves and texture match too.
        """
        xi = np.asarray(xi, dtype=float)
        if xi.shape != (4,) or not np.all(np.isfinite(xi)):
            raise ValueError(f"xi must be 4 finite numbers (r, beta, alpha, delta), got {xi}")
        if not (abs(xi[1]) < math.pi / 2 and abs(xi[2]) < math.pi / 2 and xi[3] > 0.0):
            raise ValueError(f"xi needs |beta|, |alpha| < pi/2 and delta > 0, got {xi}")
        if not math.isfinite(arc):
            raise ValueError(f"arc must be finite, got {arc}")
        T = self._pose_for_straight(arc, xi)
        if not refine:
            return T
        best, best_err = T, math.inf
        scale = np.array([1e-3, 1.0, 1.0, 1e-3])  # metres against radians
        command = xi.copy()
        previous: TouchReading | None = None
        for _ in range(12):
            reading = self.sense(T, previous)
            if not reading.contact:
                break
            err = xi - reading.xi
            err[1] = (err[1] + math.pi / 2) % math.pi - math.pi / 2
            size = float(np.max(np.abs(err) / scale))
            if size < best_err:
                best, best_err = T, size
            if size < 1e-10:
                break
            command = command + err
            if not (abs(command[1]) < math.pi / 2 and abs(command[2]) < math.pi / 2 and command[3] > 0.0):
                break
            previous = reading
            T = self._pose_for_straight(arc, command)
        return best

    def _pose_for_straight(self, arc: float, xi: np.ndarray) -> np.ndarray:
        s1, s2 = self.model.points_on_columns(xi)
        k = self.model.intrinsics
        X = [np.array([(s[0] - k.cx) * s[2] / k.f, (s[1] - k.cy) * s[2] / k.f, s[2]]) for s in (s1, s2)]
        c = self.obj.compliance
        for Xi in X:  # undo the crest's sinking: where the rigid crest must be to be seen at Z
            if Xi[2] < k.z_rest:
                Xi[2] = k.z_rest - (k.z_rest - Xi[2]) / (1.0 - c)
        d = X[1] - X[0]
        d /= np.linalg.norm(d)
        mid = 0.5 * (X[0] + X[1])
        w = np.array([0.0, 0.0, 1.0]) - d[2] * d
        w_norm = np.linalg.norm(w)
        if w_norm < 1e-9:
            raise ValueError("features give a contour along the optical axis")
        w /= w_norm
        # Q (C to the nominal frame) maps the line's direction d to x and the optical axis' part
        # orthogonal to it, w, to z: the camera then has no roll about the contour.
        B = np.column_stack([d, w, np.cross(d, w)])
        A = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # columns e_x, e_z, -e_y
        R_BC = self.contour.frame_at(arc) @ A @ B.T
        p0 = self.contour.point_at(arc) + self.obj.crest_offset(arc) * self.contour.normal_at(arc)
        T = np.eye(4)
        T[:3, :3] = R_BC
        T[:3, 3] = p0 - R_BC @ mid
        return T


# --- contour builders ------------------------------------------------------------------------------
# Each returns a Contour in the object's own frame: it starts at the origin heading along +x, on a
# surface whose normal is +z there (closed loops run counter-clockwise seen from above). A scenario
# places it in B with Contour.placed().


def _resampled(P: np.ndarray, N: np.ndarray, closed: bool, spacing: float) -> Contour:
    """A Contour from a densely sampled smooth curve, resampled uniformly in arc length."""
    ext_P = np.vstack([P, P[:1]]) if closed else P
    ext_N = np.vstack([N, N[:1]]) if closed else N
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ext_P, axis=0), axis=1))])
    n = max(2, math.ceil(cum[-1] / spacing))
    s = np.linspace(0.0, cum[-1], n + 1)
    if closed:
        s = s[:-1]
    newP = np.column_stack([np.interp(s, cum, ext_P[:, i]) for i in range(3)])
    newN = np.column_stack([np.interp(s, cum, ext_N[:, i]) for i in range(3)])
    return Contour(newP, closed, newN, spacing)


def _heading_path(pieces: Sequence[tuple[float, float]], step: float) -> tuple[np.ndarray, np.ndarray]:
    """Planar path of (length, curvature) pieces from the origin heading +x: points (N, 3), headings."""
    pts = [np.zeros(2)]
    heads = [0.0]
    x, y, th = 0.0, 0.0, 0.0
    for length, kappa in pieces:
        n = max(1, math.ceil(length / step))
        s = np.arange(1, n + 1) * (length / n)
        if abs(kappa) < 1e-12:
            px, py, ph = x + s * math.cos(th), y + s * math.sin(th), np.full(n, th)
        else:
            ph = th + kappa * s
            px = x + (np.sin(ph) - math.sin(th)) / kappa
            py = y - (np.cos(ph) - math.cos(th)) / kappa
        pts.append(np.column_stack([px, py]))
        heads.append(ph)
        x, y, th = float(px[-1]), float(py[-1]), float(ph[-1])
    xy = np.vstack(pts)
    return np.column_stack([xy, np.zeros(len(xy))]), np.concatenate([np.atleast_1d(h) for h in heads])


def _tilted_normals(P: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    """Normals of an open curve, tilted from the vertical by tilt [rad] toward the right of travel."""
    T = _unit_rows(np.gradient(P, axis=0))
    up = np.array([0.0, 0.0, 1.0])
    U = _unit_rows(up - (T @ up)[:, None] * T)
    side = _unit_rows(np.cross(T, U))  # right of travel, seen from above
    tilt = np.asarray(tilt, dtype=float).reshape(-1, 1)
    return np.cos(tilt) * U + np.sin(tilt) * side


def _start_along_x(P: np.ndarray, N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The curve turned about z so that it starts heading along +x (seen from above)."""
    d = P[min(len(P) - 1, 5)] - P[0]
    a = -math.atan2(d[1], d[0])
    R = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return (P - P[0]) @ R.T, N @ R.T


def _positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be positive, got {value}")


def straight_edge(length: float = 0.15, spacing: float = DEFAULT_SPACING) -> Contour:
    """A straight edge along +x on a flat surface (the paper's simulation test)."""
    _positive("length", length)
    return Contour([[0.0, 0.0, 0.0], [length, 0.0, 0.0]], spacing=spacing)


def s_shape(
    lead: float = 0.03,
    radius: float = 0.03,
    sweep: float = 0.75 * math.pi,
    tail: float = 0.02,
    spacing: float = DEFAULT_SPACING,
) -> Contour:
    """The printed S: a straight lead-in, an arc to the left, an opposite arc, a straight tail.

    Defaults: 3 cm lead, two 135-degree arcs of 3 cm radius, 2 cm tail: about 19 cm.
    """
    _positive("radius", radius)
    _positive("sweep", sweep)
    if lead < 0.0 or tail < 0.0:
        raise ValueError("s_shape lead and tail must be >= 0")
    pieces = [(lead, 0.0), (radius * sweep, 1.0 / radius), (radius * sweep, -1.0 / radius), (tail, 0.0)]
    P, _ = _heading_path([p for p in pieces if p[0] > 0.0], step=spacing / 4)
    return _resampled(P, np.tile([0.0, 0.0, 1.0], (len(P), 1)), False, spacing)


def polyline(
    points: np.ndarray | Sequence[Sequence[float]],
    closed: bool = False,
    normals: np.ndarray | Sequence[Sequence[float]] | None = None,
    spacing: float = DEFAULT_SPACING,
) -> Contour:
    """A contour through given points (N, 2) on a flat surface or (N, 3), corners kept sharp."""
    P = np.array(points, dtype=float)
    if P.ndim == 2 and P.shape[1] == 2:
        P = np.column_stack([P, np.zeros(len(P))])
    return Contour(P, closed, normals, spacing)


def hexagon(side: float = 0.03, spacing: float = DEFAULT_SPACING) -> Contour:
    """A closed regular hexagon with sharp corners, starting mid-edge (a 3 cm side: 18 cm round)."""
    _positive("side", side)
    pts = [np.zeros(2), np.array([side / 2, 0.0])]
    for k in range(1, 6):
        a = k * math.pi / 3
        pts.append(pts[-1] + side * np.array([math.cos(a), math.sin(a)]))
    return polyline(np.array(pts), closed=True, spacing=spacing)


def circle(radius: float = 0.03, spacing: float = DEFAULT_SPACING) -> Contour:
    """A closed circle on a flat surface, counter-clockwise, centre at (0, radius)."""
    _positive("radius", radius)
    n = max(16, math.ceil(2 * math.pi * radius / spacing))
    a = np.arange(n) * (2 * math.pi / n)
    P = np.column_stack([radius * np.sin(a), radius * (1 - np.cos(a)), np.zeros(n)])
    return Contour(P, closed=True, spacing=spacing)


def plate(
    radius: float = 0.10,
    sweep: float = 2 * math.pi / 3,
    rim_tilt: float = 0.17,
    spacing: float = DEFAULT_SPACING,
) -> Contour:
    """A plate's rim: a circular crest (part of it, or closed when sweep >= 2 pi).

    The rim's normal tilts outward from the vertical by rim_tilt [rad]. Defaults: a 10 cm radius,
    120 degrees (21 cm of rim).
    """
    _positive("radius", radius)
    _positive("sweep", sweep)
    closed = sweep >= 2 * math.pi - 1e-9
    total = 2 * math.pi if closed else sweep
    n = max(16, math.ceil(total * radius / spacing))
    a = np.arange(n) * (total / n) if closed else np.linspace(0.0, total, n + 1)
    P = np.column_stack([radius * np.sin(a), radius * (1 - np.cos(a)), np.zeros(len(a))])
    outward = np.column_stack([np.sin(a), -np.cos(a), np.zeros(len(a))])
    N = math.cos(rim_tilt) * np.array([0.0, 0.0, 1.0]) + math.sin(rim_tilt) * outward
    return Contour(P, closed, N, spacing)


def shoe_last(
    length: float = 0.14,
    width: float = 0.015,
    toe_spring: float = 0.015,
    tilt_start: float = 0.35,
    tilt_end: float = 0.8,
    spacing: float = DEFAULT_SPACING,
) -> Contour:
    """The edge of a shoe last's sole (sole up): a 3D curve whose height and normal change.

    In plan it bows outward by width (asymmetrically, like a last's outline); its height dips by
    toe_spring in the middle (the rocker of the sole); the edge's normal tilts outward from the
    vertical from tilt_start to tilt_end [rad] along the way (about 15 cm of edge).
    """
    for name, value in (("length", length), ("width", width), ("toe_spring", toe_spring)):
        _positive(name, value)
    u = np.linspace(0.0, 1.0, 4000)
    bow = np.sin(np.pi * u) * (0.8 + 0.5 * u)  # fuller toward the toe, like a last's outline
    y = -width * bow / bow.max()  # bows to the right of travel: the outward side
    z = toe_spring * ((2 * u - 1) ** 2 - 1)
    P = np.column_stack([length * u, y, z])
    tilt = tilt_start + (tilt_end - tilt_start) * 0.5 * (1 - np.cos(np.pi * u))
    return _resampled(*_start_along_x(P, _tilted_normals(P, tilt)), False, spacing)


def banana(
    length: float = 0.18,
    curvature_start: float = 4.0,
    curvature_end: float = 10.0,
    height: float = 0.02,
    roll: float = 0.3,
    spacing: float = DEFAULT_SPACING,
) -> Contour:
    """A banana's ridge: a curve bent in plan and in height, asymmetric.

    Its plan curvature grows from curvature_start to curvature_end [1/m] (turning left), it rises
    by height to a peak before its middle, and its normal rolls toward the outside of the bend by
    up to roll [rad] (about 19 cm of ridge).
    """
    for name, value in (("length", length), ("height", height)):
        _positive(name, value)
    s = np.linspace(0.0, length, 4000)
    u = s / length
    heading = curvature_start * s + (curvature_end - curvature_start) * s**2 / (2 * length)
    ds = s[1] - s[0]
    x = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(heading[1:]) + np.cos(heading[:-1])) * ds)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(heading[1:]) + np.sin(heading[:-1])) * ds)])
    hump = np.sin(np.pi * u) * (1.3 - 0.6 * u)  # peaks before the middle
    P = np.column_stack([x, y, height * hump / hump.max()])
    return _resampled(P, _tilted_normals(P, roll * np.sin(np.pi * u)), False, spacing)


def zipper(
    length: float = 0.08, bow: float = 0.002, rise: float = 0.004, spacing: float = DEFAULT_SPACING
) -> Contour:
    """A boot zipper: nearly straight (bows sideways by bow, rises by rise over its length)."""
    _positive("length", length)
    u = np.linspace(0.0, 1.0, 2000)
    P = np.column_stack([length * u, bow * np.sin(np.pi * u), rise * u**2])
    return _resampled(*_start_along_x(P, _tilted_normals(P, np.zeros(len(u)))), False, spacing)


def seam(
    length: float = 0.10,
    radius: float = 0.20,
    height: float = 0.008,
    tilt: float = 0.2,
    spacing: float = DEFAULT_SPACING,
) -> Contour:
    """A shoe seam: gently curved in plan (radius) and in height (a hump of height), on a surface
    tilted sideways by tilt [rad]."""
    for name, value in (("length", length), ("radius", radius)):
        _positive(name, value)
    s = np.linspace(0.0, length, 3000)
    a = s / radius
    P = np.column_stack([radius * np.sin(a), radius * (1 - np.cos(a)), height * np.sin(np.pi * s / length)])
    return _resampled(P, _tilted_normals(P, np.full(len(s), tilt)), False, spacing)
