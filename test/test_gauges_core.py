"""core.gauges on grids with a known field: definitions refused with their reason, exact
values on a linear field, invalid (NaN + reason) when the area leaves the valid region, the
load paired across an offset clock, the curve image."""
from __future__ import annotations

import math

import numpy as np
import pytest

from stereo_dic.core.gauges.curve import LoadCurve, nice_ticks
from stereo_dic.core.gauges.definitions import parse_gauge
from stereo_dic.core.gauges.evaluate import PairFields, evaluate
from stereo_dic.core.gauges.gauge_set import GaugeSet, flatten, primary_strain
from stereo_dic.core.gauges.grid import GaugeGrid
from stereo_dic.core.gauges.load import LoadPairer
from stereo_dic.errors import InputError

W, H, STEP = 400, 300, 10
PX_M = 1e-4  # metres per pixel of the flat test grid
EXX, EYY = 2e-3, -6e-4


def _grid(valid=None) -> tuple[GaugeGrid, np.ndarray]:
    xs, ys = np.meshgrid(np.arange(20, W - 20, STEP), np.arange(20, H - 20, STEP))
    px = np.c_[xs.ravel(), ys.ravel()].astype(float)
    ref = np.c_[(px - [W / 2, H / 2]) * PX_M, np.zeros(len(px))]
    ok = np.ones(len(px), bool) if valid is None else valid(px)
    return GaugeGrid(px, ref, ok, (W, H)), px


def _pair(grid: GaugeGrid, scale: float = 1.0, valid=None, noise: float = 0.0) -> PairFields:
    """A uniform strain (small: displacement = eps X) plus a rigid shift, optional noise."""
    ref = grid.reference_xyz
    d = np.c_[scale * EXX * ref[:, 0] + 1e-5, scale * EYY * ref[:, 1] - 2e-5,
              np.full(len(ref), 3e-5)]
    if noise:
        d = d + np.random.default_rng(1).normal(0, noise, d.shape)
    ok = grid.valid.copy() if valid is None else valid(grid.pixels)
    strain = {"exx": np.full(len(ref), scale * EXX), "eyy": np.full(len(ref), scale * EYY),
              "exy": np.zeros(len(ref)), "e1": np.full(len(ref), scale * EXX),
              "e2": np.full(len(ref), scale * EYY), "von_mises": np.full(len(ref), 1e-3)}
    return PairFields(ref, d, ok, strain, ok.copy())


@pytest.mark.parametrize("text, reason", [
    ("extensometer 100 100 100 100", "zero-length"),
    ("gauge 10 10 50 50 10 10", "empty"),  # collinear / degenerate
    ("gauge 10 10", "at least 3 vertices"),
    ("probe 1 2 3 4", "takes 1 points"),
    ("spring 1 2", "not one of"),
    ("extensometer 1 2 3", "odd count"),
    ("extensometer pixels 1 two 3 4", "neither a number"),
    ("probe 1 2 colour=red", "unknown option"),
    ("probe nan 2", "not a finite number"),
    ("", "empty definition"),
])
def test_definitions_that_cannot_work_are_refused_with_the_reason(text, reason):
    with pytest.raises(InputError, match=reason):
        parse_gauge("g", text)


def test_grid_refuses_points_outside_the_image_or_off_the_valid_grid():
    grid, _ = _grid(valid=lambda p: p[:, 0] < 250)
    assert "outside the 400x300 image" in grid.problem(parse_gauge("a", "probe 420 100"))
    assert "off the valid grid" in grid.problem(parse_gauge("b", "extensometer 100 100 330 100"))
    assert "holds no valid grid point" in grid.problem(parse_gauge("c", "gauge 300 50 360 90"))
    assert grid.problem(parse_gauge("d", "extensometer 100 100 200 150")) is None
    assert "specimen frame" in GaugeGrid(grid.pixels, grid.reference_xyz, grid.valid,
                                         specimen=False).problem(
        parse_gauge("e", "probe specimen 0 0"))


