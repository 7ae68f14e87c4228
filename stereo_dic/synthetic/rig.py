"""The default virtual stereo rig.

World frame = specimen frame (as the interface's ``specimen`` frame): origin at the specimen
centre, x to the right in the left image, z the specimen normal pointing towards the cameras,
y = z x x (up in the images). Both cameras stand ``distance`` from the origin, symmetric about
the z axis, converging on the origin with ``stereo_angle_deg`` between their optical axes.
"""
from __future__ import annotations

import math

import numpy as np

from stereo_dic.core.stereo.camera import CameraModel, StereoRig
from stereo_dic.errors import InputError
from stereo_dic.synthetic.render import look_at

#: OpenCV distortion (k1, k2, p1, p2, k3) of the two default lenses: mild barrel distortion
LEFT_DISTORTION = (-0.08, 0.12, 2e-4, -1e-4, 0.0)
RIGHT_DISTORTION = (-0.07, 0.10, -1e-4, 2e-4, 0.0)


def default_rig(width: int = 1024, height: int = 768, *, distance: float = 0.5,
                stereo_angle_deg: float = 25.0, field_width: float = 0.13,
                distortion: bool = True, skew: float = 0.0) -> StereoRig:
    """Two cameras ``distance`` (m) from the origin seeing about ``field_width`` (m) across.

    The focal length follows from the field of view (about 4800 px for 1024 px at the
    defaults, a 25 mm lens on 5 um pixels); the two cameras differ slightly in focal length,
    principal point and distortion, as real ones do. ``skew``: K[0][1] of both cameras (px),
    as calibrations that estimate it deliver (the right camera's is 0.8 times the left's).
    """
    if width < 16 or height < 16 or distance <= 0 or field_width <= 0:
        raise InputError("default_rig needs an image of at least 16 x 16 px and positive sizes")
    if not 0 < stereo_angle_deg < 120:
        raise InputError("stereo angle must lie between 0 and 120 degrees")
    half = math.radians(stereo_angle_deg) / 2
    fx = width * distance / field_width
    cams = []
    for side, sign, df, dc, dist, s in (
            ("left", -1, 1.0, (3.1, -2.3), LEFT_DISTORTION, skew),
            ("right", 1, 1.004, (-2.2, 1.7), RIGHT_DISTORTION, 0.8 * skew)):
        f = fx * df
        K = np.array([[f, s, (width - 1) / 2 + dc[0] * width / 1024],
                      [0.0, f * 1.0003, (height - 1) / 2 + dc[1] * width / 1024],
                      [0.0, 0.0, 1.0]])
        center = distance * np.array([sign * math.sin(half), 0.0, math.cos(half)])
        R, t = look_at(center, np.zeros(3))
        cams.append(CameraModel(K, np.array(dist if distortion else np.zeros(5)), width, height,
                                R, t, name=side))
    return StereoRig(cams[0], cams[1])
