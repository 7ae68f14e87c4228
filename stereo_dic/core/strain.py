"""Surface (3D) and 2D strain on an organized grid of points: a virtual strain gauge.

Method (both cases). Around every valid grid point a square window of ``window x window`` grid
points is taken. The reference positions ``X`` and the displacements ``u = x - X`` of the window's
valid points are fitted by least squares with a first- or second-order polynomial of the grid
offsets ``(dj, di)`` (columns, rows) from the centre point. The fitted polynomial's first
derivatives at the centre give the reference tangent vectors ``G = dX/d(j, i)`` and the
deformed ones ``g = G + du/d(j, i)``.

- 3D: the local reference frame at the point has its normal ``n`` along ``dX/di x dX/dj``
  (pointing towards the cameras for a grid laid out like the image, in both the ``specimen``
  and the camera frame), its x axis the given ``x_axis`` (the specimen frame's x) projected onto
  the tangent plane, and ``y = n x x``. With ``T = [x y]`` (3x2) the surface deformation gradient
  is ``F = g (T^T G)^-1`` (3x2: local reference tangent vectors -> deformed vectors).
- 2D: the frame is the image's (x right, y down) and ``F = g G^-1`` (2x2).

Then ``C = F^T F`` (2x2), the Green-Lagrange strain ``E = (C - I) / 2``, the principal strains
``e1 >= e2`` of the chosen measure with the direction angle of ``e1`` (radians, from local x
towards local y, in (-pi/2, pi/2]) and the von Mises equivalent
``(2/sqrt 3) sqrt(e1^2 + e1 e2 + e2^2)``.

Strain measures (``StrainSettings.measure``), all functions of the stretch ``U = sqrt(C)`` and
therefore objective (a rigid motion gives zero strain):
- ``green_lagrange`` (default): ``E = (C - I) / 2``;
- ``engineering``: the Biot (nominal) strain ``U - I``; principal values are the changes of length
  per original length;
- ``hencky``: the logarithmic strain ``ln U``.

Windows with fewer than ``min_valid_fraction`` of their points valid, or whose valid points do
not span the window well enough for the fit, give invalid results (NaN); there is no
extrapolation. The fit is computed for all points at once: every sum over a window is a
separable correlation of the grid with a fixed monomial kernel (``cv2.sepFilter2D``), so holes
need no separate slow path, and a small batched linear solve per point follows.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from stereo_dic.errors import InputError

MEASURES = ("green_lagrange", "engineering", "hencky")

# Basis monomials (power of dj, power of di) of the window fit, by order.
_BASIS = {
    1: ((0, 0), (1, 0), (0, 1)),
    2: ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)),
}
# A window's normal matrix (offsets scaled to [-1, 1], divided by the point count) must have a
# reciprocal condition number above this fraction of the full window's, else the point is
# invalid: the valid points would not span the window (e.g. a line of points).
_MIN_RELATIVE_RCOND = 1e-2


@dataclass(frozen=True)
class StrainSettings:
    """How strain is computed.

    window: odd number N, the fit uses the N x N grid points around each point (virtual gauge
        length (N - 1) x grid step).
    order: 1 (plane fit) or 2 (quadratic fit). In a full, symmetric window both give the same
        derivative at the centre (same noise, same averaging bias); in windows cut by holes or
        the grid's edge a plane fit is biased by strain gradients, the quadratic fit is not
        (at the cost of more noise there).
    measure: 'green_lagrange', 'engineering' (Biot, U - I) or 'hencky' (ln U).
    min_valid_fraction: a window with fewer valid points than this fraction of N x N gives NaN.
    smoothing_sigma: standard deviation, in grid points, of a Gaussian applied to the
        displacements (not the positions) before differentiation, normalised over valid points;
        0 = off (default). It widens the effective gauge and lowers the noise.
    temporal_frames: number of frames of a causal moving average of each point's displacement
        (used by ``StrainComputer``; 1 = off, the default). It lags behind fast changes by about
        (temporal_frames - 1) / 2 frames.
    """

    window: int = 15
    order: int = 1
    measure: str = "green_lagrange"
    min_valid_fraction: float = 0.6
    smoothing_sigma: float = 0.0
    temporal_frames: int = 1

    def __post_init__(self) -> None:
        if self.window < 3 or self.window % 2 == 0:
            raise InputError(f"strain window must be odd and >= 3, got {self.window}")
        if self.order not in _BASIS:
            raise InputError(f"strain fit order must be 1 or 2, got {self.order}")
        if self.order == 2 and self.window < 5:
            raise InputError("a second-order strain fit needs a window of at least 5 points")
        if self.measure not in MEASURES:
            raise InputError(f"strain measure must be one of {MEASURES}, got {self.measure!r}")
        if not 0.0 < self.min_valid_fraction <= 1.0:
            raise InputError("min_valid_fraction must be in (0, 1]")
        if self.smoothing_sigma < 0.0:
            raise InputError("smoothing_sigma must be >= 0 (0 turns smoothing off)")
        if self.temporal_frames < 1:
            raise InputError("temporal_frames must be >= 1 (1 turns temporal smoothing off)")


@dataclass(frozen=True)
class StrainResult:
    """Per-point strain, flat (N,) float64 arrays (NaN where not valid), ``valid`` bool.

    exx, eyy, exy: strain tensor of the chosen measure in the local frame (exy tensor shear,
    half the engineering shear angle); e1 >= e2 principal strains; angle: direction of e1 in
    radians from local x towards local y; von_mises: (2/sqrt 3) sqrt(e1^2 + e1 e2 + e2^2).
    """

    exx: np.ndarray
    eyy: np.ndarray
    exy: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    angle: np.ndarray
    von_mises: np.ndarray
    valid: np.ndarray

    def fields(self) -> dict[str, np.ndarray]:
        """The float fields by name (the PointCloud2 field names)."""
        return {name: getattr(self, name)
                for name in ("exx", "eyy", "exy", "e1", "e2", "angle", "von_mises")}


# ---------------------------------------------------------------------------------------------
# Input checks


def _check_grid(n: int, grid_shape: Sequence[int]) -> tuple[int, int]:
    if len(grid_shape) != 2:
        raise InputError(f"grid_shape must be (rows, cols), got {tuple(grid_shape)}")
    rows, cols = int(grid_shape[0]), int(grid_shape[1])
    if rows * cols != n:
        raise InputError(f"grid_shape {rows} x {cols} does not match {n} points")
    return rows, cols


def _as_points(a, n: int | None, dim: int, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != dim or (n is not None and arr.shape[0] != n):
        want = f"({n if n is not None else 'N'}, {dim})"
        raise InputError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


def _as_flat(a, n: int, name: str, dtype=np.float64) -> np.ndarray:
    arr = np.asarray(a, dtype=dtype).ravel()
    if arr.shape[0] != n:
        raise InputError(f"{name} must have {n} entries, got {arr.shape[0]}")
    return arr


# ---------------------------------------------------------------------------------------------
# The windowed least-squares fit


def _window_sum(image: np.ndarray, kx: np.ndarray, ky: np.ndarray) -> np.ndarray:
    """Correlation of a grid with a separable kernel; zeros outside the grid."""
    return cv2.sepFilter2D(image, cv2.CV_64F, kx, ky, borderType=cv2.BORDER_CONSTANT)


def _inverse_2x2(A: np.ndarray, det: np.ndarray) -> np.ndarray:
    """Inverses of (n, 2, 2) matrices with determinants ``det`` (none zero), written out:
    np.linalg.inv takes ~10x longer on a few thousand small matrices."""
    inv = np.empty_like(A)
    inv[:, 0, 0], inv[:, 1, 1] = A[:, 1, 1] / det, A[:, 0, 0] / det
    inv[:, 0, 1], inv[:, 1, 0] = -A[:, 0, 1] / det, -A[:, 1, 0] / det
    return inv


def _inverse_3x3(M: np.ndarray) -> np.ndarray:
    """Inverses of (n, 3, 3) matrices by the adjugate (NaN rows where singular)."""
    a, b, c = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
    d, e, f = M[:, 1, 0], M[:, 1, 1], M[:, 1, 2]
    g, h, k = M[:, 2, 0], M[:, 2, 1], M[:, 2, 2]
    adj = np.empty_like(M)
    adj[:, 0, 0], adj[:, 0, 1], adj[:, 0, 2] = e * k - f * h, c * h - b * k, b * f - c * e
    adj[:, 1, 0], adj[:, 1, 1], adj[:, 1, 2] = f * g - d * k, a * k - c * g, c * d - a * f
    adj[:, 2, 0], adj[:, 2, 1], adj[:, 2, 2] = d * h - e * g, b * g - a * h, a * e - b * d
    det = a * adj[:, 0, 0] + b * adj[:, 1, 0] + c * adj[:, 2, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        return adj / np.where(det != 0.0, det, np.nan)[:, None, None]


def _batched_inverse(M: np.ndarray) -> np.ndarray:
    """Inverses of (n, k, k) matrices; NaN for the (numerically) singular ones (the caller's
    condition test rejects the nearly singular)."""
    if M.shape[-1] == 3:  # first-order fits
        return _inverse_3x3(M)
    try:
        return np.linalg.inv(M)
    except np.linalg.LinAlgError:
        sv = np.linalg.svd(M, compute_uv=False)
        regular = sv[:, -1] > 1e-12 * sv[:, 0]
        out = np.full_like(M, np.nan)
        out[regular] = np.linalg.inv(M[regular])
        return out


def _reciprocal_condition(M: np.ndarray, Minv: np.ndarray) -> np.ndarray:
    """1 / (|M|_1 |M^-1|_1), cheap once the inverse is known; 0 for singular or non-finite."""
    norm = np.max(np.sum(np.abs(M), axis=-2), axis=-1)
    norm_inv = np.max(np.sum(np.abs(Minv), axis=-2), axis=-1)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        r = 1.0 / (norm * norm_inv)
    return np.where(np.isfinite(r), r, 0.0)


def window_gradients(channels: np.ndarray, mask: np.ndarray, *, window: int, order: int,
                     min_count: int) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares polynomial derivatives at the centre of every window.

    channels: (rows, cols, k) values (anything at masked-out points); mask: (rows, cols) bool.
    Returns (grad, ok): grad (rows, cols, k, 2) with d/dj (along columns) and d/di (along rows)
    per grid step, NaN where not ok; ok (rows, cols) bool: centre valid, at least ``min_count``
    valid points in the window and a well-conditioned fit.
    """
    rows, cols, k = channels.shape
    if rows == 0 or cols == 0:
        return np.full((rows, cols, k, 2), np.nan), np.zeros((rows, cols), dtype=bool)
    half = window // 2
    s = np.arange(-half, half + 1, dtype=np.float64) / half  # offsets scaled to [-1, 1]
    basis = _BASIS[order]
    nb = len(basis)
    m = mask.astype(np.float64)
    values = np.where(mask[..., None], channels, 0.0)

    moments: dict[tuple[int, int], np.ndarray] = {}
    for p1, q1 in basis:
        for p2, q2 in basis:
            key = (p1 + p2, q1 + q2)
            if key not in moments:
                moments[key] = _window_sum(m, s ** key[0], s ** key[1])
    count = np.rint(moments[(0, 0)])
    ok = mask & (count >= min_count)

    rhs = np.empty((rows, cols, nb, k))
    for a, (p, q) in enumerate(basis):
        for c in range(k):
            rhs[..., a, c] = _window_sum(values[..., c], s ** p, s ** q)

    grad = np.full((rows, cols, k, 2), np.nan)
    # Full windows share one normal matrix: its inverse's rows 1 and 2 (the linear
    # coefficients = the derivatives at the centre) are computed once.
    M_full = _full_window_normal_matrix(s, basis) * window ** 2
    full = ok & (count == window ** 2)
    M_full_inv = np.linalg.inv(M_full)
    coef_rows = M_full_inv[1:3, :]
    grad[full] = np.einsum("ab,nbk->nka", coef_rows, rhs[full])
    # Windows with holes or cut by the grid's edge: one small solve each, if well-conditioned.
    idx = np.nonzero(ok & ~full)
    if idx[0].size:
        M = np.empty((idx[0].size, nb, nb))
        for a, (p1, q1) in enumerate(basis):
            for b, (p2, q2) in enumerate(basis):
                M[:, a, b] = moments[(p1 + p2, q1 + q2)][idx]
        Minv = _batched_inverse(M)
        good = _reciprocal_condition(M, Minv) >= _MIN_RELATIVE_RCOND * _reciprocal_condition(
            M_full, M_full_inv)
        ok[idx[0][~good], idx[1][~good]] = False
        idx = (idx[0][good], idx[1][good])
        coef = Minv[good][:, 1:3, :] @ rhs[idx]  # (n, 2, k)
        grad[idx] = np.swapaxes(coef, 1, 2)
    return grad / half, ok  # back from offsets scaled to [-1, 1] to grid steps


