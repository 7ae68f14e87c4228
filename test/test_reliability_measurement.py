"""Measurement faults: decorrelation (occlusion, a crack, a specular spot, points leaving the
image) gives invalid points and a warning, never wrong numbers; a sudden large motion
re-seeds; a low valid fraction is reported."""
from __future__ import annotations

import numpy as np
import pytest

from stereo_dic.core.tracking.guards import guarded_track, tracking_warnings
from stereo_dic.core.tracking.tracker import Tracker, TrackerSettings
from stereo_dic.synthetic.deformation import crack
from stereo_dic.synthetic.speckle import SpecklePattern, render_speckle

H, W = 160, 200
SETTINGS = TrackerSettings(subset_size=21, step=10)
PATTERN = SpecklePattern.random(W + 80, H + 80, speckle_radius_px=2.5, seed=11)
TOL_PX = 0.05  # a valid point is within this of the truth, whatever else happens


def _render(displacement=None, *, seed: int = 0) -> np.ndarray:
    return render_speckle(PATTERN, (H, W), displacement=displacement, noise_std=0.5, seed=seed)


def _shift(u: float, v: float = 0.0):
    return lambda X, Y: (0.0 * X + u, 0.0 * Y + v)


@pytest.fixture(scope="module")
def reference():
    return _render()


class _Guarded:
    """The tracker as the tracker node runs it: every frame through ``guarded_track``."""

    def __init__(self, reference) -> None:
        self.core = Tracker(SETTINGS)
        self.core.set_reference(reference)
        self.inside = self.core.inside

    def track(self, image):
        return guarded_track(self.core, image)


def _tracker(reference) -> _Guarded:
    return _Guarded(reference)


def _assert_valid_points_are_right(result, truth_u, truth_v=0.0, *, tol=TOL_PX) -> None:
    ok = result.valid
    assert ok.any()
    tu = np.broadcast_to(truth_u, ok.shape)[ok]
    tv = np.broadcast_to(truth_v, ok.shape)[ok]
    assert np.abs(result.u[ok] - tu).max() < tol
    assert np.abs(result.v[ok] - tv).max() < tol
    for name in ("u", "v", "zncc", "sigma"):
        assert np.isnan(getattr(result, name)[~ok]).all(), name  # invalid = NaN, never garbage


def _near(points: np.ndarray, box: tuple[int, int, int, int], margin: float) -> np.ndarray:
    x0, y0, x1, y1 = box
    x, y = points[:, 0], points[:, 1]
    return (x > x0 - margin) & (x < x1 + margin) & (y > y0 - margin) & (y < y1 + margin)


def test_an_occluded_region_gives_invalid_points_and_a_warning(reference):
    t = _tracker(reference)
    t.track(_render(_shift(0.4), seed=1))
    img = _render(_shift(0.8), seed=2)
    box = (70, 50, 130, 110)
    img[box[1]:box[3], box[0]:box[2]] = 20  # a hand or a tool in front of the specimen
    r = t.track(img)
    inside = _near(r.points, box, -SETTINGS.subset_size / 2)  # subsets wholly covered
    assert not r.valid[inside].any()
    far = ~_near(r.points, box, SETTINGS.subset_size)
    assert r.valid[far & t.inside].mean() > 0.9
    _assert_valid_points_are_right(r, 0.8)
    assert tracking_warnings(r.valid, expected=t.inside, min_valid_fraction=0.9)[0].startswith(
        "low_valid_fraction")
    # the occlusion goes away: the points come back
    r = t.track(_render(_shift(1.0), seed=3))
    assert r.valid[t.inside].mean() > 0.95
    _assert_valid_points_are_right(r, 1.0)
    assert r.warnings == []