def test_gauge_set_refuses_a_duplicate_or_bad_one_and_keeps_the_others():
    grid, _ = _grid()
    s = GaugeSet(grid=grid)
    s.set("ext", "extensometer 100 100 300 100")
    with pytest.raises(InputError, match="duplicate name"):
        s.add(parse_gauge("ext", "probe 50 50"))
    with pytest.raises(InputError, match="outside"):
        s.set("ext", "extensometer 100 100 900 100")
    assert s.gauges["ext"].array[1, 0] == 300  # unchanged
    with pytest.raises(InputError, match="names no strain gauge"):
        s.set("peak", "field area=nowhere")
    s.set("sg", "gauge 150 100 250 200")
    s.set("peak", "field area=sg")
    with pytest.raises(InputError, match="is the area of peak"):
        s.set("sg", "")
    s.set("peak", "")
    assert sorted(s.gauges) == ["ext", "sg"]


def test_linear_field_is_measured_exactly_between_grid_nodes():
    grid, _ = _grid()
    pair = _pair(grid)
    # ends between nodes, along x then y, in pixels and in specimen metres
    ext = evaluate(parse_gauge("e", "extensometer 103.3 150.5 301.7 150.5"), grid, pair)
    assert ext.valid and abs(ext.values["strain"] - EXX) < 1e-9, ext
    assert ext.values["length0"] == pytest.approx(198.4 * PX_M, rel=1e-9)
    exy = evaluate(parse_gauge("f", "extensometer specimen 0.001 -0.008 0.001 0.0093"), grid,
                   pair)
    assert abs(exy.values["strain"] - EYY) < 1e-9
    probe = evaluate(parse_gauge("p", "probe 123.4 177.7"), grid, pair)
    X, Y = (123.4 - W / 2) * PX_M, (177.7 - H / 2) * PX_M
    assert probe.values["dx"] == pytest.approx(EXX * X + 1e-5, abs=1e-12)
    assert probe.values["dy"] == pytest.approx(EYY * Y - 2e-5, abs=1e-12)
    assert probe.values["dz"] == pytest.approx(3e-5, abs=1e-12)
    sg = evaluate(parse_gauge("g", "gauge 100 100 200 160 120 220"), grid, pair)
    assert sg.valid and sg.n_valid == sg.n_total > 20
    assert sg.values["exx"] == pytest.approx(EXX) and sg.values["eyy"] == pytest.approx(EYY)


def test_uncertainty_follows_the_noise():
    grid, _ = _grid()
    noise = 2e-7  # m per component and point
    errors, sigmas = [], []
    for seed in range(20):
        pair = _pair(grid)
        pair.displacement = pair.displacement + np.random.default_rng(seed).normal(
            0, noise, pair.displacement.shape)
        v = evaluate(parse_gauge("e", "extensometer 100 150 300 150"), grid, pair)
        errors.append(v.values["strain"] - EXX)
        sigmas.append(v.values["strain_sigma"])
    # the predicted sigma is the observed scatter within a factor of 2
    assert 0.5 < np.std(errors) / np.mean(sigmas) < 2.0, (np.std(errors), np.mean(sigmas))


def test_gauge_whose_area_leaves_the_valid_region_turns_invalid_with_a_reason():
    grid, _ = _grid()
    sg = parse_gauge("g", "gauge 100 100 200 200")
    ext = parse_gauge("e", "extensometer 100 150 300 150")
    lost = _pair(grid, valid=lambda p: p[:, 0] < 140)  # most of the area, end 2 lost
    v = evaluate(sg, grid, lost)
    assert not v.valid and "area:" in v.reason and "points valid" in v.reason
    assert all(math.isnan(x) for x in v.values.values())
    e = evaluate(ext, grid, lost)
    assert not e.valid and e.reason.startswith("point 2:") and math.isnan(e.values["strain"])
    # back in view: valid again, nothing stale
    assert evaluate(sg, grid, _pair(grid)).valid