def _full_window_normal_matrix(s: np.ndarray, basis) -> np.ndarray:
    """Normal matrix of a window without holes, divided by its point count."""
    dj, di = np.meshgrid(s, s)
    A = np.stack([dj.ravel() ** p * di.ravel() ** q for p, q in basis], axis=-1)
    return A.T @ A / A.shape[0]


def _smooth_displacements(disp: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing normalised over the valid points (holes do not pull values to 0)."""
    if sigma <= 0.0:
        return disp
    size = 2 * int(np.ceil(3.0 * sigma)) + 1
    g = cv2.getGaussianKernel(size, sigma, cv2.CV_64F).ravel()
    m = mask.astype(np.float64)
    weight = _window_sum(m, g, g)
    out = np.empty_like(disp)
    for c in range(disp.shape[-1]):
        out[..., c] = _window_sum(np.where(mask, disp[..., c], 0.0), g, g) / np.maximum(
            weight, 1e-300)
    return out


# ---------------------------------------------------------------------------------------------
# From the deformation gradient to the strain measures


def _principal(d11: np.ndarray, d22: np.ndarray, d12: np.ndarray):
    """Eigenvalues (larger first) of [[d11, d12], [d12, d22]]; angle of the larger one's axis."""
    mean = 0.5 * (d11 + d22)
    radius = np.hypot(0.5 * (d11 - d22), d12)
    angle = 0.5 * np.arctan2(2.0 * d12, d11 - d22)
    return mean + radius, mean - radius, angle


def strain_from_metric(c_minus_i: np.ndarray, measure: str) -> tuple[np.ndarray, ...]:
    """(exx, eyy, exy, e1, e2, angle) from C - I, shape (..., 2, 2), for the chosen measure."""
    d11, d22, d12 = c_minus_i[..., 0, 0], c_minus_i[..., 1, 1], c_minus_i[..., 0, 1]
    l1, l2, angle = _principal(d11, d22, d12)  # eigenvalues of C - I
    if measure == "green_lagrange":
        exx, eyy, exy = 0.5 * d11, 0.5 * d22, 0.5 * d12
        return exx, eyy, exy, 0.5 * l1, 0.5 * l2, angle
    with np.errstate(invalid="ignore", divide="ignore"):
        if measure == "engineering":
            # sqrt(1 + l) - 1 written without cancellation for small l.
            e1, e2 = l1 / (np.sqrt(1.0 + l1) + 1.0), l2 / (np.sqrt(1.0 + l2) + 1.0)
        else:  # hencky
            e1, e2 = 0.5 * np.log1p(l1), 0.5 * np.log1p(l2)
    c, s = np.cos(angle), np.sin(angle)
    exx = e1 * c * c + e2 * s * s
    eyy = e1 * s * s + e2 * c * c
    exy = (e1 - e2) * c * s
    return exx, eyy, exy, e1, e2, angle


def von_mises(e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
    """Equivalent strain (2/sqrt 3) sqrt(e1^2 + e1 e2 + e2^2) (incompressible, e3 = -(e1+e2))."""
    return 2.0 / np.sqrt(3.0) * np.sqrt(e1 * e1 + e1 * e2 + e2 * e2)


def _result(c_minus_i: np.ndarray, ok: np.ndarray, measure: str) -> StrainResult:
    n = ok.size
    out = {name: np.full(n, np.nan) for name in ("exx", "eyy", "exy", "e1", "e2", "angle")}
    if np.any(ok):
        values = strain_from_metric(c_minus_i[ok], measure)
        for name, v in zip(("exx", "eyy", "exy", "e1", "e2", "angle"), values, strict=True):
            out[name][ok] = v
    ok = ok & np.isfinite(out["e1"]) & np.isfinite(out["e2"])
    for v in out.values():
        v[~ok] = np.nan
    return StrainResult(**out, von_mises=von_mises(out["e1"], out["e2"]), valid=ok)


# ---------------------------------------------------------------------------------------------
# Public entry points


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(norm, 1e-300), norm[..., 0]


def surface_strain(ref_xyz, cur_xyz, valid, grid_shape: Sequence[int], *,
                   settings: StrainSettings | None = None,
                   x_axis: Sequence[float] = (1.0, 0.0, 0.0),
                   normal_hint: Sequence[float] | None = None) -> StrainResult:
    """Membrane strain of a deforming surface sampled on an organized grid.

    ref_xyz, cur_xyz: (N, 3) reference and current positions (any length unit, e.g. metres;
    NaN where unknown) of the same material points, row-major on ``grid_shape`` = (rows, cols)
    laid out like the image (columns along image x, rows along image y). valid: (N,) flags.
    x_axis: direction whose projection onto the tangent plane is the local x axis (the specimen
    frame's x). normal_hint: if given, normals are flipped to point along it; by default they
    point along dX/drow x dX/dcol, i.e. towards the cameras.
    """
    settings = settings or StrainSettings()
    ref = _as_points(ref_xyz, None, 3, "ref_xyz")
    n = ref.shape[0]
    cur = _as_points(cur_xyz, n, 3, "cur_xyz")
    rows, cols = _check_grid(n, grid_shape)
    ok = (_as_flat(valid, n, "valid", bool) & np.all(np.isfinite(ref), axis=1)
          & np.all(np.isfinite(cur), axis=1))
    G, g, ok = _fit_tangents(ref, cur, ok, rows, cols, settings)

    a, b = G[:, :, 0], G[:, :, 1]  # dX/dcol, dX/drow
    normal, _ = _unit(np.cross(b, a))
    if normal_hint is not None:
        flip = normal @ np.asarray(normal_hint, dtype=np.float64) < 0.0
        normal[flip] *= -1.0
    xa = np.asarray(x_axis, dtype=np.float64).reshape(3)
    ex, ex_norm = _unit(xa - (normal @ xa)[:, None] * normal)
    # Where x_axis is (nearly) the normal, fall back to the grid's column direction.
    fallback = ex_norm < 1e-6 * max(np.linalg.norm(xa), 1e-300)
    if np.any(fallback):
        ex[fallback] = _unit(a[fallback] - np.sum(a[fallback] * normal[fallback], axis=1,
                                                  keepdims=True) * normal[fallback])[0]
    ey = np.cross(normal, ex)
    T = np.stack([ex, ey], axis=2)  # (n, 3, 2)
    A = np.swapaxes(T, 1, 2) @ G  # (n, 2, 2) local coordinates of the reference tangents
    return _strain_from_gradients(A, g, ok, settings.measure, n)


def strain_2d(points, u, v, valid, grid_shape: Sequence[int], *,
              settings: StrainSettings | None = None, scale: float = 1.0) -> StrainResult:
    """2D strain of a one-camera job on the image grid, in the image frame (x right, y down).

    points: (N, 2) reference pixel positions; u, v: (N,) pixel displacements; valid: (N,).
    scale: metres per pixel (strain is dimensionless; it only scales lengths consistently).
    """
    settings = settings or StrainSettings()
    pts = _as_points(points, None, 2, "points")
    n = pts.shape[0]
    disp = np.stack([_as_flat(u, n, "u"), _as_flat(v, n, "v")], axis=1)
    rows, cols = _check_grid(n, grid_shape)
    ok = (_as_flat(valid, n, "valid", bool) & np.all(np.isfinite(pts), axis=1)
          & np.all(np.isfinite(disp), axis=1))
    G, g, ok = _fit_tangents(pts * scale, (pts + disp) * scale, ok, rows, cols, settings)
    return _strain_from_gradients(G, g, ok, settings.measure, n)


def strain_2d_central_differences(points, u, v, valid, grid_shape: Sequence[int], *,
                                  measure: str = "green_lagrange",
                                  scale: float = 1.0) -> StrainResult:
    """2D strain by central differences of neighbouring grid points ([Rig-fault thesis], Eq. 14).

    The displacement gradient is (s[i, j+1] - s[i, j-1]) / (x[i, j+1] - x[i, j-1]) along columns
    and likewise along rows; Eq. 14 is its linearisation (exx = du/dx, eyy = dv/dy); here the
    same measures as ``strain_2d`` follow from F = I + grad u. Points whose four neighbours are
    not all valid (holes, the grid's edge) are invalid. No smoothing: the noisiest option,
    for comparison.
    """
    if measure not in MEASURES:
        raise InputError(f"strain measure must be one of {MEASURES}, got {measure!r}")
    pts = _as_points(points, None, 2, "points")
    n = pts.shape[0]
    rows, cols = _check_grid(n, grid_shape)
    disp = np.stack([_as_flat(u, n, "u"), _as_flat(v, n, "v")], axis=1)
    ok = (_as_flat(valid, n, "valid", bool) & np.all(np.isfinite(pts), axis=1)
          & np.all(np.isfinite(disp), axis=1)).reshape(rows, cols)
    X = (pts * scale).reshape(rows, cols, 2)
    Ux = (disp * scale).reshape(rows, cols, 2)

    def diff(a: np.ndarray, axis: int) -> np.ndarray:
        out = np.full(a.shape, np.nan)
        sl = [slice(None)] * 2
        lo, hi, mid = list(sl), list(sl), list(sl)
        lo[axis], hi[axis], mid[axis] = slice(None, -2), slice(2, None), slice(1, -1)
        out[tuple(mid)] = a[tuple(hi)] - a[tuple(lo)]
        return out

    Xm = np.where(ok[..., None], X, np.nan)
    Um = np.where(ok[..., None], Ux, np.nan)
    G = np.stack([diff(Xm, 1), diff(Xm, 0)], axis=-1).reshape(n, 2, 2)
    H = np.stack([diff(Um, 1), diff(Um, 0)], axis=-1).reshape(n, 2, 2)
    good = ok.ravel() & np.all(np.isfinite(G), axis=(1, 2)) & np.all(np.isfinite(H),
                                                                      axis=(1, 2))
    return _strain_from_gradients(G[good], G[good] + H[good], good, measure, n)


def _fit_tangents(ref: np.ndarray, cur: np.ndarray, ok: np.ndarray, rows: int, cols: int,
                  settings: StrainSettings):
    """Reference and current tangent vectors (n_ok, d, 2) at the points where the fit is good."""
    d = ref.shape[1]
    mask = ok.reshape(rows, cols)
    origin = np.mean(ref[ok], axis=0) if np.any(ok) else np.zeros(d)
    # Fit positions relative to their centroid and displacements separately: small numbers,
    # no cancellation, and a rigid motion changes only the displacement channels linearly.
    X = np.where(ok[:, None], ref - origin, 0.0).reshape(rows, cols, d)
    U = np.where(ok[:, None], cur - ref, 0.0).reshape(rows, cols, d)
    U = _smooth_displacements(U, mask, settings.smoothing_sigma)
    min_count = int(np.ceil(settings.min_valid_fraction * settings.window ** 2 - 1e-9))
    grad, good = window_gradients(np.concatenate([X, U], axis=2), mask, window=settings.window,
                                  order=settings.order, min_count=min_count)
    good = good.ravel()
    grad = grad.reshape(rows * cols, 2 * d, 2)[good]
    G = grad[:, :d, :]
    return G, G + grad[:, d:, :], good


def _strain_from_gradients(A: np.ndarray, g: np.ndarray, ok: np.ndarray, measure: str,
                           n: int) -> StrainResult:
    """F = g A^-1 for the ok points, then C - I and the strain measures; A (m, 2, 2)."""
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    scale = np.sum(A * A, axis=(1, 2))
    regular = np.abs(det) > 1e-12 * scale
    Ainv = np.full_like(A, np.nan)
    Ainv[regular] = _inverse_2x2(A[regular], det[regular])
    F = g @ Ainv
    CmI = np.full((n, 2, 2), np.nan)
    CmI[ok] = np.swapaxes(F, 1, 2) @ F - np.eye(2)
    ok = ok.copy()
    ok[ok] = regular
    return _result(CmI, ok, measure)


class StrainComputer:
    """Strain over a sequence of frames, with the optional temporal smoothing of the settings.

    Holds the last ``temporal_frames`` displacement fields; per point the average is taken over
    the frames in which it was valid. Call ``reset()`` when the reference changes.
    """

    def __init__(self, settings: StrainSettings | None = None) -> None:
        self.settings = settings or StrainSettings()
        self._history: deque[tuple[np.ndarray, np.ndarray]] = deque(
            maxlen=self.settings.temporal_frames)

    def reset(self) -> None:
        self._history.clear()

    def _average(self, disp: np.ndarray, ok: np.ndarray) -> np.ndarray:
        if self.settings.temporal_frames == 1:
            return disp
        if self._history and self._history[-1][0].shape != disp.shape:
            self._history.clear()
        self._history.append((np.where(ok[:, None], disp, 0.0), ok.astype(np.float64)))
        total = sum(h[0] for h in self._history)
        weight = sum(h[1] for h in self._history)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(ok[:, None], total / weight[:, None], np.nan)

    def surface(self, ref_xyz, cur_xyz, valid, grid_shape: Sequence[int], *,
                x_axis: Sequence[float] = (1.0, 0.0, 0.0),
                normal_hint: Sequence[float] | None = None) -> StrainResult:
        ref = np.asarray(ref_xyz, dtype=np.float64)
        cur = np.asarray(cur_xyz, dtype=np.float64)
        ok = np.asarray(valid, dtype=bool).ravel() & np.all(np.isfinite(ref - cur), axis=1)
        disp = self._average(cur - ref, ok)
        return surface_strain(ref, ref + disp, ok, grid_shape, settings=self.settings,
                              x_axis=x_axis, normal_hint=normal_hint)

    def planar(self, points, u, v, valid, grid_shape: Sequence[int], *,
               scale: float = 1.0) -> StrainResult:
        disp = np.stack([np.asarray(u, dtype=np.float64).ravel(),
                         np.asarray(v, dtype=np.float64).ravel()], axis=1)
        ok = np.asarray(valid, dtype=bool).ravel() & np.all(np.isfinite(disp), axis=1)
        disp = self._average(disp, ok)
        return strain_2d(points, disp[:, 0], disp[:, 1], ok, grid_shape,
                         settings=self.settings, scale=scale)
