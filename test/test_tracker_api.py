"""Grid, settings, online behaviour and one-shot matching of the subset tracker."""
from __future__ import annotations

import numpy as np
import pytest

from stereo_dic.core.tracking import icgn
from stereo_dic.core.tracking.grid import make_grid, median_test, roi_mask
from stereo_dic.core.tracking.interpolation import node_gradients, prepare_image
from stereo_dic.core.tracking.tracker import Tracker, TrackerSettings, TrackResult, match_points
from stereo_dic.errors import InputError, TrackingError
from stereo_dic.synthetic.speckle import SpecklePattern, render_speckle

SIZE = 160
PATTERN = SpecklePattern.random(SIZE, SIZE, speckle_radius_px=2.0, seed=21)


def _img(u=0.0, v=0.0, noise=0.0, seed=0):
    if u == 0 and v == 0:
        return render_speckle(PATTERN, (SIZE, SIZE), noise_std=noise, seed=seed)
    return render_speckle(PATTERN, (SIZE, SIZE), displacement=lambda X, Y: (u + 0 * X, v + 0 * Y),
                          noise_std=noise, seed=seed)


def test_grid_keeps_shape_and_marks_subsets_outside_the_roi():
    poly = np.array([[20, 20], [140, 30], [120, 140], [30, 120]], float)
    g = make_grid((SIZE, SIZE), subset_size=21, step=10, roi=poly)
    assert g.points.shape == (g.grid_shape[0] * g.grid_shape[1], 2)
    mask = roi_mask((SIZE, SIZE), poly)
    for (x, y), ok in zip(g.points.astype(int), g.inside, strict=True):
        window = mask[y - 10:y + 11, x - 10:x + 11]
        assert ok == (window.shape == (21, 21) and window.all())
    assert 0 < g.inside.sum() < g.inside.size
    rect = make_grid((SIZE, SIZE), subset_size=21, step=10, roi=(30, 30, 90, 90))
    assert rect.inside.all() and rect.points[:, 0].min() >= 40 and rect.points[:, 0].max() <= 80
    with pytest.raises(InputError):
        make_grid((SIZE, SIZE), subset_size=20)
    with pytest.raises(InputError):
        make_grid((SIZE, SIZE), roi=np.zeros((SIZE, SIZE), bool))


@pytest.mark.parametrize("bad", [dict(subset_size=4), dict(shape_function="cubic"),
                                 dict(interpolation="nearest"), dict(solver="newton"),
                                 dict(max_iterations=0), dict(convergence_tol=0),
                                 dict(zncc_min=2), dict(reference_update="always"),
                                 dict(step=2.5), dict(outlier_threshold=0)])
def test_settings_are_validated(bad):
    with pytest.raises(InputError):
        TrackerSettings(**bad)


def test_prefilter_on_a_region_matches_the_whole_image():
    img = _img()
    whole = prepare_image(img)
    part = prepare_image(img, region=(50, 40, 100, 90))
    r0, c0 = 40 - part.y0, 50 - part.x0
    assert np.abs(part.coef[r0:r0 + 50, c0:c0 + 50] - whole.coef[40:90, 50:100]).max() < 1e-3
    gx, gy = node_gradients(whole)
    assert np.corrcoef(gx[5:-5, 5:-5].ravel(), np.gradient(img.astype(float), axis=1)[5:-5, 5:-5]
                       .ravel())[0, 1] > 0.95


def test_invalid_points_are_nan_never_garbage():
    tr = Tracker(TrackerSettings())
    pts = np.array([[80.0, 80.0], [5.0, 80.0], [np.nan, np.nan], [80.3, 60.7]])
    tr.set_reference(_img(), pts)
    r = tr.track(_img(0.4, -0.2))
    assert isinstance(r, TrackResult)
    assert r.valid.tolist() == [True, False, False, True]
    for f in (r.u, r.v, r.zncc, r.sigma):
        assert np.isnan(f[1]) and np.isnan(f[2]) and np.isfinite(f[[0, 3]]).all()
    assert np.isnan(r.warp[1]).all() and r.warp.shape == (4, 6)
    # Sub-pixel reference points: the displacement is reported at the exact point.
    assert r.u[3] == pytest.approx(0.4, abs=0.01) and r.v[3] == pytest.approx(-0.2, abs=0.01)


def test_empty_roi_raises_a_tracking_error():
    tr = Tracker()
    with pytest.raises(TrackingError):
        tr.set_reference(_img(), np.array([[2.0, 2.0]]))
    with pytest.raises(TrackingError):
        Tracker().track(_img())


def test_online_tracking_warm_starts_and_reseeds_after_a_jump():
    tr = Tracker(TrackerSettings(seed_search_radius=20))
    tr.set_reference(_img())
    first = tr.track(_img(0.3, 0.2))
    assert first.reseeded  # no guess for the first frame
    second = tr.track(_img(0.6, 0.4, noise=1.0, seed=3))
    assert not second.reseeded
    assert second.iterations[second.valid].mean() < 4
    # A sudden jump far beyond the search radius: found again on the coarse pyramid level.
    jump = tr.track(_img(31.6, -26.4))
    assert jump.reseeded
    ok = jump.valid
    assert ok.sum() > 0.3 * ok.size
    assert np.abs(jump.u[ok] - 31.6).max() < 0.02 and np.abs(jump.v[ok] + 26.4).max() < 0.02


