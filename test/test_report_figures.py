"""Report figures: sizes, map colours at points of known value, curves and probes."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from report_helpers import COLS, FRAMES, ROWS, grid_xy, hole_mask, synthetic_run

from stereo_dic.errors import InputError
from stereo_dic.report import figures
from stereo_dic.report.colormap import colormap_lut
from stereo_dic.report.run_data import CloudSeries, RunData, nanmean_rows, nanreduce_rows


def png_shape(path) -> tuple[int, int]:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, f"{path} is not a readable PNG"
    return img.shape[:2]


def ramp_run(values_of_xy) -> RunData:
    """One frame, a 2D job, field e1 = values_of_xy(x, y); no reference image (opaque map)."""
    xy = grid_xy()
    e = values_of_xy(xy[:, 0], xy[:, 1])[None, :]
    ok = np.ones((1, len(xy)), np.uint8)
    track = {"x": xy[None, :, 0], "y": xy[None, :, 1], "u": 0 * e, "v": 0 * e, "zncc": 0 * e + 1,
             "valid": ok}
    strain = {"x": xy[None, :, 0], "y": xy[None, :, 1], "e1": e, "valid": ok}
    return RunData(series={"left_track": CloudSeries([0], track, (ROWS, COLS)),
                           "strain2d": CloudSeries([0], strain, (ROWS, COLS))})


def rendered_map(run: RunData, vrange) -> tuple[np.ndarray, object]:
    fig = Figure(figsize=(6, 5), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.subplots()
    figures.draw_map(fig, ax, run, "e1", 0, vrange=vrange, colormap="turbo")
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[:, :, :3].copy(), ax


def value_at_pixel(rgb: np.ndarray, lo: float, hi: float) -> float:
    """Invert the turbo LUT: the value whose colour is nearest the pixel."""
    lut_rgb = colormap_lut("turbo")[:, ::-1].astype(int)
    k = int(np.argmin(np.abs(lut_rgb - rgb.astype(int)).sum(axis=1)))
    return lo + k / 255 * (hi - lo)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_map_colour_at_points_of_known_value(axis):
    # e1 (shown in %) rises linearly along x (or y): every sampled point's colour must map back
    # to its own value within one contour level (the colour range spans 20 levels).
    lo, hi = 0.0, 1.0  # percent
    run = ramp_run(lambda x, y: ((x - 40) / 240 if axis == "x" else (y - 30) / 176) / 100)
    rgb, ax = rendered_map(run, (lo, hi))
    assert ax.yaxis_inverted()  # image convention: y grows downwards on the page
    height = rgb.shape[0]
    xy = grid_xy()
    values = run.field("e1")[0] * 100
    inner = (xy[:, 0] > 50) & (xy[:, 0] < 270) & (xy[:, 1] > 40) & (xy[:, 1] < 196)
    for (x, y), v in zip(xy[inner], values[inner], strict=True):
        dx, dy = ax.transData.transform((x, y))
        pixel = rgb[int(round(height - dy)), int(round(dx))]
        assert value_at_pixel(pixel, lo, hi) == pytest.approx(v, abs=(hi - lo) / 20 + 0.02)


def test_map_figure_size_and_six_panels(tmp_path):
    run = synthetic_run()
    out = figures.map_figure(run, -1, tmp_path / "maps.png")
    rows, cols, width = figures.map_layout(run, 6)
    assert (rows, cols, width) == (2, 3, 5.4)  # the synthetic grid is 240 x 176 px: 3 columns
    expected_h = round((figures._map_height(run, width - 1.2) * rows + 0.5) * figures.DPI)
    assert png_shape(out) == (expected_h, round(width * cols * figures.DPI))
    assert figures.default_map_fields(run) == ["dx", "dy", "dz", "e1", "e2", "von_mises"]


def test_2d_job_maps_and_demo_picture(tmp_path):
    run = synthetic_run(three_d=False, with_image=False)
    assert figures.default_map_fields(run) == ["u", "v", "e1", "e2", "von_mises"]
    out = figures.map_figure(run, 0, tmp_path / "maps2d.png")
    assert png_shape(out)[1] == round(5.4 * 3 * figures.DPI)
    demo = figures.demo_figure(run, tmp_path / "demo.png")
    assert png_shape(demo)[1] == round(6.2 * 2 * 110)


def test_curves_quality_and_calibration_figures(tmp_path):
    run = synthetic_run()
    for fn, name in [(figures.strain_curves_figure, "s.png"), (figures.quality_figure, "q.png")]:
        out = fn(run, tmp_path / name)
        assert png_shape(out)[1] == 10 * figures.DPI
    cal = figures.calibration_figure(run.calibration, tmp_path / "c.png")
    assert png_shape(cal) == (380, 1000)
    assert figures.calibration_figure({"rms_px": 0.2}, tmp_path / "none.png") is None
    assert not (tmp_path / "none.png").exists()


def test_per_view_errors_accepts_several_layouts():
    labels, e, sides = figures.per_view_errors(synthetic_run().calibration)
    assert labels[:2] == ["view_00", "view_01"] and e[1] == pytest.approx(0.16)
    assert sides["right"][1] == pytest.approx(0.17)
    labels, e, _ = figures.per_view_errors({"per_view_errors": [0.1, 0.2]})
    assert labels == ["0", "1"] and e.tolist() == [0.1, 0.2]
    _, e, _ = figures.per_view_errors({"per_view_errors": [[0.3, 0.4]]})  # left, right
    assert e[0] == pytest.approx(np.sqrt((0.09 + 0.16) / 2))
    assert figures.per_view_errors({"rms_px": 1.0}) is None
    assert figures.overall_rms({"rms_px": {"stereo": 0.3}}) == 0.3
    assert figures.overall_rms({"rms_px": 0.4}) == 0.4


def test_nearest_points_skips_points_without_position():
    run = synthetic_run()
    xy = grid_xy()
    (i, d), (j, _) = figures.nearest_points(run, [(57.0, 44.0), (88.0, 78.0)])
    assert i == 17 and d == pytest.approx(np.hypot(1, 2))  # point (56, 46)
    # (88, 78) is inside the never-tracked hole: the nearest tracked point is chosen
    assert not hole_mask()[j]
    assert np.hypot(*(xy[j] - (88, 78))) == pytest.approx(
        np.hypot(*(xy[~hole_mask()] - (88, 78)).T).min())


def test_probe_figure(tmp_path):
    run = synthetic_run()
    out = figures.probe_figure(run, [(160, 120), (60, 40)], tmp_path / "p.png")
    assert png_shape(out)[1] == round(5.2 * 3 * figures.DPI)
    with pytest.raises(InputError, match="probe"):
        figures.probe_figure(run, [], tmp_path / "p2.png")


def test_run_data_fields_stats_and_summary_alignment():
    run = synthetic_run()
    dz = run.field("dz")
    assert dz.shape == (FRAMES, ROWS * COLS)
    assert np.isnan(dz[:, hole_mask()]).all() and np.isnan(dz[3, :COLS]).all()
    bump = np.exp(-((grid_xy()[:, 0] - 160) ** 2 + (grid_xy()[:, 1] - 120) ** 2) / 7200.0)
    ok = ~hole_mask()
    np.testing.assert_allclose(dz[4, ok], 4e-4 * bump[ok], rtol=1e-5)
    np.testing.assert_allclose(nanmean_rows(dz)[4], np.mean(4e-4 * bump[ok]), rtol=1e-5)
    assert nanreduce_rows(-dz, "peak")[4] == pytest.approx(-4e-4 * bump[ok].max(), rel=1e-5)
    assert np.isnan(nanmean_rows(np.full((1, 3), np.nan))[0])
    # summary.json entries are matched by stamp, not by position
    run.summary_frames = run.summary_frames[::-1]
    assert run.summary_values("epipolar_rms_px")[0] == pytest.approx(0.05)
    assert run.warnings() == [(3, "lighting changed by 12 %")]
    np.testing.assert_allclose(run.valid_fraction()[3], (ROWS * COLS - 9 - COLS) /
                               (ROWS * COLS))


def test_frames_are_checked():
    run = synthetic_run()
    assert figures.default_frames(run) == [2, 4]
    assert run.frame_index(-1) == FRAMES - 1
    with pytest.raises(InputError, match="outside the run"):
        run.frame_index(FRAMES)
    with pytest.raises(InputError, match="no field"):
        run.field("nonexistent")
