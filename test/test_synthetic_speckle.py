"""The speckle generator ([Nguyen thesis], Appendix B) against independent integrals and shifts."""
from __future__ import annotations

import math

import numpy as np
import pytest

from stereo_dic.errors import InputError
from stereo_dic.synthetic.speckle import (
    SpecklePattern,
    inverse_map,
    pattern_quality,
    render_irradiance,
    render_speckle,
    sensor_response,
    to_digital,
)
from stereo_dic.synthetic.verify import phase_correlation_shift


def _one_speckle(x: float, y: float, a: float) -> SpecklePattern:
    return SpecklePattern(np.array([[x, y]]), np.array([a]), np.array([1.0]))


def _brute_pixel_average(x0: float, y0: float, a: float, shape, n: int = 40) -> np.ndarray:
    """Midpoint rule with n x n points per pixel: a check that shares nothing with erf."""
    rows, cols = shape
    s = (np.arange(n) + 0.5) / n - 0.5
    ys = (np.arange(rows)[:, None] + s[None, :]).ravel()
    xs = (np.arange(cols)[:, None] + s[None, :]).ravel()
    g = np.exp(-((ys[:, None] - y0) ** 2 + (xs[None, :] - x0) ** 2) / a**2)
    return g.reshape(rows, n, cols, n).mean(axis=(1, 3))


def test_erf_pixel_integral_matches_brute_force_quadrature():
    pat = _one_speckle(7.3, 5.8, 1.7)
    exact = pat.pixel_integrals((12, 15))
    brute = _brute_pixel_average(7.3, 5.8, 1.7, (12, 15))
    assert np.max(np.abs(exact - brute)) < 2e-4
    # the whole speckle's integral is pi a^2 (Eq. B.1 normalisation)
    assert abs(_one_speckle(20.1, 19.6, 1.7).pixel_integrals((40, 40)).sum()
               - math.pi * 1.7**2) < 1e-6


def test_rigid_shift_equals_shifted_pattern():
    pat = SpecklePattern.random(96, 80, speckle_radius_px=2.0, seed=4)
    d = (0.37, -1.61)
    moved = render_irradiance(pat, (80, 96), displacement=lambda X, Y: (d[0] + 0 * X, d[1] + 0 * Y))
    reseeded = render_irradiance(pat.shifted(*d), (80, 96))
    assert np.max(np.abs(moved - reseeded)) < 2e-5
    assert np.max(moved) > 0.5


def test_uniform_stretch_of_one_speckle_is_the_stretched_gaussian():
    """u = exx X, v = eyy Y maps a Gaussian to one with radii a(1+e): separable, so erf-exact."""
    a, x0, y0, exx, eyy = 1.8, 14.3, 11.6, 0.05, -0.03
    pat = _one_speckle(x0, y0, a)
    img = render_irradiance(pat, (24, 30), displacement=lambda X, Y: (exx * X, eyy * Y),
                            samples=4)
    ax, ay = a * (1 + exx), a * (1 + eyy)
    cx, cy = x0 * (1 + exx), y0 * (1 + eyy)
    x = np.arange(30.0)
    y = np.arange(24.0)
    erf = np.vectorize(math.erf)
    ex = 0.5 * math.sqrt(math.pi) * ax * (erf((x + 0.5 - cx) / ax) - erf((x - 0.5 - cx) / ax))
    ey = 0.5 * math.sqrt(math.pi) * ay * (erf((y + 0.5 - cy) / ay) - erf((y - 0.5 - cy) / ay))
    assert np.max(np.abs(img - np.outer(ey, ex))) < 1e-6


def test_inverse_map_solves_nonlinear_displacement_to_1e_10():
    def disp(X, Y):
        return 0.8 * np.sin(X / 15.0) + 1e-3 * Y, 0.5 * np.cos(Y / 11.0) + 2e-4 * X * Y / 50

    x, y = np.meshgrid(np.linspace(0, 100, 37), np.linspace(0, 80, 29))
    X, Y, _ = inverse_map(disp, x, y)
    u, v = disp(X, Y)
    assert np.max(np.hypot(X + u - x, Y + v - y)) < 1e-10


