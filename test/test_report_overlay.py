"""Live overlays: sizes, exact colours at points of known value, invalid markers, rate limit."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from stereo_dic.errors import InputError
from stereo_dic.report.colormap import (
    NAN_BGR,
    auto_range,
    colormap_lut,
    to_mpl_colormap,
    value_to_bgr,
)
from stereo_dic.report.overlay import (
    INVALID_BGR,
    RateLimiter,
    colorbar_panel,
    panel_width,
    render_overlay,
    render_target_overlay,
)

H, W = 120, 160


def gray(dtype=np.uint8) -> np.ndarray:
    ramp = np.linspace(40, 200, W, dtype=np.float64)[None, :].repeat(H, axis=0)
    return ramp.astype(dtype) if dtype == np.uint8 else (ramp * 256).astype(dtype)


def grid(step: int = 20) -> np.ndarray:
    ys, xs = np.mgrid[10:H - 5:step, 10:W - 5:step]
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)


# --------------------------------------------------------------------------- colour mapping
@pytest.mark.parametrize("colormap, code", [("turbo", cv2.COLORMAP_TURBO),
                                            ("viridis", cv2.COLORMAP_VIRIDIS),
                                            ("jet", cv2.COLORMAP_JET)])
def test_value_to_bgr_matches_opencv_colormap_at_known_values(colormap, code):
    vmin, vmax = -2.0, 6.0
    values = np.array([-2.0, 0.0, 2.0, 6.0, 100.0, -100.0])
    # index = round((v - vmin) / (vmax - vmin) * 255), clipped: 0, 63.75, 127.5, 255, clip, clip
    expected_index = np.array([0, 64, 128, 255, 255, 0], dtype=np.uint8)
    expected = cv2.applyColorMap(expected_index.reshape(-1, 1), code).reshape(-1, 3)
    np.testing.assert_array_equal(value_to_bgr(values, vmin, vmax, colormap), expected)


def test_value_to_bgr_nan_is_grey_and_lut_is_256_colours():
    out = value_to_bgr(np.array([np.nan, 0.5]), 0.0, 1.0)
    assert tuple(out[0]) == NAN_BGR
    lut = colormap_lut("turbo")
    assert lut.shape == (256, 3) and lut.dtype == np.uint8
    assert len({tuple(c) for c in lut}) > 200  # a real ramp, not a constant


def test_unknown_colormap_names_the_choices():
    with pytest.raises(InputError, match="turbo"):
        value_to_bgr(np.zeros(1), 0, 1, "no-such-map")


def test_auto_range_is_robust_and_never_empty():
    v = np.r_[np.linspace(0, 1, 1000), 1e6]  # one outlier
    lo, hi = auto_range(v)
    assert lo == pytest.approx(0.01, abs=2e-3) and hi < 2.0
    assert auto_range(np.full(5, 3.0))[0] < 3.0 < auto_range(np.full(5, 3.0))[1]
    assert auto_range(np.array([np.nan]), symmetric=True) == (-1.0, 1.0)
    assert auto_range(np.array([-1.0, 3.0]), percentile=0, symmetric=True) == (-3.0, 3.0)


def test_mpl_colormap_is_the_same_lut():
    cmap = to_mpl_colormap("viridis")
    lut = colormap_lut("viridis")
    rgba = np.asarray(cmap(np.array([0, 100, 255]) / 255.0))
    np.testing.assert_allclose(rgba[:, :3] * 255, lut[[0, 100, 255], ::-1], atol=0.51)


# --------------------------------------------------------------------------- overlay
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_overlay_size_with_and_without_colour_bar(dtype):
    pts = grid()
    vals = pts[:, 0] / W
    ok = np.ones(len(pts), bool)
    out = render_overlay(gray(dtype), pts, vals, ok, field_name="dz", units="mm")
    assert out.shape == (H, W + panel_width(H), 3) and out.dtype == np.uint8
    bare = render_overlay(gray(dtype), pts, vals, ok, field_name="dz", units="mm",
                          colorbar=False)
    assert bare.shape == (H, W, 3)


@pytest.mark.parametrize("step, radius", [(20, 4), (6, 5), (20, None)])
def test_pixel_at_each_valid_point_has_the_colour_of_its_value(step, radius):
    pts = grid(step)
    rng = np.random.default_rng(1)
    vals = rng.uniform(-3, 3, len(pts))
    ok = np.ones(len(pts), bool)
    out = render_overlay(gray(), pts, vals, ok, field_name="u", units="px", vmin=-2.0,
                         vmax=2.0, colormap="turbo", point_radius=radius, colorbar=False)
    cx, cy = np.rint(pts).astype(int).T
    np.testing.assert_array_equal(out[cy, cx], value_to_bgr(vals, -2.0, 2.0, "turbo"))
    if step > 2 * (radius or 0) + 1:  # disks do not overlap: the disk edge has the colour too
        r = radius if radius is not None else 1
        np.testing.assert_array_equal(out[cy, cx + r], value_to_bgr(vals, -2.0, 2.0))


def test_invalid_points_are_crosses_and_far_pixels_are_untouched():
    pts = grid()
    vals = np.linspace(0, 1, len(pts))
    ok = np.ones(len(pts), bool)
    ok[3] = False
    vals[5] = np.nan  # a NaN value counts as invalid even when flagged valid
    img = gray()
    out = render_overlay(img, pts, vals, ok, field_name="e1", units="%", vmin=0, vmax=1,
                         point_radius=3, colorbar=False)
    for i in (3, 5):
        x, y = np.rint(pts[i]).astype(int)
        for dx, dy in [(0, 0), (3, 3), (-3, 3), (3, -3), (-2, -2)]:
            assert tuple(out[y + dy, x + dx]) == INVALID_BGR
        # a cross, not a disk: the pixel beside the centre keeps the image
        assert tuple(out[y, x + 3]) == (img[y, x + 3],) * 3
    # a valid point is not drawn as invalid
    x, y = np.rint(pts[4]).astype(int)
    assert tuple(out[y, x]) != INVALID_BGR
    # nothing drawn far from every point (between grid rows)
    np.testing.assert_array_equal(out[H - 2, :, 0], img[H - 2])


def test_points_outside_and_nan_positions_are_skipped():
    pts = np.array([[-50.0, 10.0], [W + 20, H + 20], [np.nan, 5.0], [W - 1, H - 1]])
    out = render_overlay(gray(), pts, np.ones(4), np.ones(4, bool), field_name="u",
                         units="px", vmin=0, vmax=2, point_radius=6, colorbar=False)
    assert tuple(out[H - 1, W - 1]) == tuple(value_to_bgr(np.ones(1), 0, 2)[0])


def test_mismatched_lengths_raise():
    with pytest.raises(InputError, match="same length"):
        render_overlay(gray(), grid(), np.zeros(2), np.ones(2, bool), field_name="u", units="px")


def test_colour_bar_runs_from_vmax_at_the_top_to_vmin_at_the_bottom():
    vmin, vmax = -0.5, 1.5
    panel = colorbar_panel(300, vmin, vmax, field_name="von_mises", units="%")
    assert panel.shape == (300, panel_width(300), 3)
    top, bottom = value_to_bgr(np.array([vmax, vmin]), vmin, vmax)
    found = False
    for c in range(panel.shape[1]):
        col = panel[:, c]
        rows_top = np.flatnonzero((col == top).all(axis=1))
        rows_bottom = np.flatnonzero((col == bottom).all(axis=1))
        if len(rows_top) and len(rows_bottom):
            assert rows_top.max() < rows_bottom.min()
            # the middle of the bar has the colour of the middle value
            mid_row = (rows_top.min() + rows_bottom.max()) // 2
            mid_value = vmax - (mid_row - rows_top.min()) / (
                rows_bottom.max() - rows_top.min()) * (vmax - vmin)
            expected = value_to_bgr(np.array([mid_value]), vmin, vmax)[0]
            assert np.abs(col[mid_row].astype(int) - expected.astype(int)).max() <= 12
            found = True
            break
    assert found, "no column of the panel holds the colour bar"
    # labels were drawn (text pixels brighter than the background)
    assert (panel[:40] > 200).any()


def test_overlay_colour_bar_uses_the_auto_range_of_valid_values():
    pts = grid()
    vals = np.linspace(10.0, 20.0, len(pts))
    vals[0] = 1e9  # invalid outlier must not stretch the range
    ok = np.ones(len(pts), bool)
    ok[0] = False
    out = render_overlay(gray(), pts, vals, ok, field_name="dz", units="mm", point_radius=2)
    lo, hi = auto_range(vals, ok)
    assert 10.2 <= lo < 10.5 and 19.5 < hi <= 20.0  # the outlier left out
    x, y = np.rint(pts[-1]).astype(int)
    np.testing.assert_array_equal(out[y, x], value_to_bgr(vals[-1:], lo, hi)[0])


# --------------------------------------------------------------------------- calibration overlay
def test_target_overlay_draws_corners_and_proportional_coverage_bars():
    corners = np.array([[30.0, 30.0], [60.0, 30.0], [30.0, 60.0], [60.0, 60.0]])
    img = np.full((240, 320), 128, np.uint8)
    full = render_target_overlay(img, corners, {"x": 1.0}, status=("views 3",))
    half = render_target_overlay(img, corners, {"x": 0.5})
    assert full.shape == (240, 320 + panel_width(240), 3)
    green = (full[:, 320:] == (0, 255, 0)).all(axis=2).sum()
    yellow = (half[:, 320:] == (0, 255, 255)).all(axis=2).sum()
    assert green > 50
    assert yellow == pytest.approx(green / 2, rel=0.1)
    # something coloured at the corners, the grey image elsewhere
    assert (full[30, 27:34].astype(int) - 128).any()
    assert (full[200, 200] == 128).all()


def test_target_overlay_without_corners_says_so_in_red():
    img = np.full((240, 320), 128, np.uint8)
    out = render_target_overlay(img, None, {"x": 0.0, "y": 0.2, "size": 0.0, "skew": 0.0})
    assert out.shape == (240, 320 + panel_width(240), 3)
    red = (out[:, :320, 2] > 200) & (out[:, :320, 1] < 60) & (out[:, :320, 0] < 60)
    assert red.sum() > 20


# --------------------------------------------------------------------------- rate limiter
def test_rate_limiter_lets_max_hz_through():
    limiter = RateLimiter(10.0)
    accepted = [t for t in np.arange(0.0, 1.0, 0.01) if limiter.ready(now=float(t))]
    assert len(accepted) == 10
    assert np.diff(accepted).min() >= 0.1 - 1e-9
    assert not RateLimiter(0).ready(now=0.0)
    always = RateLimiter(math.inf)
    assert all(always.ready(now=0.0) for _ in range(5))
    limiter.reset()
    assert limiter.ready(now=0.0)


def test_rate_limiter_default_clock():
    ticks = iter([0.0, 0.2, 0.6, 0.7])
    limiter = RateLimiter(2.0, clock=lambda: next(ticks))
    assert [limiter.ready() for _ in range(4)] == [True, False, True, False]
