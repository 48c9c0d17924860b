"""The simulated sensor's images: the touch world's object as a GelSight Mini sees it.

:class:`WorldRenderer` joins the two geometry models of the simulation: the touch world's crest
(:mod:`shared.sim.touch_world`, what the ground-truth features come from) and the tactile image
renderer (:mod:`shared.perception.render`, what a segmenter sees). For a sensor camera pose T_BC:

1. **Crest in view.** The object's crest polyline (texture included) is culled to the sensing
   volume: chunks of consecutive points whose bounding sphere meets the volume's, then the points
   whose ridge can reach the image (laterally within the rays plus the ridge's half-width, no
   deeper than the gel's rest depth plus :data:`BEYOND_REST_M`). The kept runs of consecutive
   points, one point beyond each end, are the *pieces* (a closed contour or a tight curve may
   enter the view twice), in the camera frame C, with the compliance applied as the touch world
   applies it: a crest point deeper than z_rest is seen at ``z_rest - (z_rest - Z)(1 - c)``.
2. **Surface.** The pieces with the object's ridge profile (``RidgeProfile(ridge_height,
   ridge_width)``, rounded) give the object's depth per pixel, the surface
   :func:`~shared.perception.render.ridge_depth_map` defines (:func:`crest_depth_map`: the same
   numbers, found faster, see there).
3. **Image.** :meth:`TactileRenderer.render` turns the depth map into the gel's deformation, the
   shaded RGB and the camera noise.
4. **Ground truth.** The renderer's ground truth is that of one target crest; here it is taken
   over all the pieces with the touch world's rule: s1, s2 are the crossings of the pressing crest
   with the two image columns (the one nearest the centre row when a column crosses it more than
   once), Z read from the rendered gel depth, as the renderer reads it, and xi = E(s1, s2). It
   agrees with ``TouchWorld.sense`` at the same pose (v exactly; Z within the pixel sampling of
   a sharp crest, a few micrometres).
"""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np

from shared.perception.render import RidgeProfile, TactileFrame, TactileRenderer, bilinear
from shared.sim.touch_world import TouchWorld
from shared.tactile_model import SensorIntrinsics

__all__ = ["BEYOND_REST_M", "WorldRenderer", "crest_depth_map"]

# [m] crest points this far beyond the gel's rest depth are still kept: the gel's bulge next to a
# contact (a few tenths of a millimetre) may touch them.
BEYOND_REST_M = 0.5e-3
_CHUNK = 64  # crest points per bounding sphere of the coarse cull
_WALK_STEPS = 4  # moves along the polyline from the distance transform's guess to the nearest segment
_NEIGHBOURS = 2  # [cells] around a cell whose segments are candidates too (the chamfer errs by ~1 cell)
# A polyline turning by more than this at a vertex has its neighbour across it checked too: near
# the bisector of a smaller turn the two segments' distances differ by under 2 % of a cell.
_BEND_RAD = math.radians(1.0)
_SHIFT = 4  # fractional bits of the segment end points cv2.line draws


# --- the surface ------------------------------------------------------------------------------------


def _check_piece(points: np.ndarray) -> np.ndarray:
    crest = np.asarray(points, dtype=np.float64)
    if crest.ndim != 2 or crest.shape[1] != 3 or len(crest) < 2:
        raise ValueError(f"a crest piece must be an (N >= 2, 3) array of points in C, got {crest.shape}")
    if not np.all(np.isfinite(crest)) or np.any(crest[:, 2] <= 0.0):
        raise ValueError("crest points must be finite with Z > 0 (in front of the camera)")
    return crest


def _segment_distance(
    X: np.ndarray, Y: np.ndarray, A: np.ndarray, D: np.ndarray, inv_len2: np.ndarray, seg: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lateral distance, position t along the segment, signed area) of the points (X, Y) to the
    segments ``seg`` (one per point) in the camera's x-y plane; t unclipped. ``A``, ``D``: the
    segments' starts and vectors by coordinate (3, n), contiguous rows (cheap gathers)."""
    px = X - A[0][seg]
    py = Y - A[1][seg]
    dx, dy = D[0][seg], D[1][seg]
    t = (px * dx + py * dy) * inv_len2[seg]
    tc = np.minimum(np.maximum(t, 0.0), 1.0)  # np.clip's wrapper costs more than the work here
    ex, ey = px - tc * dx, py - tc * dy
    return np.sqrt(ex * ex + ey * ey), t, dx * py - dy * px


