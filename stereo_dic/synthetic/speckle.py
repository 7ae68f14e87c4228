"""Gaussian speckle patterns and their exact rendering ([Nguyen thesis], Appendix B, Eq. B.1-B.4).

A pattern is a sum of Gaussian speckles ``T(X) = sum_k A_k exp(-|X - X_k|^2 / a_k^2)`` seeded in
material (reference) coordinates. The units are the caller's: pixels for 2D images, metres for
the stereo renderer. A rendered pixel's value is the sensor response ``g`` applied to the pixel
average of T, ``I = background + contrast * g(mean_pixel T)`` with ``g(s) = 1 - exp(-2 s)``
(a smooth saturation, as ink or a camera response; applied after integration like a real
sensor, so a translated pattern gives exactly a translated image).

- Undeformed images integrate every speckle over each pixel exactly with erf (Eq. B.1).
- Deformed images are rendered by inverse mapping: each sample x of the current image is mapped
  back to the material point X solving ``X + u(X) = x`` to 1e-10 px, and the texture is
  evaluated there; samples are Gauss-Legendre nodes of the pixel (3 x 3 by default), which
  integrate the smooth deformed texture of 2 px speckles to ~1e-6 of the speckle peak
  (4 x 4: ~5e-8). No image is ever warped.

Pixel convention: (0, 0) is the centre of the top-left pixel; pixel (i, j) spans
[i - 0.5, i + 0.5] x [j - 0.5, j + 0.5].
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numba import njit, prange

from stereo_dic.core.tracking.pattern import gradients, speckle_size
from stereo_dic.errors import InputError

DisplacementFn = Callable[[np.ndarray, np.ndarray], tuple]
CUTOFF_RADII = 4.0  # exp(-16) ~ 1e-7: speckle tails beyond 4 radii are dropped
INVERSE_TOL_PX = 1e-10
_MAX_SAMPLES_PER_CHUNK = 1 << 21


def sensor_response(s: np.ndarray) -> np.ndarray:
    """The smooth saturation g applied to the pixel-averaged speckle sum (0 -> 0, inf -> 1)."""
    return -np.expm1(-2.0 * np.asarray(s, dtype=np.float64))


@njit(cache=True)
def _erf_splat(cx, cy, radii, amps, out, x0, y0):
    """Add each speckle's exact pixel integrals (Eq. B.1) into ``out`` (rows, cols).

    Pixel (r, c) is centred at (x0 + c, y0 + r); the integral is divided by the pixel area (1).
    """
    rows, cols = out.shape
    sqrt_pi = math.sqrt(math.pi)
    ex = np.empty(cols)
    ey = np.empty(rows)
    for k in range(cx.size):
        a = radii[k]
        reach = CUTOFF_RADII * a + 1.0
        c0 = max(0, int(math.floor(cx[k] - reach - x0)))
        c1 = min(cols - 1, int(math.ceil(cx[k] + reach - x0)))
        r0 = max(0, int(math.floor(cy[k] - reach - y0)))
        r1 = min(rows - 1, int(math.ceil(cy[k] + reach - y0)))
        if c0 > c1 or r0 > r1:
            continue
        scale = 0.5 * sqrt_pi * a
        for c in range(c0, c1 + 1):
            x = x0 + c
            ex[c] = scale * (math.erf((x + 0.5 - cx[k]) / a) - math.erf((x - 0.5 - cx[k]) / a))
        for r in range(r0, r1 + 1):
            y = y0 + r
            ey[r] = scale * (math.erf((y + 0.5 - cy[k]) / a) - math.erf((y - 0.5 - cy[k]) / a))
        amp = amps[k]
        for r in range(r0, r1 + 1):
            wy = amp * ey[r]
            for c in range(c0, c1 + 1):
                out[r, c] += wy * ex[c]


@njit(cache=True)
def _texture_binned(xs, ys, cx, cy, inv_r2, amps, cutoff2, order, starts, ox, oy, cell, ncx, ncy,
                    out):
    """T at points (xs, ys) (flat arrays): sum over speckles in the 3 x 3 neighbouring cells."""
    for i in range(xs.size):
        x = xs[i]
        y = ys[i]
        if not (math.isfinite(x) and math.isfinite(y)):
            out[i] = math.nan
            continue
        gx = int(math.floor((x - ox) / cell))
        gy = int(math.floor((y - oy) / cell))
        acc = 0.0
        for jy in range(max(gy - 1, 0), min(gy + 1, ncy - 1) + 1):
            for jx in range(max(gx - 1, 0), min(gx + 1, ncx - 1) + 1):
                b = jy * ncx + jx
                for p in range(starts[b], starts[b + 1]):
                    k = order[p]
                    dx = x - cx[k]
                    dy = y - cy[k]
                    q = (dx * dx + dy * dy) * inv_r2[k]
                    if q < cutoff2:
                        acc += amps[k] * math.exp(-q)
        out[i] = acc


@njit(cache=True, fastmath={"reassoc", "contract", "arcp"})  # keeps NaN checks
def _texture_pixel_block(Xs, Ys, w, cx, cy, inv_r2, amps, cutoff2, reach, order, starts, ox, oy,
                         cell, ncx, ncy, out, i0, i1, buf):
    """Pixels i0..i1 of ``_texture_pixels``; ``buf`` (4, n) holds the gathered candidates."""
    for i in range(i0, i1):
        xmin = math.inf
        xmax = -math.inf
        ymin = math.inf
        ymax = -math.inf
        for s in range(Xs.shape[1]):
            x = Xs[i, s]
            y = Ys[i, s]
            if math.isfinite(x) and math.isfinite(y):
                xmin = min(xmin, x)
                xmax = max(xmax, x)
                ymin = min(ymin, y)
                ymax = max(ymax, y)
        if xmin > xmax:
            out[i] = 0.0
            continue
        xmin -= reach
        xmax += reach
        ymin -= reach
        ymax += reach
        n = 0
        gx0 = max(int(math.floor((xmin - ox) / cell)), 0)
        gx1 = min(int(math.floor((xmax - ox) / cell)), ncx - 1)
        gy0 = max(int(math.floor((ymin - oy) / cell)), 0)
        gy1 = min(int(math.floor((ymax - oy) / cell)), ncy - 1)
        for jy in range(gy0, gy1 + 1):
            for jx in range(gx0, gx1 + 1):
                b = jy * ncx + jx
                for p in range(starts[b], starts[b + 1]):
                    k = order[p]
                    if xmin <= cx[k] <= xmax and ymin <= cy[k] <= ymax:
                        buf[0, n] = cx[k]
                        buf[1, n] = cy[k]
                        buf[2, n] = inv_r2[k]
                        buf[3, n] = amps[k]
                        n += 1
        acc = 0.0
        for s in range(Xs.shape[1]):
            x = Xs[i, s]
            y = Ys[i, s]
            if not (math.isfinite(x) and math.isfinite(y)):
                continue
            t = 0.0
            for m in range(n):
                dx = x - buf[0, m]
                dy = y - buf[1, m]
                q = (dx * dx + dy * dy) * buf[2, m]
                if q < cutoff2:
                    # single precision exp: 1e-7 relative, ~1/3 faster (why: it is the
                    # innermost operation of every deformed render)
                    t += buf[3, m] * math.exp(np.float32(-q))
            acc += w[s] * t
        out[i] = acc


@njit(cache=True, parallel=True)
def _texture_pixels(Xs, Ys, w, cx, cy, inv_r2, amps, cutoff2, reach, order, starts, ox, oy, cell,
                    ncx, ncy, out):
    """Weighted sum over each pixel's samples (Xs, Ys: (P, S)) of T; NaN samples count 0.

    The speckles near a pixel are gathered once and shared by its samples (why: the samples
    of one pixel lie within ~1 px of each other, so this saves most of the cell searches).
    """
    block = 512
    nblocks = (Xs.shape[0] + block - 1) // block
    for bi in prange(nblocks):
        buf = np.empty((4, cx.size))
        i0 = bi * block
        _texture_pixel_block(Xs, Ys, w, cx, cy, inv_r2, amps, cutoff2, reach, order, starts, ox,
                             oy, cell, ncx, ncy, out, i0, min(i0 + block, Xs.shape[0]), buf)


@dataclass(frozen=True, eq=False)
class SpecklePattern:
    """Gaussian speckles in material coordinates (any unit; pixels for 2D use).

    ``centers`` (n, 2) holds (X, Y), ``radii`` (n,) the Gaussian radius a of exp(-r^2/a^2)
    (Eq. B.1's a), ``amplitudes`` (n,) the peak of each speckle before the sensor response.
    """

    centers: np.ndarray
    radii: np.ndarray
    amplitudes: np.ndarray
    extent: tuple[float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        c = np.ascontiguousarray(np.asarray(self.centers, dtype=np.float64).reshape(-1, 2))
        n = c.shape[0]
        r = np.ascontiguousarray(np.broadcast_to(np.asarray(self.radii, float), (n,)).copy())
        a = np.ascontiguousarray(np.broadcast_to(np.asarray(self.amplitudes, float), (n,)).copy())
        if n and (not np.all(r > 0) or not np.all(np.isfinite(c))):
            raise InputError("speckle radii must be positive and centres finite")
        object.__setattr__(self, "centers", c)
        object.__setattr__(self, "radii", r)
        object.__setattr__(self, "amplitudes", a)

    @classmethod
    def random(cls, width: float, height: float, *, speckle_radius_px: float = 2.0,
               density: float = 0.6, seed: int | None = 0, margin_px: float | None = None,
               radius_jitter: float = 0.0, amplitude_jitter: float = 0.0) -> SpecklePattern:
        """Uniform speckles over the image [-0.5, width-0.5] x [-0.5, height-0.5] plus a margin.

        ``density`` is the coverage n * pi * a^2 / area (0.4-1.0 gives good DIC patterns); the
        margin (default max(4 a, 10 % of the larger side)) keeps material around the image so a
        deformed view still finds speckles. Works in any unit: for a plate in metres pass metres.
        """
        if width <= 0 or height <= 0 or speckle_radius_px <= 0 or density <= 0:
            raise InputError("pattern width, height, speckle radius and density must be positive")
        a = float(speckle_radius_px)
        m = max(CUTOFF_RADII * a, 0.1 * max(width, height)) if margin_px is None else margin_px
        x0, y0, x1, y1 = -0.5 - m, -0.5 - m, width - 0.5 + m, height - 0.5 + m
        area = (x1 - x0) * (y1 - y0)
        rng = np.random.default_rng(seed)
        n = int(rng.poisson(density * area / (math.pi * a * a)))
        centers = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)])
        radii = a * (1.0 + radius_jitter * rng.uniform(-1.0, 1.0, n))
        amps = 1.0 + amplitude_jitter * rng.uniform(-1.0, 1.0, n)
        return cls(centers, radii, amps, (x0, y0, x1, y1))

    def shifted(self, dx: float, dy: float) -> SpecklePattern:
        """The same speckles moved rigidly by (dx, dy)."""
        x0, y0, x1, y1 = self.extent
        return SpecklePattern(self.centers + [dx, dy], self.radii, self.amplitudes,
                              (x0 + dx, y0 + dy, x1 + dx, y1 + dy))

    def scaled(self, factor: float) -> SpecklePattern:
        """The pattern with every length multiplied by ``factor`` (e.g. pixels -> metres)."""
        return SpecklePattern(self.centers * factor, self.radii * factor, self.amplitudes,
                              tuple(float(e) * factor for e in self.extent))

    @cached_property
    def _bins(self):
        """Speckles sorted into square cells of side = the cutoff radius (CSR layout)."""
        a_max = float(self.radii.max()) if self.radii.size else 1.0
        cell = CUTOFF_RADII * a_max
        if self.radii.size:
            ox, oy = self.centers.min(axis=0) - 1e-9
            span = self.centers.max(axis=0) - [ox, oy]
        else:
            ox, oy, span = 0.0, 0.0, np.array([cell, cell])
        ncx, ncy = int(span[0] // cell) + 1, int(span[1] // cell) + 1
        gx = ((self.centers[:, 0] - ox) // cell).astype(np.int64)
        gy = ((self.centers[:, 1] - oy) // cell).astype(np.int64)
        flat = gy * ncx + gx
        order = np.argsort(flat, kind="stable").astype(np.int64)
        starts = np.searchsorted(flat[order], np.arange(ncx * ncy + 1)).astype(np.int64)
        inv_r2 = 1.0 / self.radii ** 2
        return order, starts, float(ox), float(oy), float(cell), ncx, ncy, inv_r2

    def texture(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Speckle sum T at material points (any shape; NaN in -> NaN out)."""
        X = np.asarray(X, dtype=np.float64)
        Y = np.asarray(Y, dtype=np.float64)
        shape = np.broadcast_shapes(X.shape, Y.shape)
        xs = np.ascontiguousarray(np.broadcast_to(X, shape)).ravel()
        ys = np.ascontiguousarray(np.broadcast_to(Y, shape)).ravel()
        out = np.empty(xs.size)
        order, starts, ox, oy, cell, ncx, ncy, inv_r2 = self._bins
        _texture_binned(xs, ys, self.centers[:, 0], self.centers[:, 1], inv_r2, self.amplitudes,
                        CUTOFF_RADII ** 2, order, starts, ox, oy, cell, ncx, ncy, out)
        return out.reshape(shape)

    def weighted_texture(self, X: np.ndarray, Y: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """sum_s weights[s] * T(X[..., s], Y[..., s]): one pixel's samples along the last axis."""
        S = X.shape[-1]
        Xs = np.ascontiguousarray(X, dtype=np.float64).reshape(-1, S)
        Ys = np.ascontiguousarray(Y, dtype=np.float64).reshape(-1, S)
        out = np.empty(Xs.shape[0])
        order, starts, ox, oy, cell, ncx, ncy, inv_r2 = self._bins
        _texture_pixels(Xs, Ys, np.ascontiguousarray(weights, dtype=np.float64),
                        self.centers[:, 0], self.centers[:, 1], inv_r2, self.amplitudes,
                        CUTOFF_RADII ** 2, cell, order, starts, ox, oy, cell, ncx, ncy, out)
        return out.reshape(X.shape[:-1])

    def pixel_integrals(self, shape: tuple[int, int]) -> np.ndarray:
        """Exact pixel averages of T on an undeformed grid of ``shape`` (rows, cols), Eq. B.1."""
        out = np.zeros(shape, dtype=np.float64)
        _erf_splat(self.centers[:, 0], self.centers[:, 1], self.radii, self.amplitudes, out,
                   0.0, 0.0)
        return out


def gauss_legendre_offsets(samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes in [-0.5, 0.5] and weights (summing to 1) of an n-point Gauss-Legendre rule."""
    nodes, weights = np.polynomial.legendre.leggauss(int(samples))
    return 0.5 * nodes, 0.5 * weights


def _evaluate(displacement: DisplacementFn, X: np.ndarray, Y: np.ndarray):
    u, v = displacement(X, Y)
    return (np.broadcast_to(np.asarray(u, dtype=np.float64), X.shape),
            np.broadcast_to(np.asarray(v, dtype=np.float64), X.shape))


def _jacobian(displacement: DisplacementFn, X, Y, h: float = 1e-4):
    """F = I + grad u by central differences (only steers Newton; the root is exact)."""
    uxp, vxp = _evaluate(displacement, X + h, Y)
    uxm, vxm = _evaluate(displacement, X - h, Y)
    uyp, vyp = _evaluate(displacement, X, Y + h)
    uym, vym = _evaluate(displacement, X, Y - h)
    f11 = 1.0 + (uxp - uxm) / (2 * h)
    f12 = (uyp - uym) / (2 * h)
    f21 = (vxp - vxm) / (2 * h)
    f22 = 1.0 + (vyp - vym) / (2 * h)
    return f11, f12, f21, f22


def _inverse(f11, f12, f21, f22):
    det = f11 * f22 - f12 * f21
    with np.errstate(divide="ignore", invalid="ignore"):
        return f22 / det, -f12 / det, -f21 / det, f11 / det


def inverse_map(displacement: DisplacementFn, x: np.ndarray, y: np.ndarray, *,
                tol: float = INVERSE_TOL_PX, max_iter: int = 40,
                guess: tuple[np.ndarray, np.ndarray] | None = None,
                inverse_jacobian: tuple | None = None):
    """Material points (X, Y) with X + u(X) = x, solved by Newton/chord iterations to ``tol``.

    ``inverse_jacobian`` (a11, a12, a21, a22), broadcastable to x, steers the chord steps
    (default: computed at the first guess); the Jacobian is refreshed every 8 iterations, so
    the root is exact whatever the steering. Points that do not converge (inside a crack
    opening, where no material maps) are NaN. Returns X, Y and the inverse Jacobian used.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    shape = np.broadcast_shapes(x.shape, y.shape)
    x = np.broadcast_to(x, shape).ravel()
    y = np.broadcast_to(y, shape).ravel()
    if guess is None:
        u0, v0 = _evaluate(displacement, x, y)
        X, Y = x - u0, y - v0
    else:
        X = np.array(np.broadcast_to(guess[0], shape), dtype=np.float64).ravel()
        Y = np.array(np.broadcast_to(guess[1], shape), dtype=np.float64).ravel()
    if inverse_jacobian is None:
        A = list(_inverse(*_jacobian(displacement, X, Y)))
    else:
        A = [np.broadcast_to(a, shape).ravel() for a in inverse_jacobian]
    idx = None  # None: every point still active (cheap whole-array steps)
    for it in range(max_iter):
        Xa, Ya = (X, Y) if idx is None else (X[idx], Y[idx])
        u, v = _evaluate(displacement, Xa, Ya)
        rx = Xa + u - (x if idx is None else x[idx])
        ry = Ya + v - (y if idx is None else y[idx])
        todo = ~(rx * rx + ry * ry < tol * tol)
        if not todo.any():
            idx = np.empty(0, dtype=np.int64)
            break
        if it and it % 8 == 0:  # slow convergence: refresh the Jacobian (full Newton step)
            sub = np.nonzero(todo)[0] if idx is None else idx[todo]
            A = [a if a.flags.writeable else a.copy() for a in A]
            for a, aa in zip(A, _inverse(*_jacobian(displacement, X[sub], Y[sub])), strict=True):
                a[sub] = aa
        a11, a12, a21, a22 = A if idx is None else (a[idx] for a in A)
        stepx = (a11 * rx + a12 * ry) * todo
        stepy = (a21 * rx + a22 * ry) * todo
        if idx is None:
            X -= stepx
            Y -= stepy
            if todo.mean() < 0.5:
                idx = np.nonzero(todo)[0]
        else:
            X[idx] -= stepx
            Y[idx] -= stepy
            idx = idx[todo]
    else:
        idx = np.arange(X.size) if idx is None else idx
    X[idx] = np.nan
    Y[idx] = np.nan
    return X.reshape(shape), Y.reshape(shape), tuple(a.reshape(shape) for a in A)


def render_irradiance(pattern: SpecklePattern, shape: tuple[int, int], *,
                      displacement: DisplacementFn | None = None, samples: int = 3) -> np.ndarray:
    """Noise-free pixel averages of the speckle sum T (before the sensor response).

    Without ``displacement`` the exact erf integral (Eq. B.1); with it, ``samples`` x ``samples``
    Gauss-Legendre nodes per pixel, each mapped back to the material exactly. Pixels whose
    material is missing (a crack opening) get 0.
    """
    rows, cols = int(shape[0]), int(shape[1])
    if rows <= 0 or cols <= 0:
        raise InputError(f"image shape must be positive, got {shape}")
    if displacement is None:
        return pattern.pixel_integrals((rows, cols))
    offs, w = gauss_legendre_offsets(samples)
    w2 = np.outer(w, w).ravel()
    sx = np.tile(offs, samples)
    sy = np.repeat(offs, samples)
    out = np.empty((rows, cols))
    chunk = max(1, _MAX_SAMPLES_PER_CHUNK // (cols * samples * samples))
    for r0 in range(0, rows, chunk):
        r1 = min(rows, r0 + chunk)
        yc, xc = np.mgrid[r0:r1, 0:cols].astype(np.float64)
        Xc, Yc, A = inverse_map(displacement, xc, yc)
        # Samples start on the locally affine footprint of the pixel, then are solved exactly.
        a11, a12, a21, a22 = (a[..., None] for a in A)
        xs = xc[..., None] + sx
        ys = yc[..., None] + sy
        gX = Xc[..., None] + a11 * sx + a12 * sy
        gY = Yc[..., None] + a21 * sx + a22 * sy
        Xs, Ys, _ = inverse_map(displacement, xs, ys, guess=(gX, gY),
                                inverse_jacobian=(a11, a12, a21, a22))
        out[r0:r1] = pattern.weighted_texture(Xs, Ys, w2)
    return out


def to_digital(intensity: np.ndarray, *, bits: int | None = 8, noise_std: float = 0.0,
               photons_full_scale: float | None = None,
               seed: int | np.random.Generator | None = None) -> np.ndarray:
    """Sensor model: intensity in [0, 1] of full scale -> noisy, quantised image.

    ``noise_std`` is Gaussian read noise in grey levels of the output (DN); with
    ``photons_full_scale`` shot noise (Poisson) is added first. ``bits`` 8 -> uint8,
    16 -> uint16 (or 10/12 stored in uint16), None -> float64 in [0, 1] without quantisation.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    img = np.asarray(intensity, dtype=np.float64)
    if photons_full_scale:
        img = rng.poisson(np.clip(img, 0, None) * photons_full_scale) / photons_full_scale
    full = 1.0 if bits is None else float(2 ** int(bits) - 1)
    img = img * full
    if noise_std > 0:
        img = img + rng.normal(0.0, noise_std, img.shape)
    if bits is None:
        return img
    if not 1 <= int(bits) <= 16:
        raise InputError(f"bits must be between 1 and 16 (or None for float), got {bits}")
    dtype = np.uint8 if int(bits) <= 8 else np.uint16
    return np.clip(np.rint(img), 0, full).astype(dtype)


def render_speckle(pattern: SpecklePattern, shape: tuple[int, int], *,
                   displacement: DisplacementFn | None = None, noise_std: float = 0.0,
                   bits: int | None = 8, background: float = 0.1, contrast: float = 0.8,
                   samples: int = 3, photons_full_scale: float | None = None,
                   seed: int | np.random.Generator | None = None) -> np.ndarray:
    """A speckle image of ``shape`` (rows, cols), undeformed or deformed by ``displacement``.

    ``displacement(X, Y) -> (u, v)`` is any vectorised function of REFERENCE pixel coordinates;
    the current image at x shows the material at X with X + u(X) = x (solved to 1e-10 px).
    ``background`` and ``contrast`` are fractions of full scale; ``noise_std`` is in grey levels
    (DN) of the output; ``seed`` drives only the noise.
    """
    t = render_irradiance(pattern, shape, displacement=displacement, samples=samples)
    intensity = background + contrast * sensor_response(t)
    return to_digital(intensity, bits=bits, noise_std=noise_std,
                      photons_full_scale=photons_full_scale, seed=seed)


def pattern_quality(image: np.ndarray) -> dict:
    """Quality figures of a speckle image.

    ``mean_intensity_gradient`` (MIG, grey levels per pixel, central differences),
    ``speckle_size_px`` (twice the radius at which the normalised autocorrelation falls to 1/2,
    averaged over x and y), both as ``stereo_dic.core.tracking.pattern`` measures them (the
    same figures ``pattern_check`` reports), ``gaussian_radius_px`` (the a of exp(-r^2/a^2)
    such a speckle would have, ignoring pixel integration: r_half / sqrt(2 ln 2)), ``mean``,
    ``std``, ``saturated_fraction`` and ``dark_fraction`` (pixels at the ends of the range for
    integer images).
    """
    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 8:
        raise InputError("pattern_quality needs a 2D grey image of at least 8 x 8 pixels")
    f = img.astype(np.float64)
    gx, gy = gradients(f)
    mig = float(np.mean(np.hypot(gx, gy)))
    r_half = 0.5 * speckle_size(f)
    top = np.iinfo(img.dtype).max if np.issubdtype(img.dtype, np.integer) else None
    return {
        "mean_intensity_gradient": mig,
        "speckle_size_px": 2.0 * r_half,
        "gaussian_radius_px": r_half / math.sqrt(2.0 * math.log(2.0)),
        "mean": float(f.mean()),
        "std": float(f.std()),
        "saturated_fraction": float(np.mean(img >= top)) if top is not None else 0.0,
        "dark_fraction": float(np.mean(img <= 0)) if top is not None else 0.0,
    }
