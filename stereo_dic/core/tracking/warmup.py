"""Compile the tracking kernels (or load them from numba's cache) before a stream needs them.

numba compiles a kernel at its first call for the argument types of that call, and compiling
holds the GIL. In a live node the first call comes with the first reference image, so without
a warm-up the node's executor thread stalls for the compile (15-25 s on a fresh install, a
few seconds when only some signatures are cached): the camera subscriptions overflow, images
are lost and the stereo node gives up the first pairs. A node therefore calls ``warm_up``
before it subscribes; with a warm cache it costs a fraction of a second, and nothing for
settings this process has already warmed (an offline graph, composed nodes, the tests).

The warm-up runs the public ``Tracker`` path itself (``set_reference`` then ``track``, with and
without points and initial guesses, as the tracker nodes and the stereo matching call it) on a
small synthetic speckle image of each image type, so exactly the signatures a stream uses are
compiled, and none is listed by hand here.
"""
from __future__ import annotations

import time
from collections.abc import Iterable

import numpy as np

from stereo_dic.core.tracking.tracker import Tracker, TrackerSettings

#: the image types a camera delivers (mono8, mono16; colour is converted to mono8)
CAMERA_DTYPES: tuple[type, ...] = (np.uint8, np.uint16)
_WARMED: set[tuple] = set()  # (settings, dtypes, given_points) warmed in this process


def speckle_pair(size: int, dtype: type = np.uint8, *, shift: float = 0.3,
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A small speckle image of integer ``dtype`` (low-pass filtered noise) and the same
    pattern shifted by ``shift`` px in x and y, exactly: both are made in the Fourier domain,
    where a periodic pattern shifts without interpolation (numpy only: the synthetic renderer
    has kernels of its own to compile)."""
    rng = np.random.default_rng(seed)
    k = np.fft.fftfreq(size)
    kx, ky = np.meshgrid(k, k)
    spectrum = np.fft.fft2(rng.random((size, size))) * np.exp(-2 * (np.pi * 1.5) ** 2
                                                              * (kx ** 2 + ky ** 2))
    spectrum[0, 0] = 0.0
    turn = np.exp(-2j * np.pi * shift * (kx + ky))
    images = [np.fft.ifft2(spectrum).real, np.fft.ifft2(spectrum * turn).real]
    lo, hi = images[0].min(), images[0].max()
    top = 0.8 * float(np.iinfo(dtype).max)
    return tuple((10 + (img - lo) / (hi - lo) * top).astype(dtype) for img in images)


def _warm_scattered(s: TrackerSettings, dtype: type, size: int) -> None:
    """Two clusters of 3 x 3 points far apart (two parts of the 6-nearest-neighbour graph,
    each prepared in its own box), a cold start over the parts, then a warm frame."""
    size = 3 * size
    reference, moved = speckle_pair(size, dtype)
    m = s.subset_size + s.target_margin + 4
    points = np.array([(c + dx, c + dy) for c in (m, size - m - 12) for dx in (0, 6, 12)
                       for dy in (0, 6, 12)], dtype=np.float64)
    tracker = Tracker(s)
    tracker.set_reference(reference, points)
    tracker.track(moved)
    tracker.track(moved)


def warm_up(settings: TrackerSettings, *, dtypes: Iterable[type] = CAMERA_DTYPES,
            given_points: bool = False, scattered: bool = False) -> float:
    """Run ``settings``' tracker once per image type on a synthetic pair; returns the seconds
    (0 when this process has run the same warm-up already: compiled kernels stay compiled).

    ``given_points``: also the path of a tracker handed points, a grid shape and initial warps
    (the right camera's seeds, the stereo matching) besides its own grid. ``scattered``: also
    points in separate clusters without a grid, seeded (the fast gauges' nodes)."""
    key = (settings, tuple(dtypes), given_points, scattered)
    if key in _WARMED:
        return 0.0
    t0 = time.perf_counter()
    s = settings
    size = max(96, 5 * s.subset_size + 2 * s.target_margin)
    for dtype in dtypes:
        reference, moved = speckle_pair(size, dtype)
        tracker = Tracker(s)
        tracker.set_reference(reference)
        tracker.track(moved)
        tracker.track(moved)  # a warm frame: the previous warps as the guess
        if given_points:
            points, shape = tracker.points, tracker.grid_shape
            guess = np.full((len(points), 2), 0.25)
            tracker = Tracker(s)
            tracker.set_reference(reference, points, grid_shape=shape, initial_guess=guess)
            tracker.track(moved)
        if scattered:
            _warm_scattered(s, dtype, size)
    _WARMED.add(key)
    return time.perf_counter() - t0