def test_phase_correlation_recovers_subpixel_shift_8_bit_with_noise():
    pat = SpecklePattern.random(128, 128, speckle_radius_px=2.0, seed=7)
    ref = render_speckle(pat, (128, 128), noise_std=1.0, seed=1)
    cur = render_speckle(pat, (128, 128), displacement=lambda X, Y: (0.3 + 0 * X, 0 * Y),
                         noise_std=1.0, seed=2)
    assert ref.dtype == np.uint8
    dx, dy = phase_correlation_shift(ref, cur)
    assert abs(dx - 0.3) < 0.02 and abs(dy) < 0.02


def test_16_bit_and_float_outputs():
    pat = SpecklePattern.random(40, 30, seed=2)
    i16 = render_speckle(pat, (30, 40), bits=16, background=0.2, contrast=0.6)
    f = render_speckle(pat, (30, 40), bits=None, background=0.2, contrast=0.6)
    assert i16.dtype == np.uint16 and f.dtype == np.float64
    assert np.max(np.abs(i16 / 65535.0 - f)) <= 0.5 / 65535 + 1e-12
    assert f.min() >= 0.2 - 1e-12 and f.max() <= 0.8 + 1e-12
    with pytest.raises(InputError):
        to_digital(f, bits=17)


def test_noise_level_and_determinism():
    pat = SpecklePattern.random(200, 150, seed=5)
    clean = render_speckle(pat, (150, 200), bits=None)
    noisy = render_speckle(pat, (150, 200), bits=None, noise_std=0.01, seed=3)
    assert abs(np.std(noisy - clean) - 0.01) < 0.0005
    again = SpecklePattern.random(200, 150, seed=5)
    assert np.array_equal(again.centers, pat.centers)
    assert np.array_equal(render_speckle(again, (150, 200), noise_std=2.0, seed=3),
                          render_speckle(pat, (150, 200), noise_std=2.0, seed=3))


def test_crack_opening_renders_background():
    pat = SpecklePattern.random(60, 40, seed=9)

    def crack(X, Y):  # the right half moves 3 px right: a 3 px wide gap opens at x = 30
        return np.where(X > 30.0, 3.0, 0.0), 0.0 * Y

    t = render_irradiance(pat, (40, 60), displacement=crack)
    assert np.all(np.isfinite(t))
    assert np.all(t[:, 31:33] == 0.0)
    assert np.allclose(t[:, 40:], render_irradiance(pat.shifted(3.0, 0.0), (40, 60))[:, 40:],
                       atol=2e-5)


def test_pattern_quality_estimates_speckle_size():
    for a in (1.5, 3.0):
        pat = SpecklePattern.random(256, 256, speckle_radius_px=a, density=0.3, seed=1)
        q = pattern_quality(render_speckle(pat, (256, 256)))
        assert 0.8 * a < q["gaussian_radius_px"] < 1.35 * a
        assert q["mean_intensity_gradient"] > 5.0
    low = pattern_quality(render_speckle(pat, (256, 256), contrast=0.2))
    assert low["mean_intensity_gradient"] < q["mean_intensity_gradient"] / 3


def test_sensor_response_is_monotone_and_bounded():
    s = np.linspace(0, 10, 101)
    g = sensor_response(s)
    assert g[0] == 0 and np.all(np.diff(g) > 0) and g[-1] < 1


def test_rotation_equals_pattern_with_rotated_centres():
    """Isotropic speckles: a rigidly rotated image is the erf image of rotated centres."""
    from stereo_dic.synthetic.deformation import rotation

    pat = SpecklePattern.random(80, 64, speckle_radius_px=2.0, seed=11)
    angle, c = math.radians(3.0), np.array([40.0, 30.0])
    img = render_irradiance(pat, (64, 80), displacement=rotation(angle, center=tuple(c)),
                            samples=4)
    R = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    moved = SpecklePattern((pat.centers - c) @ R.T + c, pat.radii, pat.amplitudes)
    assert np.max(np.abs(img - moved.pixel_integrals((64, 80)))) < 2e-5
