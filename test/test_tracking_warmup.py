"""The kernel warm-up a node runs before it subscribes: after it, tracking a real-sized stream
(either image type, the left camera's grid, the right camera's seeds, the stereo matching's
quadratic subsets) compiles nothing more, so no compile stalls a node mid-stream."""
from __future__ import annotations

import numpy as np
import pytest

from stereo_dic.core.tracking import grid, icgn, interpolation, seeding, warmup
from stereo_dic.core.tracking.tracker import Tracker, TrackerSettings
from stereo_dic.core.tracking.warmup import speckle_pair, warm_up
from stereo_dic.synthetic.speckle import SpecklePattern, render_speckle


def _signatures() -> dict[str, int]:
    """{kernel: number of compiled signatures} of the tracking modules' numba kernels."""
    out = {}
    for module in (grid, icgn, interpolation, seeding):
        for name, obj in vars(module).items():
            if hasattr(obj, "signatures") and hasattr(obj, "py_func"):
                out[f"{module.__name__}.{name}"] = len(obj.signatures)
    return out


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_the_speckle_pair_is_shifted_as_said(dtype):
    reference, moved = speckle_pair(120, dtype, shift=0.3)
    assert reference.dtype == dtype and reference.std() > 0.1 * reference.mean()
    t = Tracker(TrackerSettings(subset_size=21, step=10))
    t.set_reference(reference)
    r = t.track(moved)
    assert r.valid.mean() > 0.9
    np.testing.assert_allclose(np.median(r.u[r.valid]), 0.3, atol=0.02)
    np.testing.assert_allclose(np.median(r.v[r.valid]), 0.3, atol=0.02)


def test_a_warm_up_runs_once_per_process():
    settings = TrackerSettings(subset_size=19)
    warmup._WARMED.discard((settings, warmup.CAMERA_DTYPES, False))
    assert warm_up(settings) > 0
    assert warm_up(settings) == 0.0


def test_after_the_warm_up_a_real_stream_compiles_nothing():
    warmup._WARMED.clear()  # run it here, whatever ran before in this process
    for settings in (TrackerSettings(), TrackerSettings(shape_function="quadratic")):
        assert warm_up(settings, given_points=True) > 0
    before = _signatures()
    assert sum(before.values()) >= 5  # the warm-up did compile (or load) the kernels
    pattern = SpecklePattern.random(640, 480, speckle_radius_px=2.5, seed=3)
    frames = [render_speckle(pattern, (480, 640), seed=k, noise_std=1.0,
                             displacement=lambda X, Y, k=k: (0.0 * X + 0.4 * k, 0.0 * Y - 0.2 * k))
              for k in range(3)]
    for dtype in (np.uint8, np.uint16):
        images = [f.astype(dtype) * (257 if dtype == np.uint16 else 1) for f in frames]
        for settings in (TrackerSettings(), TrackerSettings(shape_function="quadratic")):
            left = Tracker(settings)
            left.set_reference(images[0])
            for img in images[1:]:
                assert left.track(img).valid.mean() > 0.8
            right = Tracker(settings)
            right.set_reference(images[0], left.points + 0.5, grid_shape=left.grid_shape,
                                valid=left.inside, initial_guess=np.zeros((len(left.points), 2)))
            right.track(images[1])
    after = _signatures()
    assert after == before, {k: (before.get(k), v) for k, v in after.items()
                             if before.get(k) != v}
