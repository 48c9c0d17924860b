"""Depth from a colour-only tactile image (photometric stereo, as GelSight does for the Mini).

A real sensor gives only colour. Per pixel, the colour change against the no-contact background
(as a ratio, so that the background's vignetting cancels) and the pixel's position map to the gel
surface's gradients (gx, gy) = (dZ/dX, dZ/dY) by a model fitted on calibration presses of a ball
of known geometry; a Poisson solve then integrates the gradients to the gel's depth.

The model is a least-squares polynomial (degree 3 in the three colour ratios, plus the ratios
times the position), chosen over an MLP for its simplicity and speed: it fits in about two
seconds on 20 presses, has no training randomness, and predicts a frame in about 10 ms on one
core. On held-out renderer presses its gradient error is about a quarter of the gradients' RMS,
and the depth error about 4 % of the peak indentation (an MLP was not tried). Untouched pixels
(colour change within the calibration's noise) get a zero gradient. The Poisson solve uses
Neumann boundary conditions in the cosine basis (exact, matrix DCT in numpy), because a followed
contour crosses the image border; the constant is set so that untouched pixels are at ``z_rest``.

Units: gradients are dimensionless (metres per metre in the camera frame C), depth is the camera
frame Z in metres, ``z_rest`` where the gel is not pressed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from shared.perception.render import TactileFrame
from shared.tactile_model import SensorIntrinsics

_VERSION = 1


def _colour_change(
    rgb: np.ndarray, background: np.ndarray, blur_sigma_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """The colour change against the background after a light blur against the camera noise and
    with the exposure change between the two images divided out: per channel as a ratio
    (I - B) / B, float32 (H, W, 3), and its largest channel in 8-bit levels, (H, W) (the camera
    noise is about the same in levels everywhere, not in ratio where the background is dark)."""
    img = rgb.astype(np.float32)
    bg = np.maximum(background.astype(np.float32), 1.0)
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
        bg = cv2.GaussianBlur(bg, (0, 0), blur_sigma_px)
    ratio = img / bg
    # The camera's exposure drifts between the background and the frame (one real frame is 15 %
    # brighter): divide out the median ratio per channel, most of the image being untouched.
    ratio /= np.median(ratio[::4, ::4].reshape(-1, 3), axis=0)
    ratio -= 1.0
    return ratio, np.abs(ratio * bg).max(axis=2)


def colour_change(
    rgb: np.ndarray, background: np.ndarray, blur_sigma_px: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """The colour change of ``rgb`` against the no-contact ``background``, as the model sees it:
    the per-channel ratio (H, W, 3) and its largest channel in 8-bit levels (H, W)."""
    return _colour_change(np.asarray(rgb), np.asarray(background), blur_sigma_px)


def _touched(levels: np.ndarray, threshold: float) -> np.ndarray:
    """Pixels whose colour changed beyond the noise, in regions (not isolated noise pixels),
    grown a little (the gradient fades into the noise at a contact's rim)."""
    touched = (levels > threshold).astype(np.uint8)
    touched = cv2.morphologyEx(touched, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    return cv2.dilate(touched, np.ones((5, 5), np.uint8)).astype(bool)


def _monomials(degree: int) -> list[tuple[int, int, int]]:
    return [
        (a, b, c) for a in range(degree + 1) for b in range(degree + 1 - a) for c in range(degree + 1 - a - b)
    ]


def _features(q: np.ndarray, x: np.ndarray, y: np.ndarray, degree: int) -> np.ndarray:
    """Design matrix (N, F) float32: the colour monomials up to ``degree``, and the linear colour
    terms times the position (the lights' falloff across the field)."""
    r, g, b = q[:, 0], q[:, 1], q[:, 2]
    powers = {}
    for name, v in (("r", r), ("g", g), ("b", b)):
        p = [np.ones_like(v), v]
        for _ in range(2, degree + 1):
            p.append(p[-1] * v)
        powers[name] = p
    cols = [powers["r"][i] * powers["g"][j] * powers["b"][k] for i, j, k in _monomials(degree)]
    cols += [x * r, x * g, x * b, y * r, y * g, y * b]
    return np.stack(cols, axis=1).astype(np.float32)


def _check_image(name: str, img: np.ndarray, k: SensorIntrinsics) -> np.ndarray:
    arr = np.asarray(img)
    if arr.shape != (k.height, k.width, 3):
        raise ValueError(f"{name} must be an RGB image of shape {(k.height, k.width, 3)}, got {arr.shape}")
    if arr.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8, got {arr.dtype}")
    return arr


def depth_gradients(depth: np.ndarray, k: SensorIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(dZ/dX, dZ/dY) of a depth map [m] by central differences, as the renderer shades it."""
    z = depth.astype(np.float32)
    scale = np.float32(k.f) / z
    gx = cv2.Sobel(z, cv2.CV_32F, 1, 0, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE) * scale
    gy = cv2.Sobel(z, cv2.CV_32F, 0, 1, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE) * scale
    return gx, gy


@dataclass
class ColourGradientModel:
    """Per-pixel map from colour change and position to the gel surface's gradients.

    ``coef`` (F, 2): least-squares weights of the features of :func:`_features` for (gx, gy);
    ``threshold``: the largest colour change [8-bit levels, after the blur] below which a pixel
    counts as untouched (gradient zero; set from the calibration's noise); ``intrinsics``: the image size,
    principal point and scale the model was fitted for.
    """

    coef: np.ndarray
    degree: int
    blur_sigma_px: float
    threshold: float
    intrinsics: SensorIntrinsics

    def __post_init__(self) -> None:
        n = len(_monomials(self.degree)) + 6
        self.coef = np.asarray(self.coef, dtype=np.float32)
        if self.coef.shape != (n, 2) or not np.all(np.isfinite(self.coef)):
            raise ValueError(f"coef must be a finite ({n}, 2) array for degree {self.degree}")

    def predict_gradients(self, rgb: np.ndarray, background: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(gx, gy) = (dZ/dX, dZ/dY) per pixel, float32 (H, W); zero where the colour is unchanged."""
        gx, gy, _ = self._predict(rgb, background)
        return gx, gy

    def _predict(self, rgb: np.ndarray, background: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = self.intrinsics
        rgb = _check_image("rgb", rgb, k)
        background = _check_image("background", background, k)
        q, levels = _colour_change(rgb, background, self.blur_sigma_px)
        touched = _touched(levels, self.threshold)
        gx = np.zeros((k.height, k.width), np.float32)
        gy = np.zeros_like(gx)
        if touched.any():
            v, u = np.nonzero(touched)
            x = ((u - k.cx) / k.width).astype(np.float32)
            y = ((v - k.cy) / k.width).astype(np.float32)
            g = _features(q[v, u], x, y, self.degree) @ self.coef
            gx[v, u] = g[:, 0]
            gy[v, u] = g[:, 1]
        return gx, gy, touched

    def save(self, path: str | Path) -> None:
        """Write the model to an ``.npz`` file."""
        k = self.intrinsics
        np.savez(
            path,
            version=_VERSION,
            coef=self.coef,
            degree=self.degree,
            blur_sigma_px=self.blur_sigma_px,
            threshold=self.threshold,
            intrinsics=np.array([k.f, k.cx, k.cy, k.width, k.height, k.z_rest, *k.columns], dtype=np.float64),
        )

    @classmethod
    def load(cls, path: str | Path) -> ColourGradientModel:
        """Read a model written by :meth:`save`."""
        with np.load(path) as data:
            if int(data["version"]) != _VERSION:
                raise ValueError(f"{path}: unsupported model version {int(data['version'])}")
            f, cx, cy, w, h, z_rest, c1, c2 = (float(x) for x in data["intrinsics"])
            k = SensorIntrinsics(
                f=f, cx=cx, cy=cy, width=int(w), height=int(h), z_rest=z_rest, columns=(c1, c2)
            )
            return cls(
                coef=data["coef"],
                degree=int(data["degree"]),
                blur_sigma_px=float(data["blur_sigma_px"]),
                threshold=float(data["threshold"]),
                intrinsics=k,
            )


def fit_colour_to_gradient(
    frames: list[TactileFrame],
    backgrounds: list[np.ndarray] | np.ndarray,
    intrinsics: SensorIntrinsics | None = None,
    degree: int = 3,
    blur_sigma_px: float = 1.0,
    rng: np.random.Generator | None = None,
    known: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
) -> ColourGradientModel:
    """Fit the colour-to-gradient model on calibration presses.

    ``frames``: presses with their true gel depth (``TactileFrame.depth``; for a real calibration,
    the depth of the fitted ball's imprint); ``backgrounds``: the no-contact image for each frame,
    or one for all. Every pixel near the contact is used, and as many untouched ones again (so
    that an unchanged colour maps to a zero gradient). ``known``: per frame, instead, two (H, W)
    bool masks, the pixels whose depth is known (a real press: the cap where the gel conforms to
    the ball) and the pixels known untouched (gradient zero); the gel's rim between them, whose
    shape a real press does not reveal, is left out.
    """
    k = intrinsics or SensorIntrinsics()
    if not frames:
        raise ValueError("fit_colour_to_gradient needs at least one calibration frame")
    if degree < 1 or degree > 5:
        raise ValueError(f"degree must be in 1..5, got {degree}")
    if isinstance(backgrounds, np.ndarray) and backgrounds.ndim == 3:
        bgs = [backgrounds] * len(frames)
    else:
        bgs = list(backgrounds)
    if len(bgs) != len(frames):
        raise ValueError(f"{len(frames)} frames but {len(bgs)} backgrounds")
    if known is not None and len(known) != len(frames):
        raise ValueError(f"{len(frames)} frames but {len(known)} known-pixel masks")
    rng = rng if rng is not None else np.random.default_rng(0)
    feats, targets, noise = [], [], []
    for i, (frame, bg) in enumerate(zip(frames, bgs, strict=True)):
        rgb = _check_image("frame.rgb", frame.rgb, k)
        bg = _check_image("background", bg, k)
        if frame.depth.shape != (k.height, k.width):
            raise ValueError(f"frame.depth must be {(k.height, k.width)}, got {frame.depth.shape}")
        q, levels = _colour_change(rgb, bg, blur_sigma_px)
        gx, gy = depth_gradients(frame.depth, k)
        if known is not None:
            near, far = (np.asarray(m, dtype=bool) for m in known[i])
            if near.shape != (k.height, k.width) or far.shape != near.shape:
                raise ValueError(f"known masks must be {(k.height, k.width)}, got {near.shape}, {far.shape}")
        else:
            moved = (k.z_rest - frame.depth) > 1e-6
            near = cv2.dilate(moved.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
            far = ~cv2.dilate(moved.astype(np.uint8), np.ones((31, 31), np.uint8)).astype(bool)
        if far.any():
            noise.append(levels[far])
        v, u = np.nonzero(near)
        vf, uf = np.nonzero(far)
        if len(vf):
            pick = rng.choice(len(vf), size=min(len(vf), max(len(v), 500)), replace=False)
            v, u = np.concatenate([v, vf[pick]]), np.concatenate([u, uf[pick]])
        x = ((u - k.cx) / k.width).astype(np.float32)
        y = ((v - k.cy) / k.width).astype(np.float32)
        feats.append(_features(q[v, u], x, y, degree))
        targets.append(np.stack([gx[v, u], gy[v, u]], axis=1))
    A = np.concatenate(feats).astype(np.float64)
    T = np.concatenate(targets).astype(np.float64)
    # A touch of ridge regularisation keeps rarely excited high-order terms small.
    lam = 1e-4 * len(A)
    coef = np.linalg.solve(A.T @ A + lam * np.eye(A.shape[1]), A.T @ T)
    # Untouched: colour changes within the far field's noise (its 99.9th percentile, with margin).
    threshold = float(1.5 * np.quantile(np.concatenate(noise), 0.999)) if noise else 5.0
    return ColourGradientModel(
        coef=coef, degree=degree, blur_sigma_px=blur_sigma_px, threshold=threshold, intrinsics=k
    )


@lru_cache(maxsize=4)
def _dct_matrix(n: int) -> np.ndarray:
    """Orthonormal DCT-II matrix (n x n): the eigenvectors of the 1D Neumann Laplacian."""
    k = np.arange(n)[:, None]
    j = np.arange(n)[None, :]
    c = np.cos(np.pi * k * (2 * j + 1) / (2 * n)) * np.sqrt(2.0 / n)
    c[0] /= np.sqrt(2.0)
    return c


def poisson_integrate(dh_du: np.ndarray, dh_dv: np.ndarray) -> np.ndarray:
    """The surface h (H, W) whose gradients best match (dh/du, dh/dv) per pixel [units of h per
    pixel], up to a constant (the result has zero mean): the Poisson equation with Neumann
    boundary conditions, solved exactly in the cosine basis. Neumann rather than zero on the
    border, because a contour crosses the image and its ridge does not end at the border."""
    if dh_du.shape != dh_dv.shape or dh_du.ndim != 2:
        raise ValueError("the two gradient images must be 2D and of the same shape")
    p = dh_du.astype(np.float64)
    q = dh_dv.astype(np.float64)
    # Gradients at the half pixels (the mean of the two central differences), zero through the
    # border; their divergence is then the 5-point Laplacian's right-hand side. For a central-
    # difference gradient field this returns h smoothed by [1, 2, 1] / 4, with no shift.
    ph = np.zeros((p.shape[0], p.shape[1] + 1))
    ph[:, 1:-1] = 0.5 * (p[:, 1:] + p[:, :-1])
    qh = np.zeros((q.shape[0] + 1, q.shape[1]))
    qh[1:-1] = 0.5 * (q[1:] + q[:-1])
    div = (ph[:, 1:] - ph[:, :-1]) + (qh[1:] - qh[:-1])
    n_rows, n_cols = div.shape
    cr, cc = _dct_matrix(n_rows), _dct_matrix(n_cols)
    ey = 2.0 * np.cos(np.arange(n_rows) * np.pi / n_rows) - 2.0
    ex = 2.0 * np.cos(np.arange(n_cols) * np.pi / n_cols) - 2.0
    eig = ey[:, None] + ex[None, :]
    eig[0, 0] = 1.0
    spec = cr @ div @ cc.T / eig
    spec[0, 0] = 0.0
    return cr.T @ spec @ cc


def depth_from_rgb(
    rgb: np.ndarray,
    background: np.ndarray,
    model: ColourGradientModel,
    intrinsics: SensorIntrinsics | None = None,
) -> np.ndarray:
    """The gel surface's depth Z [m] (camera frame) from a colour image, float32 (H, W):
    ``z_rest`` where the gel is untouched, less where it is pressed."""
    k = intrinsics or model.intrinsics
    if (k.width, k.height) != (model.intrinsics.width, model.intrinsics.height):
        raise ValueError("the model was fitted for another image size")
    gx, gy, touched = model._predict(rgb, background)
    if not touched.any():
        return np.full((k.height, k.width), k.z_rest, np.float32)
    # dZ/dX -> dh/du with h = z_rest - Z and dX = Z du / f (Z about z_rest).
    scale = -k.z_rest / k.f
    h = poisson_integrate(gx * scale, gy * scale)
    # The constant: zero indentation where the colour is unchanged well away from the contact.
    untouched = ~cv2.dilate(touched.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    h -= np.median(h[untouched]) if untouched.any() else h.min()
    # The gel is pressed, not pulled: what little goes below zero is integration error.
    h = np.maximum(h, 0.0)
    h[untouched] = 0.0
    return (k.z_rest - h).astype(np.float32)
