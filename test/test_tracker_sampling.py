"""IC-GN's row sampler and warp update against independent formulas.

The sampler evaluates one subset row at a time (positions, 4 x 4 weights, values; a
contiguous path when consecutive stencils are one pixel apart, a gather path otherwise).
Truth: the interpolants written out from their kernels in numpy - the cubic B-spline
sum_k,l c[l, k] b3(x - k) b3(y - l) on the prefiltered coefficients, Keys' cubic convolution
(a = -0.5) and bilinear interpolation on the grey values.
"""
from __future__ import annotations

import numpy as np
import pytest

from stereo_dic.core.tracking import icgn
from stereo_dic.core.tracking.interpolation import (
    INTERP_CODE,
    prepare_image,
    row_values,
    row_weights,
)


def _bspline3(d: np.ndarray) -> np.ndarray:
    d = np.abs(d)
    return np.where(d < 1, 2 / 3 - d ** 2 + d ** 3 / 2, np.where(d < 2, (2 - d) ** 3 / 6, 0.0))


def _keys(d: np.ndarray, a: float = -0.5) -> np.ndarray:
    d = np.abs(d)
    near = (a + 2) * d ** 3 - (a + 3) * d ** 2 + 1
    far = a * d ** 3 - 5 * a * d ** 2 + 8 * a * d - 4 * a
    return np.where(d <= 1, near, np.where(d < 2, far, 0.0))


def _linear(d: np.ndarray) -> np.ndarray:
    return np.clip(1 - np.abs(d), 0, None)


KERNELS = {"bspline": _bspline3, "keys": _keys, "bilinear": _linear}


def _direct(coef: np.ndarray, x: float, y: float, kernel) -> float:
    """sum over the 6 x 6 neighbourhood of coef * kernel(x - k) * kernel(y - l)."""
    k = np.arange(int(np.floor(x)) - 2, int(np.floor(x)) + 4)
    rows = np.arange(int(np.floor(y)) - 2, int(np.floor(y)) + 4)
    wx, wy = kernel(x - k), kernel(y - rows)
    return float(wy @ coef[np.ix_(rows, k)].astype(np.float64) @ wx)


def _sample(coef: np.ndarray, xs: np.ndarray, ys: np.ndarray, mode: int) -> np.ndarray:
    n = xs.size
    T = np.empty((2, n))
    fx, fy = np.floor(xs), np.floor(ys)
    T[0], T[1] = xs - fx, ys - fy
    IA = ((fy - 1) * coef.shape[1] + fx - 1).astype(np.int32)
    W = np.empty((8, n), np.float32)
    GV = np.empty(n)
    row_weights(T, n, mode, W)
    row_values(coef.ravel(), coef.shape[1], n, W, IA, GV)
    return GV


@pytest.mark.parametrize("name", ["bspline", "keys", "bilinear"])
@pytest.mark.parametrize("step", [(1.003, 0.004), (0.97, -0.002), (1.0, 0.31), (-0.2, 1.1)])
def test_row_sampler_matches_the_interpolation_kernels(name, step):
    rng = np.random.default_rng(1)
    img = (rng.random((60, 80)) * 255).astype(np.uint8)
    prepared = prepare_image(img, name)
    coef = prepared.coef
    n = 21
    xs = 30.37 + step[0] * np.arange(n)
    ys = 20.61 + step[1] * np.arange(n)
    got = _sample(coef, xs, ys, INTERP_CODE[name])
    want = np.array([_direct(coef, x, y, KERNELS[name]) for x, y in zip(xs, ys, strict=True)])
    # float32 weights: ~1e-5 grey levels on values of ~100
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-4)


def test_bspline_sampler_reproduces_the_image_at_the_pixels():
    rng = np.random.default_rng(2)
    img = (rng.random((50, 50)) * 255).astype(np.float32)
    coef = prepare_image(img).coef
    xs = np.arange(10.0, 31.0)
    got = _sample(coef, xs, np.full(21, 25.0), INTERP_CODE["bspline"])
    np.testing.assert_allclose(got, img[25, 10:31], atol=2e-3)


def test_bspline_coefficients_of_a_region_are_those_of_the_whole_image():
    """The prefilter's margin covers its reach: inside the requested region the coefficients
    are the whole image's, and the interpolant still passes through the pixels at the image
    border (mirror boundary)."""
    rng = np.random.default_rng(4)
    img = (rng.random((120, 160)) * 255).astype(np.uint8)
    whole = prepare_image(img)
    part = prepare_image(img, region=(40, 30, 100, 90))
    inner = part.coef[30 - part.y0:90 - part.y0, 40 - part.x0:100 - part.x0]
    np.testing.assert_allclose(inner, whole.coef[30:90, 40:100], rtol=0, atol=1e-4)
    xs = np.arange(1.0, 21.0)
    got = _sample(whole.coef, xs, np.full(20, 1.0), INTERP_CODE["bspline"])
    np.testing.assert_allclose(got, img[1, 1:21], atol=2e-3)


def test_affine_update_matches_the_general_composition():
    rng = np.random.default_rng(3)
    m6 = np.empty((5, 6, 6))
    for _ in range(200):
        p = np.zeros(12)
        d = np.zeros(12)
        p[icgn.FIRST_ORDER_INDEX] = rng.normal(0, [2, 0.05, 0.05, 2, 0.05, 0.05])
        d[icgn.FIRST_ORDER_INDEX] = rng.normal(0, [0.1, 0.01, 0.01, 0.1, 0.01, 0.01])
        general = p.copy()
        assert icgn._compose_quadratic(general, d, m6)
        affine = p.copy()
        assert icgn._compose_affine(affine, d[icgn.FIRST_ORDER_INDEX])
        np.testing.assert_allclose(affine, general, atol=1e-12)
    singular = np.array([0.0, -1.0, 0.0, 0.0, 0.0, 0.0])
    assert not icgn._compose_affine(np.zeros(12), singular)


def test_packed_and_image_layouts_solve_identically():
    from stereo_dic.core.tracking import seeding
    from stereo_dic.synthetic.speckle import SpecklePattern, render_speckle
    pattern = SpecklePattern.random(200, 160, speckle_radius_px=2.0, seed=4)
    ref = render_speckle(pattern, (160, 200), noise_std=1.0, seed=0)
    cur = render_speckle(pattern.shifted(0.37, -0.21), (160, 200), noise_std=1.0, seed=1)
    gx, gy = np.meshgrid(np.arange(20.0, 181.0, 7), np.arange(20.0, 141.0, 9))
    pts = np.column_stack([gx.ravel() + 0.3, gy.ravel() - 0.2])
    prepared = prepare_image(cur)
    results = []
    for layout in ("image", "packed"):
        sub = icgn.ReferenceSubsets(ref, pts, subset_size=21, interpolation="bspline",
                                    order=1, solver=0, layout=layout)
        assert sub.packed == (layout == "packed")
        sol = seeding.Solution.empty(len(pts))
        sol.warps[:] = 0.0
        seeding.refine(sub, prepared, sol, np.nonzero(sub.ok)[0], max_iterations=30,
                       tol=1e-4)
        results.append(sol)
    a, b = results
    assert (a.status == icgn.OK).sum() > 0.9 * len(pts)
    np.testing.assert_array_equal(a.warps, b.warps)
    np.testing.assert_array_equal(a.zncc, b.zncc)
    assert np.abs(a.warps[a.status == icgn.OK, 0] - 0.37).max() < 0.02