def _nearest_by_walk(
    X: np.ndarray,
    Y: np.ndarray,
    A: np.ndarray,
    D: np.ndarray,
    inv_len2: np.ndarray,
    seg: np.ndarray,
    bent: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(segment, distance, t, signed area) of the nearest segment found from ``seg`` (a guess
    near it): rounds of moves to a closer segment, one step toward each point's foot, or across
    a bend at either end of its segment (``bent[s]``: between s and s + 1; inside a bend both
    feet may lie within their segments), until no point moves."""
    n_seg = A.shape[1]
    seg = seg.copy()
    dist, t, area = _segment_distance(X, Y, A, D, inv_len2, seg)

    def try_segments(which: np.ndarray, cand: np.ndarray) -> np.ndarray:
        d2, t2, area2 = _segment_distance(X[which], Y[which], A, D, inv_len2, cand)
        better = d2 < dist[which]
        w = which[better]
        seg[w], dist[w], t[w], area[w] = cand[better], d2[better], t2[better], area2[better]
        return w

    # Each round moves a point to a closer segment: one step toward its foot, or across a bend.
    active = np.arange(X.size)
    for _ in range(_WALK_STEPS):
        t_now = t[active]
        step = np.where(t_now < 0.0, -1, np.where(t_now > 1.0, 1, 0))
        cand = seg[active] + step
        ok = (step != 0) & (cand >= 0) & (cand < n_seg)
        moved = np.zeros(X.size, dtype=bool)
        if ok.any():
            moved[try_segments(active[ok], cand[ok])] = True
        for side in (1, -1):
            s_now = seg[active]
            across = bent[s_now] if side > 0 else (s_now > 0) & bent[np.maximum(s_now - 1, 0)]
            if across.any():
                moved[try_segments(active[across], s_now[across] + side)] = True
        active = np.flatnonzero(moved)
        if active.size == 0:
            break
    return seg, dist, t, area


def _piece_surface(
    crest: np.ndarray, profile: RidgeProfile, k: SensorIntrinsics, iterations: int, out: np.ndarray
) -> None:
    """The ridge of one crest piece, its depth min-ed into ``out`` (H, W) float32."""
    a = crest[:-1]
    D = np.diff(crest, axis=0)
    len2 = D[:, 0] ** 2 + D[:, 1] ** 2
    keep = len2 > 1e-18  # segments along the optical axis have no lateral extent (as in render.py)
    if not keep.any():
        return
    A, D, len2 = a[keep], D[keep], len2[keep]
    inv_len2 = 1.0 / len2
    n_seg = len(A)
    lateral = D[:, :2] / np.sqrt(len2)[:, None]
    bent = np.zeros(n_seg, dtype=bool)  # the polyline bends between segment s and s + 1
    bent[:-1] = np.einsum("ij,ij->i", lateral[:-1], lateral[1:]) < math.cos(_BEND_RAD)
    reach = 0.5 * profile.width * (1.0 + abs(profile.asymmetry))
    lo = float(crest[:, 2].min())
    hi = float(crest[:, 2].max()) + profile.height
    # A lateral grid of about a pixel at the nearest depth: the segments drawn in it, their
    # distance transform's labels give each cell a segment near its nearest one.
    cell = lo / k.f
    margin = 1.05 * reach + 4 * cell  # beyond the cells near the ridge (see ``near``)
    x0 = float(crest[:, 0].min()) - margin
    y0 = float(crest[:, 1].min()) - margin
    nx = math.ceil((float(crest[:, 0].max()) + margin - x0) / cell) + 1
    ny = math.ceil((float(crest[:, 1].max()) + margin - y0) / cell) + 1
    drawn = np.full((ny, nx), -1, np.int32)
    scale = (1 << _SHIFT) / cell
    ends = np.rint(np.stack([(A[:, 0] - x0) * scale, (A[:, 1] - y0) * scale], axis=1)).astype(np.int64)
    ends_b = np.rint(
        np.stack([(A[:, 0] + D[:, 0] - x0) * scale, (A[:, 1] + D[:, 1] - y0) * scale], axis=1)
    ).astype(np.int64)
    for i in range(n_seg):
        cv2.line(drawn, tuple(ends[i]), tuple(ends_b[i]), i, 1, cv2.LINE_8, _SHIFT)
    on_crest = drawn >= 0
    gap, labels = cv2.distanceTransformWithLabels(
        on_crest.view(np.uint8) ^ 1, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    segment_of_label = np.zeros(int(labels.max()) + 1, np.int64)
    segment_of_label[labels[on_crest]] = drawn[on_crest]
    guess = segment_of_label[labels]
    # Near a medial axis (inside a corner, between two arms) the guess may be the wrong arm: the
    # chamfer distance and the cell's size blur the boundary by about a cell. The segment of the
    # neighbouring cells farthest along the polyline from a cell's own is its second candidate
    # (none where the neighbours' segments are the cell's own or adjacent: the walk covers those).
    box = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * _NEIGHBOURS + 1, 2 * _NEIGHBOURS + 1))
    as_float = guess.astype(np.float32)  # exact: segment indices are far below 2^24
    highest = cv2.dilate(as_float, box, borderType=cv2.BORDER_REPLICATE).astype(np.int64)
    lowest = cv2.erode(as_float, box, borderType=cv2.BORDER_REPLICATE).astype(np.int64)
    other = np.where(highest - guess >= guess - lowest, highest, lowest)
    other[np.abs(other - guess) <= 2] = -1
    near = gap <= 1.03 * reach / cell + 2.0  # [cells] farther cells have no ridge (chamfer: 2 % long)

    # The pixels whose rays pass over the grid at a depth in the ridge's span.
    grid_x = np.array([x0, x0 + (nx - 1) * cell])
    grid_y = np.array([y0, y0 + (ny - 1) * cell])
    rays_x = np.concatenate([grid_x / lo, grid_x / hi])
    rays_y = np.concatenate([grid_y / lo, grid_y / hi])
    u0 = max(math.floor(rays_x.min() * k.f + k.cx) - 1, 0)
    u1 = min(math.ceil(rays_x.max() * k.f + k.cx) + 2, k.width)
    v0 = max(math.floor(rays_y.min() * k.f + k.cy) - 1, 0)
    v1 = min(math.ceil(rays_y.max() * k.f + k.cy) + 2, k.height)
    if u0 >= u1 or v0 >= v1:
        return
    shape = (v1 - v0, u1 - u0)
    # float32 from here, as ridge_depth_map: nanometres at these depths, half the memory traffic.
    rx = np.broadcast_to(((np.arange(u0, u1) - k.cx) / k.f).astype(np.float32), shape).ravel()
    ry = np.broadcast_to(((np.arange(v0, v1) - k.cy) / k.f).astype(np.float32)[:, None], shape).ravel()
    A32, D32 = (np.ascontiguousarray(v.T, np.float32) for v in (A, D))  # (3, n): rows gather fast
    inv32 = inv_len2.astype(np.float32)
    half = 0.5 * profile.width
    inv_left = np.float32(1.0 / (half * (1.0 + profile.asymmetry)))
    inv_right = np.float32(1.0 / (half * (1.0 - profile.asymmetry)))
    height = np.float32(profile.height)

    near_cells, guess_cells, other_cells = near.ravel(), guess.ravel(), other.ravel()
    lo32, hi32 = np.float32(lo), np.float32(hi)
    # Each ray's surface depth at its latest evaluation (inf: no ridge there) and the depth it
    # was evaluated at. A ray's next evaluation is at the depth found (its base where it missed
    # the ridge), clipped to the ridge's span; only the rays whose evaluation depth changed are
    # evaluated again (the others would give the same numbers: off the ridge, most rays stay
    # at its base).
    surface = np.full(rx.shape, np.inf, np.float32)
    z_eval = np.full(rx.shape, np.nan, np.float32)  # nothing evaluated yet
    z_next = np.full(rx.shape, min(max(k.z_rest, lo), hi), np.float32)
    for _ in range(iterations):
        todo = np.flatnonzero(z_next != z_eval)
        if todo.size == 0:
            break
        ze = z_next[todo]
        z_eval[todo] = ze
        X, Y = rx[todo] * ze, ry[todo] * ze
        # A ray's point off the grid lands on its border, which is no cell near the ridge.
        ci = np.clip(np.rint((X - x0) / cell), 0, nx - 1).astype(np.intp)
        cj = np.clip(np.rint((Y - y0) / cell), 0, ny - 1).astype(np.intp)
        cells = cj * nx + ci
        idx = np.flatnonzero(near_cells[cells])
        surface[todo] = np.inf
        cells = cells[idx]
        Xs, Ys = X[idx], Y[idx]
        # The walks from the second candidates ride along with the first ones (one call).
        alternative = other_cells[cells]
        second = np.flatnonzero(alternative >= 0)
        n = idx.size
        seg, dist, t, area = _nearest_by_walk(
            np.concatenate([Xs, Xs[second]]),
            np.concatenate([Ys, Ys[second]]),
            A32,
            D32,
            inv32,
            np.concatenate([guess_cells[cells], alternative[second]]),
            bent,
        )
        if second.size:
            better = dist[n:] < dist[second]
            b = second[better]
            seg[b], dist[b], t[b], area[b] = (x[n:][better] for x in (seg, dist, t, area))
        seg, dist, t, area = seg[:n], dist[:n], t[:n], area[:n]
        tc = np.clip(t, 0.0, 1.0)
        zc = A32[2][seg] + tc * D32[2][seg]
        # In image coordinates (v down), a positive cross product is the left of the direction.
        rho = dist * np.where(area >= 0.0, inv_left, inv_right)
        zi = zc + height * (1.0 - profile.shape_fn(rho))
        surface[todo[idx]] = np.where(rho < 1.0, zi, np.inf)
        # Where a ray misses the ridge, evaluate near the base next; clip to the ridge's span.
        z_next = np.clip(surface, lo32, hi32)  # inf -> hi
    box = out[v0:v1, u0:u1]
    np.minimum(box, surface.reshape(shape), out=box)


def crest_depth_map(
    pieces: list[np.ndarray], profile: RidgeProfile, intrinsics: SensorIntrinsics, iterations: int = 4
) -> np.ndarray:
    """The object's surface depth Z [m] per pixel, float32 (H, W), inf where no surface: the
    ridges of :func:`~shared.perception.render.ridge_depth_map` (round ends) on crest ``pieces``
    (N x 3 in C [m] each), with its ``iterations`` fixed-point steps along each ray.

    The same surface, found faster on a densely sampled crest (a textured one cannot be
    simplified): ``ridge_depth_map`` evaluates every segment on every pixel within its reach
    (tens of segments per pixel), here each pixel evaluates a few. The segments are drawn on a
    lateral grid of about a pixel; its distance transform's labels give each cell a segment near
    its nearest. From there a walk along the polyline toward the point's foot, and across each
    bend of more than a degree (inside a bend both feet can lie within their segments),
    finds the nearest segment; where the cells around disagree on a segment far along the polyline
    (between two arms of the crest) that one is walked from too. Tested against
    ``ridge_depth_map``: equal to a micrometre but at the odd pixel far down a flank.
    """
    if not isinstance(profile, RidgeProfile):
        raise ValueError("profile must be a RidgeProfile")
    if profile.end_caps != "round":
        raise ValueError("crest pieces are cut out of a longer contour: their ridge ends must be 'round'")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    k = intrinsics
    out = np.full((k.height, k.width), np.inf, np.float32)
    for piece in pieces:
        _piece_surface(_check_piece(piece), profile, k, iterations, out)
    return out


# --- the renderer of the world ---------------------------------------------------------------------


def _runs(indices: np.ndarray, n: int, closed: bool) -> list[np.ndarray]:
    """Contiguous pieces of point indices (sorted, unique, of 0..n-1) each extended by one point
    at both ends; pieces that then touch are merged (over a closed contour's start too)."""
    if indices.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(indices) > 3)  # a gap of at most 2 points is bridged by the ends
    starts = list(np.concatenate([[indices[0]], indices[breaks + 1]]) - 1)
    stops = list(np.concatenate([indices[breaks], [indices[-1]]]) + 1)
    if not closed:
        return [np.arange(max(a, 0), min(b, n - 1) + 1) for a, b in zip(starts, stops, strict=True)]
    if len(starts) > 1 and starts[0] + n - stops[-1] <= 1:  # the last run goes on over the start
        starts[0] = starts.pop() - n
        stops.pop()
    if any(b - a + 1 >= n for a, b in zip(starts, stops, strict=True)):
        return [np.arange(n + 1) % n]  # the whole loop is in view (a tiny contour), closed
    return [np.arange(a, b + 1) % n for a, b in zip(starts, stops, strict=True)]


class WorldRenderer:
    """Tactile frames of the touch world's object: ``render(T_BC) -> TactileFrame``.

    ``renderer``'s intrinsics must be the world's tactile model's; its generator draws the noise.
    """

    def __init__(self, world: TouchWorld, renderer: TactileRenderer) -> None:
        if not isinstance(world, TouchWorld) or not isinstance(renderer, TactileRenderer):
            raise ValueError("WorldRenderer needs a TouchWorld and a TactileRenderer")
        k = world.model.intrinsics
        if renderer.intrinsics != k:
            raise ValueError(f"the renderer's intrinsics {renderer.intrinsics} are not the world's {k}")
        self.world = world
        self.renderer = renderer
        self.intrinsics = k
        obj = world.obj
        self.profile = RidgeProfile(obj.ridge_height, obj.ridge_width, "rounded")
        self.compliance = obj.compliance
        self.closed = obj.contour.closed
        self._crest = obj.crest_points()
        self._reach = 0.5 * obj.ridge_width
        self._z_far = k.z_rest + BEYOND_REST_M
        # Ray slopes (X / Z, Y / Z) at the image's borders.
        self._ray_x = ((0.0 - k.cx) / k.f, (k.width - 1.0 - k.cx) / k.f)
        self._ray_y = ((0.0 - k.cy) / k.f, (k.height - 1.0 - k.cy) / k.f)
        self._slopes = np.array([(u - k.cx) / k.f for u in k.columns])
        # Coarse cull: chunks of consecutive crest points with bounding spheres.
        n = len(self._crest)
        self._chunk_starts = np.arange(0, n, _CHUNK)
        self._centres = np.array([self._crest[i : i + _CHUNK].mean(axis=0) for i in self._chunk_starts])
        self._radii = np.array(
            [
                np.linalg.norm(self._crest[i : i + _CHUNK] - c, axis=1).max()
                for i, c in zip(self._chunk_starts, self._centres, strict=True)
            ]
        )
        # The sphere around the sensing volume (depths 0 .. z_far, the ridge's reach around the rays).
        deep = self._z_far + obj.ridge_height
        half_x = max(abs(s) for s in self._ray_x) * deep + self._reach
        half_y = max(abs(s) for s in self._ray_y) * deep + self._reach
        self._volume_z = 0.5 * self._z_far
        self._volume_radius = math.sqrt(half_x**2 + half_y**2 + self._volume_z**2)

    # --- geometry ------------------------------------------------------------------------------

    def _pose(self, T_BC: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        T = np.asarray(T_BC, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_BC must be a finite 4 x 4 homogeneous transform, got shape {T.shape}")
        return T[:3, :3], T[:3, 3]

    def _seen(self, P_C: np.ndarray) -> np.ndarray:
        """Crest points in C as the gel sees them: a compliant crest sinks along the optical axis."""
        c, zr = self.compliance, self.intrinsics.z_rest
        if c > 0.0:
            Z = P_C[:, 2]
            P_C[:, 2] = np.where(Z < zr, zr - (zr - Z) * (1.0 - c), Z)
        return P_C

    def crest_pieces(self, T_BC: np.ndarray) -> list[np.ndarray]:
        """The pieces of the crest in view at pose T_BC: (N, 3) in C [m], compliance applied."""
        R, t = self._pose(T_BC)
        centre = t + R[:, 2] * self._volume_z
        near = np.flatnonzero(
            np.linalg.norm(self._centres - centre, axis=1) <= self._volume_radius + self._radii
        )
        if near.size == 0:
            return []
        n = len(self._crest)
        index = (self._chunk_starts[near, None] + np.arange(_CHUNK)).ravel()
        index = index[index < n]
        P = self._seen((self._crest[index] - t) @ R)
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        # The ridge's surface lies between the crest's depth and its base's, its reach around it.
        Zb = Z + self.profile.height
        r = self._reach
        in_x = (X >= np.minimum(self._ray_x[0] * Z, self._ray_x[0] * Zb) - r) & (
            X <= np.maximum(self._ray_x[1] * Z, self._ray_x[1] * Zb) + r
        )
        in_y = (Y >= np.minimum(self._ray_y[0] * Z, self._ray_y[0] * Zb) - r) & (
            Y <= np.maximum(self._ray_y[1] * Z, self._ray_y[1] * Zb) + r
        )
        kept = index[in_x & in_y & (Z > 0.0) & (Z < self._z_far)]
        pieces = []
        for run in _runs(kept, n, self.closed):
            piece = self._seen((self._crest[run] - t) @ R)
            # An end point past the camera's plane (the crest diving through it) is left out: the
            # touch world senses nothing there either.
            piece = piece[int(piece[0, 2] <= 0.0) : len(piece) - int(piece[-1, 2] <= 0.0)]
            if len(piece) >= 2:
                pieces.append(piece)
        return pieces

    def depth_map(self, T_BC: np.ndarray) -> np.ndarray:
        """The object's surface depth Z [m] per pixel at pose T_BC, float32 (H, W), inf off it."""
        return crest_depth_map(self.crest_pieces(T_BC), self.profile, self.intrinsics)

    # --- frames --------------------------------------------------------------------------------

    def render(self, T_BC: np.ndarray) -> TactileFrame:
        """The tactile frame at sensor camera pose T_BC (C to B), with its ground truth."""
        pieces = self.crest_pieces(T_BC)
        frame = self.renderer.render(crest_depth_map(pieces, self.profile, self.intrinsics))
        contour_px, s1, s2 = self._ground_truth(pieces, frame.depth)
        xi = self.world.model.contour_features(s1, s2) if np.isfinite(s1).all() else np.full(4, np.nan)
        return replace(frame, contour_px=contour_px, s1=s1, s2=s2, xi=np.asarray(xi, dtype=float))

    def _ground_truth(
        self, pieces: list[np.ndarray], depth: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(contour pixels in contact (K, 2), s1, s2) over all pieces (see the module docstring)."""
        k = self.intrinsics
        nan3 = np.full(3, np.nan)
        if not pieces:
            return np.zeros((0, 2), np.float32), nan3, nan3.copy()
        a = np.concatenate([p[:-1] for p in pieces])
        b = np.concatenate([p[1:] for p in pieces])
        # The crest's pixels in contact, sampled about every half pixel (as the renderer's).
        n_sub = max(2, math.ceil(2.0 * k.f * float(np.max(np.linalg.norm(b - a, axis=1))) / k.z_rest) + 1)
        lam = np.linspace(0.0, 1.0, n_sub)[None, :, None]
        P = (a[:, None, :] + lam * (b - a)[:, None, :]).reshape(-1, 3)
        uv = k.f * P[:, :2] / P[:, 2:3] + np.array([k.cx, k.cy])
        shown = (
            (P[:, 2] < k.z_rest)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] <= k.width - 1)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] <= k.height - 1)
        )
        contour_px = uv[shown].astype(np.float32)
        # Column crossings, as the touch world finds them: the sign change of X - k Z.
        points = []
        for col, slope in zip(k.columns, self._slopes, strict=True):
            ga = a[:, 0] - slope * a[:, 2]
            gb = b[:, 0] - slope * b[:, 2]
            cross = np.flatnonzero((ga > 0.0) != (gb > 0.0))
            frac = (ga[cross] / (ga[cross] - gb[cross]))[:, None]
            Q = a[cross] + frac * (b[cross] - a[cross])
            Z = Q[:, 2]
            v = k.f * Q[:, 1] / np.where(Z > 0.0, Z, 1.0) + k.cy
            ok = (Z > 0.0) & (Z < k.z_rest) & (v >= 0.0) & (v < k.height)
            if not ok.any():
                return contour_px, nan3, nan3.copy()
            v = v[ok]
            v_pick = float(v[int(np.argmin(np.abs(v - k.cy)))])
            Z_gel = bilinear(depth, float(col), v_pick)
            points.append(np.array([col, v_pick, Z_gel]))
        return contour_px, points[0], points[1]
