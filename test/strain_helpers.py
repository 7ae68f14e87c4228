"""Rendered stereo views of a flat speckle plate (in-plane deformation or rigid motion), for the
strain and export tests."""
from __future__ import annotations

import numpy as np

from stereo_dic.synthetic.speckle import SpecklePattern

WIDTH, HEIGHT = 512, 384
FIELD_WIDTH = 0.065  # m across the left image: 127 um/px, 10 px step = 1.27 mm


def plate_pattern() -> tuple[SpecklePattern, float]:
    metres_per_px = FIELD_WIDTH / WIDTH
    half = 0.045
    n_px = int(2 * half / metres_per_px)
    pattern = SpecklePattern.random(n_px, n_px, speckle_radius_px=2.0, density=0.6, seed=5)
    return pattern.scaled(metres_per_px).shifted(-half, -half), metres_per_px


def render_plate(camera, pattern, *, plane_R=None, plane_t=None, displacement=None,
                 seed: int = 0) -> np.ndarray:
    """The plate z = 0 of the plane frame (plane_R, plane_t), deformed in-plane by
    ``displacement(X, Y)`` (metres, material coordinates), 3 x 3 samples per pixel."""
    from stereo_dic.synthetic.render import PixelSampling, intersect_plane, normalized_sample_rays
    from stereo_dic.synthetic.speckle import inverse_map, sensor_response, to_digital

    sampling = PixelSampling(3, "gauss")
    xn, yn = normalized_sample_rays(camera, sampling)
    X, Y = intersect_plane(camera, xn, yn, np.eye(3) if plane_R is None else plane_R,
                           np.zeros(3) if plane_t is None else plane_t)
    if displacement is not None:
        X, Y, _ = inverse_map(displacement, X, Y, tol=1e-12)
    texture = pattern.weighted_texture(X, Y, sampling.offsets()[2])
    return to_digital(0.1 + 0.8 * sensor_response(texture), noise_std=1.0, seed=seed)
