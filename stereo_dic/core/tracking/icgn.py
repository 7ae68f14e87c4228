"""Inverse-compositional Gauss-Newton (IC-GN) subset matching on the ZNSSD criterion.

For a reference subset f around an integer centre and the current image g, the zero-normalised
SSD  C = sum(((f - f_m) / df - (g(W(x; p)) - g_m) / dg)^2)  is minimised over the warp p
(ZNCC = 1 - C / 2; invariant to g -> a g + b). The inverse-compositional update (Pan et al.
2013) keeps the steepest-descent images and the Hessian on the reference, so they are computed
once per reference subset:
    dp = -H^-1 sum(sd^T ((f - f_m) - df / dg (g - g_m))),   W(p) <- W(p) o W(dp)^-1.
The Levenberg-Marquardt variant ([Nguyen thesis], Appendix A) damps the same normal equations,
N'_ii = (1 + lambda) N_ii, and accepts a step only when C falls.

Warp parameters, 12 per point, relative to the subset centre (dx, dy in pixels):
    u(dx, dy) = u + ux dx + uy dy + uxx dx^2 / 2 + uxy dx dy + uyy dy^2 / 2   (same for v)
    p = [u, ux, uy, uxx, uxy, uyy, v, vx, vy, vxx, vxy, vyy]
First order (affine) uses [u, ux, uy, v, vx, vy] and keeps the rest 0. Composition uses the
6 x 6 matrix form of the quadratic warp acting on (x^2, xy, y^2, x, y, 1) (Gao et al. 2015),
exact for affine warps.

Status codes per point: OK, NOT_CONVERGED (iteration cap), LEFT_IMAGE (the warped subset left
the prepared image region), FLAT (no contrast in the target), BAD_REFERENCE (flat reference).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from stereo_dic.core.tracking.interpolation import (
    FAST,
    node_gradients,
    prepare_image,
    row_values,
    row_weights,
)
from stereo_dic.core.tracking.parallel import chunks, run_parallel
from stereo_dic.errors import InputError

OK = 0
NOT_CONVERGED = 1
LEFT_IMAGE = 2
FLAT = 3
BAD_REFERENCE = 4
NOT_TRIED = 5

FIRST_ORDER_INDEX = np.array([0, 1, 2, 6, 7, 8], dtype=np.int64)
SOLVER_CODE = {"icgn": 0, "lm": 1}
ORDER_CODE = {"affine": 1, "quadratic": 2}


@njit(cache=True, nogil=True)
def _copy(src, dst, n):
    """dst[:n] = src[:n] as a plain loop (a slice assignment compiles numba's shape-mismatch
    error formatting, seconds of compile time for nothing)."""
    for i in range(n):
        dst[i] = src[i]


@njit(cache=True)
def _warp_matrix(p, M):
    """6 x 6 matrix of the quadratic warp acting on q = (x^2, xy, y^2, x, y, 1)."""
    A1, A2, A3 = 0.5 * p[3], p[4], 0.5 * p[5]
    A4, A5, A6 = 1.0 + p[1], p[2], p[0]
    B1, B2, B3 = 0.5 * p[9], p[10], 0.5 * p[11]
    B4, B5, B6 = p[7], 1.0 + p[8], p[6]
    M[0, 0] = A4 * A4 + 2 * A6 * A1
    M[0, 1] = 2 * A4 * A5 + 2 * A6 * A2
    M[0, 2] = A5 * A5 + 2 * A6 * A3
    M[0, 3] = 2 * A6 * A4
    M[0, 4] = 2 * A6 * A5
    M[0, 5] = A6 * A6
    M[1, 0] = A4 * B4 + A6 * B1 + B6 * A1
    M[1, 1] = A4 * B5 + A5 * B4 + A6 * B2 + B6 * A2
    M[1, 2] = A5 * B5 + A6 * B3 + B6 * A3
    M[1, 3] = A6 * B4 + B6 * A4
    M[1, 4] = A6 * B5 + B6 * A5
    M[1, 5] = A6 * B6
    M[2, 0] = B4 * B4 + 2 * B6 * B1
    M[2, 1] = 2 * B4 * B5 + 2 * B6 * B2
    M[2, 2] = B5 * B5 + 2 * B6 * B3
    M[2, 3] = 2 * B6 * B4
    M[2, 4] = 2 * B6 * B5
    M[2, 5] = B6 * B6
    M[3, 0], M[3, 1], M[3, 2], M[3, 3], M[3, 4], M[3, 5] = A1, A2, A3, A4, A5, A6
    M[4, 0], M[4, 1], M[4, 2], M[4, 3], M[4, 4], M[4, 5] = B1, B2, B3, B4, B5, B6
    M[5, :] = 0.0
    M[5, 5] = 1.0


@njit(cache=True)
def _invert(A, out):
    """Gauss-Jordan inverse with partial pivoting; False if singular. A is overwritten."""
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = 1.0 if i == j else 0.0
    for c in range(n):
        piv = c
        best = abs(A[c, c])
        for r in range(c + 1, n):
            if abs(A[r, c]) > best:
                best = abs(A[r, c])
                piv = r
        if best < 1e-300:
            return False
        if piv != c:
            for j in range(n):
                A[c, j], A[piv, j] = A[piv, j], A[c, j]
                out[c, j], out[piv, j] = out[piv, j], out[c, j]
        d = 1.0 / A[c, c]
        for j in range(n):
            A[c, j] *= d
            out[c, j] *= d
        for r in range(n):
            if r != c and A[r, c] != 0.0:
                f = A[r, c]
                for j in range(n):
                    A[r, j] -= f * A[c, j]
                    out[r, j] -= f * out[c, j]
    return True


@njit(cache=True)
def shift_warp(p, ex, ey, out):
    """The same quadratic warp expanded about a point (ex, ey) away (Taylor re-expansion)."""
    for b in (0, 6):
        u, ux, uy, uxx, uxy, uyy = p[b], p[b + 1], p[b + 2], p[b + 3], p[b + 4], p[b + 5]
        out[b] = u + ux * ex + uy * ey + 0.5 * uxx * ex * ex + uxy * ex * ey + 0.5 * uyy * ey * ey
        out[b + 1] = ux + uxx * ex + uxy * ey
        out[b + 2] = uy + uxy * ex + uyy * ey
        out[b + 3] = uxx
        out[b + 4] = uxy
        out[b + 5] = uyy


@njit(cache=True)
def _fits(p, xc, yc, h, rows, cols):
    """True when the whole warped subset leaves room for the interpolation stencil.

    The affine part is extreme at the corners; the quadratic part is bounded anywhere on the
    subset by h^2 (|u_xx| / 2 + |u_xy| + |u_yy| / 2). (Testing only corners and edge
    midpoints missed the bulge of an absurd quadratic guess between them: reads outside the
    coefficients, a segfault.) NaN or inf parameters fail every comparison: False.
    """
    hh = float(h) * h
    qx = hh * (0.5 * abs(p[3]) + abs(p[4]) + 0.5 * abs(p[5]))
    qy = hh * (0.5 * abs(p[9]) + abs(p[10]) + 0.5 * abs(p[11]))
    for a in (-1, 1):
        for c in (-1, 1):
            dx = a * h
            dy = c * h
            x = xc + dx + p[0] + p[1] * dx + p[2] * dy
            y = yc + dy + p[6] + p[7] * dx + p[8] * dy
            if not (x - qx >= 1.5 and y - qy >= 1.5 and x + qx < cols - 2.5
                    and y + qy < rows - 2.5):
                return False
    return True


@njit(cache=True, nogil=True)
def subset_moments(idx, ref, gxr, gyr, rox, roy, cx, cy, h, mono, nb, hmom, smom, fmom, fsum):
    """Per point: sums over the subset of g_a g_b m_k (a, b in x, y; m_k the monomials
    dx^p dy^q in ``mono``), of g_a m_k and g_a f m_k for the first ``nb`` monomials, and of
    f, f^2. The Hessian and the one-pass residual terms are assembled from them in numpy.
    """
    K = mono.shape[1]
    for t in range(idx.shape[0]):
        k = idx[t]
        for a in range(3):
            for m in range(K):
                hmom[k, a, m] = 0.0
        for a in range(2):
            for m in range(nb):
                smom[k, a, m] = 0.0
                fmom[k, a, m] = 0.0
        s1 = 0.0
        s2 = 0.0
        pix = 0
        for j in range(-h, h + 1):
            r = cy[k] - roy + j
            for i in range(-h, h + 1):
                c = cx[k] - rox + i
                f = float(ref[r, c])
                gx = float(gxr[r, c])
                gy = float(gyr[r, c])
                s1 += f
                s2 += f * f
                xx = gx * gx
                xy = gx * gy
                yy = gy * gy
                for m in range(K):
                    w = mono[pix, m]
                    hmom[k, 0, m] += xx * w
                    hmom[k, 1, m] += xy * w
                    hmom[k, 2, m] += yy * w
                for m in range(nb):
                    w = mono[pix, m]
                    smom[k, 0, m] += gx * w
                    smom[k, 1, m] += gy * w
                    fmom[k, 0, m] += gx * f * w
                    fmom[k, 1, m] += gy * f * w
                pix += 1
        fsum[k, 0] = s1
        fsum[k, 1] = s2


def _basis(order: int) -> list[tuple[int, int, float]]:
    """Shape-function basis per displacement component: (power of dx, power of dy, factor)."""
    first = [(0, 0, 1.0), (1, 0, 1.0), (0, 1, 1.0)]
    return first if order == 1 else first + [(2, 0, 0.5), (1, 1, 1.0), (0, 2, 0.5)]


def reference_cache(ref: np.ndarray, gxr: np.ndarray, gyr: np.ndarray, rox: int, roy: int,
                    cx: np.ndarray, cy: np.ndarray, h: int, order: int, store_inverse: bool
                    ) -> tuple[np.ndarray, ...]:
    """Per-point reference data: mean, norm sqrt(sum (f - f_m)^2), Hessian (or its inverse),
    sum(sd) and sum(sd (f - f_m)) for the one-pass residual, sums of squared gradients, and
    whether the subset has enough contrast to be matched.

    The Hessian blocks sum g_a g_b B_p B_q over the subset (B = [1, dx, dy] or
    [1, dx, dy, dx^2/2, dx dy, dy^2/2]); each B_p B_q is a factor times one monomial, so one
    numba pass collects the monomial moments and numpy assembles the matrices.
    """
    n = cx.shape[0]
    size = 2 * h + 1
    basis = _basis(order)
    q = len(basis)
    P = 2 * q
    degree = 2 if order == 1 else 4
    monos = [(a, d - a) for d in range(degree + 1) for a in range(d, -1, -1)]
    where = {m: i for i, m in enumerate(monos)}
    jj, ii = np.mgrid[-h:h + 1, -h:h + 1].astype(np.float64)
    ii, jj = ii.ravel(), jj.ravel()
    mono = np.ascontiguousarray(np.column_stack([ii ** a * jj ** b for a, b in monos]))
    nb = len([m for m in monos if m[0] + m[1] <= (1 if order == 1 else 2)])
    todo = np.nonzero(cx >= 0)[0]
    hmom = np.zeros((n, 3, len(monos)))
    smom = np.zeros((n, 2, nb))
    fmom = np.zeros((n, 2, nb))
    fsum = np.zeros((n, 2))
    run_parallel(subset_moments, [(part, ref, gxr, gyr, rox, roy, cx, cy, h, mono, nb, hmom,
                                   smom, fmom, fsum) for part in chunks(todo)])
    area = size * size
    fm = fsum[:, 0] / area
    var = np.maximum(fsum[:, 1] - area * fm * fm, 0.0)
    # Index and factor of B_p B_q, and of B_p alone, in the monomial lists.
    pq_idx = np.array([[where[(bp[0] + bq[0], bp[1] + bq[1])] for bq in basis] for bp in basis])
    pq_fac = np.array([[bp[2] * bq[2] for bq in basis] for bp in basis])
    p_idx = np.array([where[(bp[0], bp[1])] for bp in basis])
    p_fac = np.array([bp[2] for bp in basis])
    H = np.empty((n, P, P))
    H[:, :q, :q] = hmom[:, 0][:, pq_idx] * pq_fac
    H[:, :q, q:] = hmom[:, 1][:, pq_idx] * pq_fac
    H[:, q:, :q] = np.transpose(H[:, :q, q:], (0, 2, 1))
    H[:, q:, q:] = hmom[:, 2][:, pq_idx] * pq_fac
    sds = np.concatenate([smom[:, 0][:, p_idx] * p_fac, smom[:, 1][:, p_idx] * p_fac], axis=1)
    sdf = np.concatenate([fmom[:, 0][:, p_idx] * p_fac, fmom[:, 1][:, p_idx] * p_fac], axis=1)
    sdf -= fm[:, None] * sds
    sgx = H[:, 0, 0].copy()
    sgy = H[:, q, q].copy()
    ok = np.zeros(n, dtype=bool)
    ok[todo] = (var[todo] > 1e-6 * area) & (sgx[todo] > 0) & (sgy[todo] > 0)
    # Conditioning of the scaled Hessian: the diagonal-normalised matrix's smallest eigenvalue.
    idx = np.nonzero(ok)[0]
    if idx.size:
        d = np.sqrt(np.einsum("nii->ni", H[idx]))
        Hn = H[idx] / (d[:, :, None] * d[:, None, :])
        ok[idx] = np.linalg.eigvalsh(Hn)[:, 0] > 1e-10
    hmat = H
    if store_inverse:
        idx = np.nonzero(ok)[0]
        hmat = np.zeros_like(H)
        if idx.size:
            hmat[idx] = np.linalg.inv(H[idx])
    return fm, np.sqrt(var), hmat, sds, sdf, sgx, sgy, ok


@njit(cache=True, nogil=True)
def workspace(h):
    """Scratch arrays of one thread's IC-GN calls for subsets of half-size ``h``: per sample of
    a subset row its 8 interpolation weights (x then y, float32), stencil corner and fraction
    (tx, ty), grey value, column offset -h .. h; vectors and matrices of the update step.
    Allocated once per kernel call, not per point (a dozen small allocations per point cost
    ~1 us)."""
    n = 2 * h + 1
    offsets = np.empty(n)
    for t in range(n):
        offsets[t] = t - h
    return (np.empty((8, n), np.float32), np.empty(n, np.int32), np.empty((2, n)),
            np.empty(n), np.empty((8, 12)), np.empty((5, 6, 6)), np.empty((2, 12, 12)),
            offsets)


@njit(cache=True, nogil=True, fastmath=FAST, inline="always")
def _row_positions(p, x0, y0, j, h, order, cols, offsets, T, IA):
    """Sample positions of subset row j, (x0, y0) its centre column's position for the
    affine part: x = x0 + (1 + u_x) i (+ u_xx i^2 / 2 + u_xy i j + u_yy j^2 / 2), likewise y,
    i = -h .. h; their fractions (tx, ty) into T, the flat index of the 4 x 4 stencil corner
    into IA.

    np.floor keeps the value a float (math.floor returns an int, whose conversion stops the
    loop from vectorising: ~3x slower); i comes from the float ``offsets`` for the same
    reason."""
    n = 2 * h + 1
    c = float(cols)
    ax = 1.0 + p[1]
    ay = p[7]
    if order == 2:  # the row's constant terms and the i-linear ones folded in
        x0 += 0.5 * p[5] * j * j
        y0 += 0.5 * p[11] * j * j
    bx = 0.0 if order == 1 else p[4] * j
    by = 0.0 if order == 1 else p[10] * j
    qx = 0.0 if order == 1 else 0.5 * p[3]
    qy = 0.0 if order == 1 else 0.5 * p[9]
    for t in range(n):
        i = offsets[t]
        x = x0 + i * (ax + bx + qx * i)
        y = y0 + i * (ay + by + qy * i)
        fx = np.floor(x)
        fy = np.floor(y)
        T[0, t] = x - fx
        T[1, t] = y - fy
        IA[t] = np.int32((fy - 1.0) * c + (fx - 1.0))


@njit(cache=True, nogil=True)
def _compose_affine(p, d):
    """p <- W(p) o W(d)^-1 for affine warps (closed form of the 3 x 3 matrices); False if
    W(d) is singular. d in compressed order [u, ux, uy, v, vx, vy]."""
    a11, a12, a21, a22 = 1.0 + d[1], d[2], d[4], 1.0 + d[5]
    det = a11 * a22 - a12 * a21
    if not abs(det) > 1e-300:
        return False
    i11, i12, i21, i22 = a22 / det, -a12 / det, -a21 / det, a11 / det
    tu = -(i11 * d[0] + i12 * d[3])
    tv = -(i21 * d[0] + i22 * d[3])
    b11, b12, b21, b22 = 1.0 + p[1], p[2], p[7], 1.0 + p[8]
    u = b11 * tu + b12 * tv + p[0]
    v = b21 * tu + b22 * tv + p[6]
    p[1] = b11 * i11 + b12 * i21 - 1.0
    p[2] = b11 * i12 + b12 * i22
    p[7] = b21 * i11 + b22 * i21
    p[8] = b21 * i12 + b22 * i22 - 1.0
    p[0] = u
    p[6] = v
    return True


@njit(cache=True, nogil=True)
def _compose_quadratic(p, d12, M6):
    """p <- W(p) o W(d12)^-1 through the 6 x 6 matrix form; False if W(d12) is singular."""
    M, Md, Mi, q = M6[0], M6[1], M6[2], M6[3, 0]
    _warp_matrix(p, M)
    _warp_matrix(d12, Md)
    if not _invert(Md, Mi):
        return False
    for base6, row in ((0, 3), (6, 4)):
        for c2 in range(6):
            s = 0.0
            for m in range(6):
                s += M[row, m] * Mi[m, c2]
            q[c2] = s
        # Row (x^2, xy, y^2, x, y, 1) -> parameters.
        p[base6] = q[5]
        p[base6 + 1] = q[3] - (1.0 if base6 == 0 else 0.0)
        p[base6 + 2] = q[4] - (1.0 if base6 == 6 else 0.0)
        p[base6 + 3] = 2.0 * q[0]
        p[base6 + 4] = q[1]
        p[base6 + 5] = 2.0 * q[2]
    return True


@njit(cache=True, nogil=True, fastmath=FAST)
def solve_point(p, fref, fgx, fgy, rbase, rstride, cx, cy, fm, fnorm, hm, sds, sdf, coef, tox,
                toy, h, order, mode, solver, max_iter, tol, ws):
    """Refine warp ``p`` (12,) of one subset in place; returns (zncc, iterations, status).

    One pass over the subset per iteration: with e = (f - f_m) - s (g - g_m), s = df / dg,
    b = sum(sd e) = F - s (G - g_m S) where F = sum(sd (f - f_m)) and S = sum(sd) are cached
    per reference subset (``sdf``, ``sds``) and G = sum(sd g) is accumulated while sampling;
    ZNCC = sum((f - f_m) g) / (df dg). No buffer of warped grey values is needed beyond one
    subset row: each row is sampled in three vectorisable steps (positions, weights, values)
    and then accumulated. Reference grey values and gradients: the flat arrays ``fref``,
    ``fgx``, ``fgy``, the subset's top-left at ``rbase``, rows ``rstride`` apart (see
    ``ReferenceSubsets``). ``ws``: the thread's ``workspace(h)``.
    """
    W, IA, T, GV, vec, M6, mats, offsets = ws
    P = 6 if order == 1 else 12
    n = 2 * h + 1
    rows, cols = coef.shape
    flat = coef.ravel()
    xc = float(cx - tox)
    yc = float(cy - toy)
    area = n * n
    b, G, bbest, pbest, dp, d12 = vec[0], vec[1], vec[2], vec[3], vec[4], vec[5]
    Hs, Hi = mats[0, :P, :P], mats[1, :P, :P]
    _copy(p, pbest, 12)
    lam = 1e-3
    best = np.inf
    zncc = np.nan
    status = NOT_CONVERGED
    h2 = 0.5 * h * h
    it = 0
    while it < max_iter:
        it += 1
        if not _fits(p, xc, yc, h, rows, cols):
            status = LEFT_IMAGE
            break
        sg = 0.0
        sg2 = 0.0
        sfg = 0.0
        g0 = g1 = g2 = g3 = g4 = g5 = g6 = g7 = g8 = g9 = g10 = g11 = 0.0
        for j in range(-h, h + 1):
            _row_positions(p, xc + p[0] + j * p[2], yc + p[6] + j * (1.0 + p[8]), j, h, order,
                           cols, offsets, T, IA)
            row_weights(T, n, mode, W)
            row_values(flat, cols, n, W, IA, GV)
            # Unsigned indices: numba emits no negative-index wrap-around for them.
            base = np.uint64(rbase + (j + h) * rstride)
            # Row sums of g gx, g gx i (and g gx i^2 / 2 for quadratic), same for gy; the
            # powers of j are constant along the row and are applied to the row sums.
            rx = rxi = rxii = ry = ryi = ryii = 0.0
            for t in range(n):
                g = GV[t]
                o = base + np.uint64(t)
                i = offsets[t]
                sg += g
                sg2 += g * g
                sfg += fref[o] * g
                gxg = fgx[o] * g
                gyg = fgy[o] * g
                rx += gxg
                rxi += gxg * i
                ry += gyg
                ryi += gyg * i
            if order == 2:  # a loop of its own: the affine loop stays as short as it can be
                for t in range(n):
                    o = base + np.uint64(t)
                    c = 0.5 * offsets[t] * offsets[t] * GV[t]
                    rxii += fgx[o] * c
                    ryii += fgy[o] * c
            g0 += rx
            g1 += rxi
            g2 += rx * j
            g6 += ry
            g7 += ryi
            g8 += ry * j
            if order == 2:
                jj = 0.5 * j * j
                g3 += rxii
                g4 += rxi * j
                g5 += rx * jj
                g9 += ryii
                g10 += ryi * j
                g11 += ry * jj
        gm = sg / area
        gvar = sg2 - area * gm * gm
        if not gvar > 1e-9 * area:
            status = FLAT
            break
        gnorm = math.sqrt(gvar)
        scale = fnorm / gnorm
        # sum((f - f_m) g): the reference sum of f g minus f_m sum(g).
        z_now = (sfg - fm * sg) / (fnorm * gnorm)
        cost = 2.0 - 2.0 * z_now
        if order == 1:
            G[0], G[1], G[2], G[3], G[4], G[5] = g0, g1, g2, g6, g7, g8
        else:
            G[0], G[1], G[2], G[3], G[4], G[5] = g0, g1, g2, g3, g4, g5
            G[6], G[7], G[8], G[9], G[10], G[11] = g6, g7, g8, g9, g10, g11
        for a in range(P):
            b[a] = sdf[a] - scale * (G[a] - gm * sds[a])
        if solver == 0:
            zncc = z_now
            for a in range(P):
                s = 0.0
                for c2 in range(P):
                    s += hm[a, c2] * b[c2]
                dp[a] = -s
        else:
            if cost < best:
                best = cost
                zncc = z_now
                _copy(p, pbest, 12)
                _copy(b, bbest, P)
                lam *= 0.1
            else:
                _copy(pbest, p, 12)
                lam *= 10.0
            for a in range(P):
                for c2 in range(P):
                    Hs[a, c2] = hm[a, c2]
                Hs[a, a] *= 1.0 + lam
            if not _invert(Hs, Hi):
                status = BAD_REFERENCE
                break
            for a in range(P):
                s = 0.0
                for c2 in range(P):
                    s += Hi[a, c2] * bbest[c2]
                dp[a] = -s
        # Compose W(p) o W(dp)^-1 and test the update's norm scaled to the subset edge.
        if order == 1:
            d12[:] = 0.0
            d12[0], d12[1], d12[2] = dp[0], dp[1], dp[2]
            d12[6], d12[7], d12[8] = dp[3], dp[4], dp[5]
        else:
            _copy(dp, d12, 12)
        norm2 = 0.0
        for base6 in (0, 6):
            norm2 += d12[base6] ** 2 + (h * d12[base6 + 1]) ** 2 + (h * d12[base6 + 2]) ** 2
            norm2 += (h2 * d12[base6 + 3]) ** 2 + (h * h * d12[base6 + 4]) ** 2 \
                + (h2 * d12[base6 + 5]) ** 2
        composed = _compose_affine(p, dp) if order == 1 else _compose_quadratic(p, d12, M6)
        if not composed:
            status = BAD_REFERENCE
            break
        if math.sqrt(norm2) < tol:
            status = OK
            break
    return zncc, it, status


@njit(cache=True, nogil=True)
def solve_points(idx, warps, fref, fgx, fgy, rbase, rstride, cx, cy, fm, fnorm, hmat, sds, sdf,
                 coef, tox, toy, h, order, mode, solver, max_iter, tol, zncc, iters, status):
    """Refine the warps of the points ``idx`` (one call per thread), each from its warp."""
    p = np.empty(12)
    ws = workspace(h)
    for t in range(idx.shape[0]):
        k = idx[t]
        _copy(warps[k], p, 12)
        z, n_it, st = solve_point(p, fref, fgx, fgy, rbase[k], rstride, cx[k], cy[k], fm[k],
                                  fnorm[k], hmat[k], sds[k], sdf[k], coef, tox, toy, h, order,
                                  mode, solver, max_iter, tol, ws)
        _copy(p, warps[k], 12)
        zncc[k] = z
        iters[k] = n_it
        status[k] = st


@njit(cache=True, nogil=True)
def _heap_push(keys, vals, size, key, val):
    """Push into a binary min-heap held in arrays; returns the new size."""
    i = size
    keys[i] = key
    vals[i] = val
    while i > 0:
        parent = (i - 1) // 2
        if keys[parent] <= keys[i]:
            break
        keys[parent], keys[i] = keys[i], keys[parent]
        vals[parent], vals[i] = vals[i], vals[parent]
        i = parent
    return size + 1


@njit(cache=True, nogil=True)
def _heap_pop(keys, vals, size):
    """Pop the smallest key; returns (value, new size)."""
    top = vals[0]
    size -= 1
    keys[0] = keys[size]
    vals[0] = vals[size]
    i = 0
    while True:
        a = 2 * i + 1
        if a >= size:
            break
        if a + 1 < size and keys[a + 1] < keys[a]:
            a += 1
        if keys[i] <= keys[a]:
            break
        keys[a], keys[i] = keys[i], keys[a]
        vals[a], vals[i] = vals[i], vals[a]
        i = a
    return top, size


@njit(cache=True, nogil=True)
def propagate(rg, region, good, tried, warps, fref, fgx, fgy, rbase, rstride, cx, cy, fm,
              fnorm, hmat, sds, sdf, coef, tox, toy, h, order, mode, solver, max_iter, tol,
              zncc_min, indptr, indices, zncc, iters, status):
    """Reliability-guided propagation (RG-DIC) inside region ``rg`` (one call per thread).

    Points with ``good`` set are the sources; the best-correlated solved point is popped, and
    each untried neighbour in the same region starts from its warp re-expanded at the
    neighbour's centre. Points reaching ``zncc_min`` with status OK become sources in turn.
    """
    n = region.shape[0]
    guess = np.empty(12)
    ws = workspace(h)
    keys = np.empty(n + 1)
    vals = np.empty(n + 1, dtype=np.int64)
    size = 0
    for k in range(n):
        if region[k] == rg and good[k]:
            size = _heap_push(keys, vals, size, -zncc[k], k)
    while size > 0:
        k, size = _heap_pop(keys, vals, size)
        for e in range(indptr[k], indptr[k + 1]):
            nb = indices[e]
            if region[nb] != rg or tried[nb]:
                continue
            tried[nb] = True
            shift_warp(warps[k], float(cx[nb] - cx[k]), float(cy[nb] - cy[k]), guess)
            z, n_it, st = solve_point(guess, fref, fgx, fgy, rbase[nb], rstride, cx[nb],
                                      cy[nb], fm[nb], fnorm[nb], hmat[nb], sds[nb], sdf[nb],
                                      coef, tox, toy, h, order, mode, solver, max_iter, tol,
                                      ws)
            _copy(guess, warps[nb], 12)
            zncc[nb] = z
            iters[nb] = n_it
            status[nb] = st
            if st == OK and z >= zncc_min:
                good[nb] = True
                size = _heap_push(keys, vals, size, -z, nb)


@njit(cache=True, nogil=True)
def _pack_subsets(ref, gx, gy, rox, roy, cx, cy, idx, h, fref, fgx, fgy):
    """Copy the subsets of the points ``idx`` one after the other (row-major each)."""
    n = 2 * h + 1
    for m in range(idx.shape[0]):
        k = idx[m]
        o = m * n * n
        for j in range(n):
            r = cy[k] - roy - h + j
            for i in range(n):
                c = cx[k] - rox - h + i
                fref[o] = ref[r, c]
                fgx[o] = gx[r, c]
                fgy[o] = gy[r, c]
                o += 1


class ReferenceSubsets:
    """What stays fixed while a reference image is kept: per-point subsets around integer
    centres (the point's sub-pixel offset is carried by the warp), reference grey values and
    gradients over the rectangle the subsets cover, mean, norm and (inverse) Hessian per point.

    The IC-GN kernels read the reference through flat arrays, a subset's top-left index
    (``rbase``) and a row stride: the image rectangle itself when the subsets overlap (a
    dense grid: neighbours share the cache), else the subsets packed one after the other
    (``packed``; a sparse grid touches a new ~80 cache lines per subset row-by-row across
    three images, which cost ~3 us per point and frame; packed they are read in sequence).
    """

    def __init__(self, image: np.ndarray, points: np.ndarray, *, subset_size: int,
                 interpolation: str, order: int, solver: int, layout: str = "auto") -> None:
        img = np.asarray(image)
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        self.points = pts
        self.half = subset_size // 2
        self.order = order
        self.solver = solver
        self.n_params = 6 if order == 1 else 12
        h = self.half
        rows, cols = img.shape
        finite = np.all(np.isfinite(pts), axis=1)
        c = np.where(finite[:, None], np.rint(np.where(finite[:, None], pts, 0)), 0)
        cx = c[:, 0].astype(np.int64)
        cy = c[:, 1].astype(np.int64)
        # Subset (and the 1-pixel gradient stencil) must lie in the image.
        fits = finite & (cx - h >= 1) & (cy - h >= 1) & (cx + h <= cols - 2) & (cy + h <= rows - 2)
        self.offset = np.where(finite[:, None], pts - c, 0.0)
        self.cx = np.where(fits, cx, -1)
        self.cy = np.where(fits, cy, -1)
        if fits.any():
            x0, x1 = int(cx[fits].min()) - h - 1, int(cx[fits].max()) + h + 2
            y0, y1 = int(cy[fits].min()) - h - 1, int(cy[fits].max()) + h + 2
        else:
            x0, y0, x1, y1 = 0, 0, min(cols, 4), min(rows, 4)
        prepared = prepare_image(img, interpolation, region=(x0, y0, x1, y1))
        gx, gy = node_gradients(prepared)
        self.rox, self.roy = prepared.x0, prepared.y0
        self.ref = np.ascontiguousarray(
            img[prepared.y0:prepared.y0 + prepared.coef.shape[0],
                prepared.x0:prepared.x0 + prepared.coef.shape[1]], dtype=np.float32)
        self.gx, self.gy = gx, gy
        (self.fm, self.fnorm, self.hmat, self.sds, self.sdf, self.sum_gx2, self.sum_gy2,
         self.ok) = reference_cache(self.ref, gx, gy, self.rox, self.roy, self.cx, self.cy, h,
                                    order, solver == 0)
        self._layout(fits, layout)

    def _layout(self, fits: np.ndarray, layout: str) -> None:
        """The kernels' view of the reference (see the class docstring): ``layout`` "packed",
        "image" or "auto" (packed when the subsets together are no larger than the rectangle
        they lie in)."""
        if layout not in ("auto", "packed", "image"):
            raise InputError(f"layout must be auto, packed or image, got {layout!r}")
        h, size = self.half, 2 * self.half + 1
        idx = np.nonzero(fits)[0]
        self.packed = (layout == "packed"
                       or (layout == "auto" and idx.size * size * size <= self.ref.size))
        self.rbase = np.full(len(fits), -1, dtype=np.int64)
        if self.packed:
            n = idx.size * size * size
            self.kref, self.kgx, self.kgy = (np.empty(n, np.float32) for _ in range(3))
            _pack_subsets(self.ref, self.gx, self.gy, self.rox, self.roy, self.cx, self.cy,
                          idx, h, self.kref, self.kgx, self.kgy)
            self.rbase[idx] = np.arange(idx.size) * size * size
            self.rstride = size
        else:
            self.kref, self.kgx, self.kgy = self.ref.ravel(), self.gx.ravel(), self.gy.ravel()
            self.rbase[idx] = ((self.cy[idx] - self.roy - h) * self.ref.shape[1]
                               + self.cx[idx] - self.rox - h)
            self.rstride = self.ref.shape[1]

    def release_image_layout(self) -> None:
        """Drop the image-rectangle copies of the reference and its gradients (``ref``,
        ``gx``, ``gy``) once nothing but the kernels needs them, if the kernels read packed
        subsets (memory: three float32 images)."""
        if self.packed:
            self.ref = self.gx = self.gy = None

    def kernel_args(self) -> tuple:
        return (self.kref, self.kgx, self.kgy, self.rbase, self.rstride, self.cx, self.cy,
                self.fm, self.fnorm, self.hmat, self.sds, self.sdf)

    def centre_warps(self, warps_at_points: np.ndarray) -> np.ndarray:
        """Warps given at the points (N, 12) re-expanded at the subset centres."""
        return shift_warps(warps_at_points, -self.offset)

    def point_warps(self, warps_at_centres: np.ndarray) -> np.ndarray:
        """Warps at the subset centres (N, 12) re-expanded at the exact points."""
        return shift_warps(warps_at_centres, self.offset)


def shift_warps(w: np.ndarray, off: np.ndarray) -> np.ndarray:
    """``shift_warp`` for many points: warps (N, 12) re-expanded ``off`` (N, 2) px away (NaN
    rows stay NaN)."""
    out = np.array(w, dtype=np.float64, copy=True)
    ex = off[:, 0]
    ey = off[:, 1]
    for b in (0, 6):
        u, ux, uy, uxx, uxy, uyy = (w[:, b + i] for i in range(6))
        out[:, b] = (u + ux * ex + uy * ey + 0.5 * uxx * ex * ex + uxy * ex * ey
                     + 0.5 * uyy * ey * ey)
        out[:, b + 1] = ux + uxx * ex + uxy * ey
        out[:, b + 2] = uy + uxy * ex + uyy * ey
    return out


@njit(cache=True)
def compose_warps(outer, inner, out):
    """Warp of 'inner then outer' at inner's expansion point, per row (N, 12).

    ``inner`` maps the original subset into an intermediate image; ``outer`` is expanded at
    the point where inner's expansion point landed (inner's translation).
    """
    M1 = np.empty((6, 6))
    M2 = np.empty((6, 6))
    pin = np.empty(12)
    for k in range(inner.shape[0]):
        _copy(inner[k], pin, 12)
        u0 = pin[0]
        v0 = pin[6]
        pin[0] = 0.0
        pin[6] = 0.0
        _warp_matrix(outer[k], M1)
        _warp_matrix(pin, M2)
        for base, row in ((0, 3), (6, 4)):
            q = np.zeros(6)
            for c in range(6):
                s = 0.0
                for m in range(6):
                    s += M1[row, m] * M2[m, c]
                q[c] = s
            out[k, base] = q[5] + (u0 if base == 0 else v0)
            out[k, base + 1] = q[3] - (1.0 if base == 0 else 0.0)
            out[k, base + 2] = q[4] - (1.0 if base == 6 else 0.0)
            out[k, base + 3] = 2.0 * q[0]
            out[k, base + 4] = q[1]
            out[k, base + 5] = 2.0 * q[2]