def test_field_statistics_find_the_maximum_and_where():
    grid, px = _grid()
    pair = _pair(grid)
    hot = int(np.argmin(np.hypot(px[:, 0] - 250, px[:, 1] - 120)))
    pair.strain["e1"][hot] = 0.05
    pair.strain["von_mises"][hot] = 0.06
    v = evaluate(parse_gauge("f", "field"), grid, pair)
    assert v.values["max_e1"] == 0.05 and v.values["max_von_mises"] == 0.06
    np.testing.assert_allclose([v.values["max_e1_x"], v.values["max_e1_y"]],
                               (grid.reference_xyz + pair.displacement)[hot, :2])
    inner = evaluate(parse_gauge("f", "field 50 50 150 150"), grid, pair)
    assert inner.values["max_e1"] == pytest.approx(EXX)
    names, values = flatten([v, inner])
    assert "f/max_e1" in names and len(names) == len(values)
    assert primary_strain(v) == 0.05


def test_load_at_100hz_with_an_offset_clock_gives_the_known_stress_strain_line():
    """A ramp F = k t (machine time t_m = camera time + 3.217 s) sampled at 100 Hz; pairs at
    7 Hz on the camera clock interleaved as they arrive: each pair gets F(t_camera)."""
    offset, k, area = 3.217, 1500.0, 2.5e-5  # s, N/s, m^2
    modulus = 70e9
    pairer = LoadPairer(offset_s=offset, area_m2=area)
    t_cam0 = 1_700_000_000 * 10**9
    events = [(t_cam0 + int(i * 1e7), "load", i) for i in range(300)]
    events += [(t_cam0 + int(j * 1e9 / 7) + 3_000_000, "pair", j) for j in range(20)]
    out = []
    for t, kind, _ in sorted(events):
        if kind == "load":  # the machine stamps with its own clock
            out += pairer.add_sample(t + int(offset * 1e9), k * (t - t_cam0) * 1e-9)
        else:
            strain = k * (t - t_cam0) * 1e-9 / area / modulus
            out += pairer.add_pair(t, strain)
    out += pairer.flush()
    assert [p.stamp_ns for p in out] == sorted(p.stamp_ns for p in out)
    done = [p for p in out if not p.reason]
    assert len(done) == 20
    for p in done:
        expected = k * (p.stamp_ns - t_cam0) * 1e-9
        assert p.force == pytest.approx(expected, abs=1e-6)
        assert p.stress / p.payload == pytest.approx(modulus, rel=1e-9)  # the line's slope


def test_load_pairing_says_why_there_is_no_load():
    pairer = LoadPairer(wait_s=0.5, max_gap_s=2.0)
    assert pairer.add_pair(10**9) == []
    first = pairer.add_sample(2 * 10**9, 5.0)
    assert first[0].stamp_ns == 10**9 and "older than the first" in first[0].reason
    assert pairer.add_pair(3 * 10**9) == []  # waits for a sample after it
    later = pairer.add_sample(3 * 10**9 + 10**7, 6.0)
    assert later[0].force == pytest.approx(5.0 + (1.0 / 1.01), rel=1e-9)
    assert pairer.add_sample(10**9, 1.0) == [] and pairer.refused == 1
    tail = pairer.add_pair(4 * 10**9)
    assert tail == [] and "no load sample after" in pairer.flush()[0].reason
    gap = LoadPairer(max_gap_s=0.1)
    gap.add_sample(0, 1.0)
    gap.add_sample(10**9, 2.0)
    assert "gap" in gap.add_pair(5 * 10**8)[0].reason


def test_curve_image_draws_each_gauge():
    curve = LoadCurve()
    for i in range(50):
        curve.add("ext", 1e-4 * i, 2e6 * i)
        curve.add("sg", 1.1e-4 * i, 2e6 * i if i != 20 else float("nan"))
    img = curve.render(stress=True, size=(480, 360))
    assert img.shape == (360, 480, 3) and img.dtype == np.uint8
    blue = np.all(img == (31, 119, 180), axis=2).sum()
    orange = np.all(img == (255, 127, 14), axis=2).sum()
    assert blue > 200 and orange > 200
    assert list(nice_ticks(0, 0.49)) == pytest.approx([0, 0.1, 0.2, 0.3, 0.4, 0.5])