def test_outlier_filter_marks_a_corrupted_point_invalid():
    ref = _img()
    cur = _img(0.5, 0.5).copy()
    settings = TrackerSettings(zncc_min=0.0, step=21)  # subsets do not overlap
    tr = Tracker(settings)
    tr.set_reference(ref)
    r0 = tr.track(cur)
    rows, cols = r0.grid_shape
    k = (rows // 2) * cols + cols // 2
    assert r0.valid[k] and not r0.outliers.any()
    x, y = r0.points[k].astype(int)
    # Paste a shifted copy of the texture over one subset: a confident but wrong match.
    cur[y - 10:y + 11, x - 10:x + 11] = ref[y - 7:y + 14, x - 13:x + 8]
    tr2 = Tracker(settings)
    tr2.set_reference(ref)
    r = tr2.track(cur)
    assert r.outliers[k] and not r.valid[k] and np.isnan(r.u[k])
    assert r.valid.sum() == r0.valid.sum() - 1


def test_median_test_matches_a_direct_numpy_evaluation():
    rng = np.random.default_rng(5)
    n, k = 400, 8
    points = rng.uniform(0, 100, (n, 2))
    warps = np.zeros((n, 12))
    warps[:, [0, 6]] = rng.normal(0, 0.05, (n, 2))
    warps[:, [1, 2, 7, 8]] = rng.normal(0, 0.002, (n, 4))
    warps[rng.choice(n, 20, replace=False), 0] += 3.0  # gross outliers in u
    nb = rng.integers(-1, n, (n, k))
    good = rng.random(n) > 0.1
    got = median_test(points, warps, good, nb, 3.0, 0.05)
    want = np.zeros(n, dtype=bool)
    for i in np.nonzero(good)[0]:
        js = [j for j in nb[i] if j >= 0 and good[j]]
        if len(js) < 3:
            continue
        for base in (0, 6):
            d = points[i] - points[js]
            pred = warps[js, base] + warps[js, base + 1] * d[:, 0] + warps[js, base + 2] * d[:, 1]
            med = np.median(pred)
            mad = np.median(np.abs(pred - med))
            want[i] |= abs(warps[i, base] - med) / (mad + 0.05) > 3.0
    assert want.sum() >= 15
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("kw", [dict(solver="lm"), dict(interpolation="keys"),
                                dict(interpolation="bilinear"),
                                dict(shape_function="quadratic", solver="lm")])
def test_solver_and_interpolation_options(kw):
    r = match_points(_img(), _img(0.45, -0.3), make_grid((SIZE, SIZE)).points,
                     settings=TrackerSettings(**kw), initial_displacement=np.zeros((196, 2)))
    ok = r.valid
    assert ok.mean() > 0.5
    tol = 0.02 if kw.get("interpolation", "bspline") == "bspline" else 0.03
    assert np.abs(r.u[ok] - 0.45).max() < tol and np.abs(r.v[ok] + 0.3).max() < tol


def test_match_points_uses_the_initial_warp_and_regrows_bad_guesses():
    grid = make_grid((SIZE, SIZE))
    n = len(grid.points)
    guess = np.zeros((n, 12))
    guess[:, 0], guess[:, 6] = 7.0, -4.0
    guess[::7, 0] = 40.0  # a few hopeless guesses: re-grown from the good neighbours
    r = match_points(_img(), _img(7.3, -4.2), grid.points, initial_warp=guess,
                     grid_shape=grid.grid_shape,
                     settings=TrackerSettings(shape_function="quadratic"))
    assert r.warp.shape == (n, 12) and r.grid_shape == grid.grid_shape
    ok = r.valid
    assert ok[::7].sum() > 0.7 * ok[::7].size
    assert np.abs(r.u[ok] - 7.3).max() < 0.02 and np.abs(r.v[ok] + 4.2).max() < 0.02


def test_reset_reference_restarts_from_zero():
    tr = Tracker()
    tr.set_reference(_img())
    tr.track(_img(0.5, 0.0))
    later = _img(0.5, 0.0)
    tr.reset_reference(later)
    r = tr.track(_img(0.8, 0.0))
    assert np.nanmedian(r.u) == pytest.approx(0.3, abs=0.01)
    assert tr.reference_count == 1


def test_warp_composition_matches_direct_affine_product():
    rng = np.random.default_rng(0)
    a = np.zeros((5, 12))
    b = np.zeros((5, 12))
    a[:, [0, 1, 2, 6, 7, 8]] = rng.normal(0, [2, 0.1, 0.1, 2, 0.1, 0.1], (5, 6))
    b[:, [0, 1, 2, 6, 7, 8]] = rng.normal(0, [2, 0.1, 0.1, 2, 0.1, 0.1], (5, 6))
    out = np.empty((5, 12))
    icgn.compose_warps(b, a, out)
    for k in range(5):
        Fa = np.array([[1 + a[k, 1], a[k, 2]], [a[k, 7], 1 + a[k, 8]]])
        Fb = np.array([[1 + b[k, 1], b[k, 2]], [b[k, 7], 1 + b[k, 8]]])
        F = Fb @ Fa
        assert np.allclose([out[k, 1], out[k, 2], out[k, 7], out[k, 8]],
                           [F[0, 0] - 1, F[0, 1], F[1, 0], F[1, 1] - 1])
        assert np.allclose([out[k, 0], out[k, 6]], [a[k, 0] + b[k, 0], a[k, 6] + b[k, 6]])


def test_sixteen_bit_images_track_like_eight_bit():
    pattern = SpecklePattern.random(120, 120, speckle_radius_px=2.0, seed=4)
    ref = render_speckle(pattern, (120, 120), bits=12)
    cur = render_speckle(pattern, (120, 120), bits=12,
                         displacement=lambda X, Y: (0.35 + 0 * X, -0.65 + 0 * Y))
    assert ref.dtype == np.uint16
    tr = Tracker(TrackerSettings())
    tr.set_reference(ref)
    r = tr.track(cur)
    assert r.valid.mean() > 0.9
    assert np.abs(r.u[r.valid] - 0.35).max() < 0.01 and np.abs(r.v[r.valid] + 0.65).max() < 0.01


def test_auto_smoothing_follows_the_image_noise():
    clean, noisy = _img(noise=0.5, seed=3), _img(noise=3.0, seed=3)
    for smoothing, image, expected in (("auto", clean, 0.0), ("auto", noisy, 0.7),
                                       ("on", clean, 0.7), ("off", noisy, 0.0)):
        tr = Tracker(TrackerSettings(smoothing=smoothing))
        tr.set_reference(image)
        assert tr.smoothing_sigma == expected, (smoothing, expected)
        assert tr.footprint == 21 + (6 if expected else 0)
    assert Tracker(TrackerSettings(smoothing="on", smoothing_sigma=0.0)).smoothing_sigma == 0.0
    with pytest.raises(InputError):
        TrackerSettings(smoothing="sometimes")


def test_velocity_prediction_follows_steady_motion_in_one_pass(monkeypatch):
    """Constant motion: from the third frame on the last frame-to-frame change predicts the
    field, so one IC-GN pass per frame (no pilots first), no more iterations, same accuracy."""
    from stereo_dic.core.tracking import seeding
    size = 240
    pattern = SpecklePattern.random(size, size, speckle_radius_px=2.0, seed=8)
    frames = [render_speckle(pattern.shifted(0.45 * k, -0.3 * k), (size, size), noise_std=0.5,
                             seed=k) for k in range(6)]
    passes: list[int] = []
    refine = seeding.refine

    def counted(*args, **kw):
        passes.append(1)
        return refine(*args, **kw)

    monkeypatch.setattr(seeding, "refine", counted)
    iterations, errors, last_passes = {}, {}, {}
    for velocity in (False, True):
        tr = Tracker(TrackerSettings(step=8, velocity_prediction=velocity))
        tr.set_reference(frames[0])
        for img in frames[1:]:
            passes.clear()
            r = tr.track(img)
        last_passes[velocity] = len(passes)
        iterations[velocity] = float(np.mean(r.iterations[r.valid]))
        k = len(frames) - 1
        errors[velocity] = float(np.max(np.hypot(r.u[r.valid] - 0.45 * k,
                                                 r.v[r.valid] + 0.3 * k)))
    assert last_passes == {False: 2, True: 1}, last_passes
    assert iterations[True] <= iterations[False], iterations
    assert errors[True] < 0.02 and errors[False] < 0.02, errors


@pytest.mark.parametrize("update", ["never", "every_n"])
def test_a_restored_tracker_goes_on_exactly_where_the_saved_one_was(update):
    """state() then restore() into a new tracker: the next frames give identical results,
    whether or not the reference has moved since, with the pre-smoothing chosen as before."""
    settings = TrackerSettings(step=12, reference_update=update, reference_update_every=2)
    frames = [_img(0.3 * k, -0.2 * k, noise=3.0, seed=k) for k in range(7)]
    saved = Tracker(settings)
    saved.set_reference(frames[0])
    assert saved.smoothing_sigma == 0.7  # noisy: auto smoothing on
    for img in frames[1:4]:
        saved.track(img)
    state = saved.state()
    assert (state.updated is not None) == (update == "every_n")
    restored = Tracker(settings)
    restored.restore(state)
    assert restored.smoothing_sigma == saved.smoothing_sigma
    for img in frames[4:]:
        a, b = saved.track(img), restored.track(img)
        np.testing.assert_array_equal(a.valid, b.valid)
        np.testing.assert_array_equal(a.u[a.valid], b.u[b.valid])
        np.testing.assert_array_equal(a.sigma[a.valid], b.sigma[b.valid])
        assert a.reference_count == b.reference_count
    assert np.nanmedian(b.u) == pytest.approx(1.8, abs=0.02)
    with pytest.raises(TrackingError):
        Tracker(settings).state()