def test_a_specular_spot_gives_invalid_points_not_wrong_ones(reference):
    t = _tracker(reference)
    img = _render(_shift(0.3), seed=1).astype(np.float64)
    yy, xx = np.mgrid[0:H, 0:W]
    img += 400.0 * np.exp(-((xx - 100) ** 2 + (yy - 80) ** 2) / (2 * 18.0 ** 2))
    r = t.track(np.clip(img, 0, 255).astype(np.uint8))  # saturated: no texture left
    centre = np.hypot(r.points[:, 0] - 100, r.points[:, 1] - 80) < 12
    assert centre.any() and not r.valid[centre].any()
    # Subsets with clipped pixels were off by up to 0.47 px at ZNCC 0.99 before the glare
    # guard; they are invalid now. The spot's fringe is a lighting gradient, not
    # decorrelation: it biases affine subsets at ZNCC > 0.99 by up to ~0.1 px (measured).
    _assert_valid_points_are_right(r, 0.3, tol=0.1)
    assert any(w.startswith("saturated") for w in r.warnings)
    assert r.valid[t.inside].mean() > 0.5  # only the glare is lost


def test_a_crack_never_gives_a_wrong_displacement(reference):
    t = _tracker(reference)
    opening = 2.5
    r = t.track(_render(crack(opening, x0=100.0), seed=1))
    truth_u = np.where(r.points[:, 0] > 100.0, opening, 0.0)
    straddle = np.abs(r.points[:, 0] - 100.0) < SETTINGS.subset_size / 2 - 2
    assert straddle.any() and not r.valid[straddle].any()  # the gap decorrelates them
    _assert_valid_points_are_right(r, truth_u)
    assert any(w.startswith("decorrelated") for w in r.warnings)
    away = np.abs(r.points[:, 0] - 100.0) > SETTINGS.subset_size
    assert r.valid[away & t.inside].mean() > 0.9


def test_points_leaving_the_image_become_invalid(reference):
    t = _tracker(reference)
    u = 0.0
    for k in range(1, 9):  # the specimen slides out of view to the right, 4 px a frame
        u = 4.0 * k
        r = t.track(_render(_shift(u), seed=k))
        _assert_valid_points_are_right(r, u)
    gone = r.points[:, 0] + u > W - 1 - SETTINGS.subset_size // 2
    assert gone.any() and not r.valid[gone].any()
    assert r.valid[~gone & t.inside].mean() > 0.9


def test_a_sudden_large_motion_reseeds_and_stays_right(reference):
    t = _tracker(reference)
    t.track(_render(_shift(0.3, 0.1), seed=1))  # the first frame always starts from seeds
    r = t.track(_render(_shift(0.5, 0.2), seed=2))
    assert not r.reseeded and r.warnings == []
    r = t.track(_render(_shift(17.5, -9.0), seed=3))  # a knock: 20 px in one frame
    assert r.reseeded
    assert r.valid[t.inside].mean() > 0.8
    _assert_valid_points_are_right(r, 17.5, -9.0)
    assert any(w.startswith("reseeded") for w in r.warnings)


def test_a_decorrelated_frame_reports_no_numbers_at_all(reference):
    t = _tracker(reference)
    other = render_speckle(SpecklePattern.random(W, H, speckle_radius_px=2.5, seed=99), (H, W),
                           noise_std=0.5, seed=5)  # another specimen entirely
    r = t.track(other)
    assert r.valid.mean() < 0.05
    assert np.isnan(r.u[~r.valid]).all()
    assert r.warnings[0].startswith("low_valid_fraction")
    r = t.track(_render(_shift(0.2), seed=6))  # and it recovers on the real specimen
    assert r.valid[t.inside].mean() > 0.9
    _assert_valid_points_are_right(r, 0.2)


def test_valid_fraction_threshold_is_reported_exactly():
    valid = np.r_[np.ones(49, bool), np.zeros(51, bool)]
    assert tracking_warnings(valid)[0].startswith("low_valid_fraction: 0.49")
    assert tracking_warnings(valid, min_valid_fraction=0.4) == []
    expected = np.r_[np.ones(60, bool), np.zeros(40, bool)]
    assert tracking_warnings(valid, expected=expected) == []  # 49 of 60 reference points
