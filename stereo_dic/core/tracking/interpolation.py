"""Sub-pixel image interpolation: bicubic B-spline (default), bicubic Keys, bilinear.

The B-spline needs prefiltered coefficients. They are computed once per image, only over the
rectangle the subsets cover (plus a margin, the reach of the truncated prefilter), and
stored as ONE float32 value per pixel: the 4 x 4 kernel weights are evaluated on the fly in the
matching loop instead of a 16-coefficient table per pixel (which costs ~300 MB for 5 MP).
Keys and bilinear interpolate the grey values directly (the "coefficients" are the image).

The prefilter (the inverse of the B-spline's sampled kernel: a recursion with the pole
sqrt(3) - 2) is applied as its impulse response truncated at 1.4e-7, a separable correlation in
OpenCV with mirror boundaries; the matching loops are hand-written in numba (no library
samples a B-spline at arbitrary points inside a fused IC-GN loop).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from stereo_dic.errors import InputError

INTERPOLATIONS = ("bspline", "keys", "bilinear")
INTERP_CODE = {name: i for i, name in enumerate(INTERPOLATIONS)}
# Extra pixels prefiltered around the requested region, the reach of the truncated prefilter
# (|pole|^12 ~ 1.4e-7 of the grey value).
PREFILTER_MARGIN = 12
_POLE = math.sqrt(3.0) - 2.0
#: the inverse of the sampled cubic B-spline [1 4 1] / 6: -6 z / (1 - z^2) z^|k|, z the pole
_PREFILTER_TAPS = np.array([-6.0 * _POLE / (1.0 - _POLE ** 2) * _POLE ** abs(k)
                            for k in range(-PREFILTER_MARGIN, PREFILTER_MARGIN + 1)])
# Re-association and FMA contraction in the sampling loops; NaN/Inf semantics kept.
FAST = {"contract", "reassoc", "arcp", "nsz"}


def _bspline_prefilter(image: np.ndarray, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    """B-spline coefficients of image[y0:y1, x0:x1] (float32, mirror boundaries).

    The prefilter's impulse response is the two-sided geometric sequence of ``_PREFILTER_TAPS``
    (|k| <= PREFILTER_MARGIN), so it is one separable correlation, done by OpenCV: threaded,
    outside the GIL and ~2x faster than the causal/anti-causal recursion written in numba (the
    coefficients agree to ~1e-6 of the grey range)."""
    src = image[y0:y1, x0:x1]
    if src.dtype == np.float64:
        src = src.astype(np.float32)  # OpenCV filters no float64 image into float32
    return cv2.sepFilter2D(src, cv2.CV_32F, _PREFILTER_TAPS, _PREFILTER_TAPS,
                           borderType=cv2.BORDER_REFLECT_101)


@njit(cache=True, nogil=True, fastmath=FAST, inline="always")
def row_weights(T, n, mode, W):
    """4 x 4 stencil weights (rows 0-3 along x, 4-7 along y) from the fractions in T.

    mode 0: cubic B-spline, 1: Keys (a = -0.5), 2: bilinear (the outer taps get 0). One loop
    per mode: a branch inside the loop would keep it from vectorising."""
    one = np.float32(1.0)
    for k in range(2):
        r = 4 * k
        if mode == 0:
            for t in range(n):
                f = np.float32(T[k, t])
                s = one - f
                w0 = s * s * s * np.float32(1.0 / 6.0)
                w3 = f * f * f * np.float32(1.0 / 6.0)
                w1 = np.float32(2.0 / 3.0) - f * f + np.float32(0.5) * f * f * f
                W[r, t] = w0
                W[r + 1, t] = w1
                W[r + 2, t] = one - w0 - w1 - w3
                W[r + 3, t] = w3
        elif mode == 1:
            for t in range(n):
                f = np.float32(T[k, t])
                w0 = np.float32(0.5) * f * (np.float32(-1.0) + f * (np.float32(2.0) - f))
                w1 = one + f * f * (np.float32(-2.5) + np.float32(1.5) * f)
                w3 = np.float32(0.5) * f * f * (f - one)
                W[r, t] = w0
                W[r + 1, t] = w1
                W[r + 2, t] = one - w0 - w1 - w3
                W[r + 3, t] = w3
        else:
            for t in range(n):
                f = np.float32(T[k, t])
                W[r, t] = np.float32(0.0)
                W[r + 1, t] = one - f
                W[r + 2, t] = f
                W[r + 3, t] = np.float32(0.0)


@njit(cache=True, nogil=True, fastmath=FAST, inline="always")
def row_values(flat, cols, n, W, IA, GV):
    """Interpolated grey values of one subset row from the stencil corners and weights.

    When the stencils of consecutive samples are one pixel apart (the usual case: a warp
    near the identity with no row crossing in y), the 16 taps are contiguous runs of the
    coefficient rows and the loop vectorises; otherwise each sample gathers its own 4 x 4.
    Both paths do the same arithmetic in the same order (identical results)."""
    contiguous = True
    for t in range(1, n):
        if IA[t] - IA[t - 1] != 1:
            contiguous = False
    if contiguous:
        a = np.uint64(IA[0])
        for t in range(n):
            GV[t] = _stencil(flat, a + np.uint64(t), np.uint64(cols), W, t)
    else:
        for t in range(n):
            GV[t] = _stencil(flat, np.uint64(IA[t]), np.uint64(cols), W, t)


@njit(cache=True, nogil=True, fastmath=FAST, inline="always")
def _stencil(flat, a0, uc, W, t):
    """sum over the 4 x 4 stencil with corner a0 of wy_r wx_c coef (the separable product)."""
    one = np.uint64(1)
    two = np.uint64(2)
    three = np.uint64(3)
    a1 = a0 + uc
    a2 = a1 + uc
    a3 = a2 + uc
    wx0 = W[0, t]
    wx1 = W[1, t]
    wx2 = W[2, t]
    wx3 = W[3, t]
    r0 = wx0 * flat[a0] + wx1 * flat[a0 + one] + wx2 * flat[a0 + two] + wx3 * flat[a0 + three]
    r1 = wx0 * flat[a1] + wx1 * flat[a1 + one] + wx2 * flat[a1 + two] + wx3 * flat[a1 + three]
    r2 = wx0 * flat[a2] + wx1 * flat[a2 + one] + wx2 * flat[a2 + two] + wx3 * flat[a2 + three]
    r3 = wx0 * flat[a3] + wx1 * flat[a3 + one] + wx2 * flat[a3 + two] + wx3 * flat[a3 + three]
    return W[4, t] * r0 + W[5, t] * r1 + W[6, t] * r2 + W[7, t] * r3


@dataclass(frozen=True)
class PreparedImage:
    """Interpolation coefficients of a rectangle of one image.

    ``coef[r, c]`` belongs to image pixel (x0 + c, y0 + r); ``mode`` is the interpolation code.
    Sample positions (x, y) in image pixels are valid for interpolation when
    x0 + 1 <= x < x0 + cols - 3 and likewise in y (the stencil fits).
    """

    coef: np.ndarray
    x0: int
    y0: int
    mode: int
    image_shape: tuple[int, int]


def _as_image(image: np.ndarray) -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim != 2 or arr.shape[0] < 4 or arr.shape[1] < 4:
        raise InputError(f"need a 2D grey image of at least 4 x 4 pixels, got shape {arr.shape}")
    if arr.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        arr = arr.astype(np.float32)
    return np.ascontiguousarray(arr)


def prepare_image(image: np.ndarray, interpolation: str = "bspline", *,
                  region: tuple[int, int, int, int] | None = None) -> PreparedImage:
    """Coefficients for ``interpolation`` over ``region`` = (x0, y0, x1, y1) (exclusive ends).

    The region is grown by the prefilter margin and clipped to the image; None = whole image.
    """
    if interpolation not in INTERP_CODE:
        raise InputError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    img = _as_image(image)
    h, w = img.shape
    if region is None:
        x0, y0, x1, y1 = 0, 0, w, h
    else:
        x0, y0, x1, y1 = (int(v) for v in region)
    mode = INTERP_CODE[interpolation]
    pad = PREFILTER_MARGIN if mode == 0 else 0
    x0, y0 = max(0, x0 - pad), max(0, y0 - pad)
    x1, y1 = min(w, x1 + pad), min(h, y1 + pad)
    if x1 - x0 < 4 or y1 - y0 < 4:
        raise InputError(f"interpolation region {region} is empty inside the {w}x{h} image")
    if mode == 0:
        coef = _bspline_prefilter(img, y0, y1, x0, x1)
    else:
        coef = np.ascontiguousarray(img[y0:y1, x0:x1], dtype=np.float32)
    return PreparedImage(coef, x0, y0, mode, (h, w))


def prepare_regions(image: np.ndarray, interpolation: str,
                    regions: list[tuple[int, int, int, int]]) -> PreparedImage:
    """``prepare_image`` over several rectangles at once: one coefficient array over their
    bounding box, filled only inside the rectangles (each prefiltered with its own margin,
    so it holds what the whole image's prefilter gives there), zero between them. For points
    in a few separate places (the gauges' nodes): the bounding box alone would prefilter the
    empty space between them."""
    img = _as_image(image)
    h, w = img.shape
    clipped = [(max(0, x0), max(0, y0), min(w, x1), min(h, y1)) for x0, y0, x1, y1 in regions]
    clipped = [r for r in clipped if r[2] > r[0] and r[3] > r[1]]
    if len(clipped) < 2:
        return prepare_image(img, interpolation, region=clipped[0] if clipped else None)
    x0, y0 = min(r[0] for r in clipped), min(r[1] for r in clipped)
    x1, y1 = max(r[2] for r in clipped), max(r[3] for r in clipped)
    coef = np.zeros((y1 - y0, x1 - x0), dtype=np.float32)  # lazily zeroed pages: cheap
    for rx0, ry0, rx1, ry1 in clipped:
        part = prepare_image(img, interpolation, region=(rx0, ry0, rx1, ry1))
        # only the rectangle itself: its margin is mirrored, not the image's
        coef[ry0 - y0:ry1 - y0, rx0 - x0:rx1 - x0] = part.coef[
            ry0 - part.y0:ry1 - part.y0, rx0 - part.x0:rx1 - part.x0]
    return PreparedImage(coef, x0, y0, part.mode, (h, w))


def node_gradients(prepared: PreparedImage) -> tuple[np.ndarray, np.ndarray]:
    """(d/dx, d/dy) of the interpolant at the integer pixels of ``prepared``, float32.

    For the B-spline these are the exact spline derivatives at the nodes ([-1 0 1]/2 across,
    [1 4 1]/6 along); for Keys and bilinear the central difference (Keys' own node
    derivative). The outermost pixels get 0.
    """
    c = prepared.coef.astype(np.float64)
    gx = np.zeros(c.shape, dtype=np.float32)
    gy = np.zeros(c.shape, dtype=np.float32)
    dx = (c[:, 2:] - c[:, :-2]) * 0.5
    dy = (c[2:, :] - c[:-2, :]) * 0.5
    if prepared.mode == 0:
        gx[1:-1, 1:-1] = (dx[:-2] + 4.0 * dx[1:-1] + dx[2:]) / 6.0
        gy[1:-1, 1:-1] = (dy[:, :-2] + 4.0 * dy[:, 1:-1] + dy[:, 2:]) / 6.0
    else:
        gx[:, 1:-1] = dx
        gy[1:-1, :] = dy
    return gx, gy
