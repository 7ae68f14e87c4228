"""The simplified 3D reconstruction for originally flat specimens ([Nguyen thesis], Appendix C).

The ``reconstruction: planar`` mode. Both cameras lie in the object frame's XZ plane, camera 1
at (-c1, 0, l1) and camera 2 at (c2, 0, l2), their optical axes meet at the object-frame origin
on the flat specimen (Z towards the cameras), at angles alpha_i from the normal; magnifications
m_i (metres per pixel at distance h_i = sqrt(c_i^2 + l_i^2)). Then an image point maps to the
object plane in closed form (Eq. C.1, C.2), two object-plane points give the 3D point (C.3),
and the displacement is the difference from the reference (C.4). No stereo matching: the
reference correspondence comes from the plane itself.

Notes on the seed's formulas, checked against the ray geometry (see the tests):
- C.1b / C.2b use the object-plane X_i (not the pixel x_i): Y_1 = m_1 y_1 (1 + X_1 sin a1 / h1).
- C.3a as printed has d1 l1 in the numerator; the ray intersection gives
  X = X1 - d1 l2 (X1 - X2) / (d1 l2 + d2 l1) (the two agree only when l1 = l2).
- C.3b, Y = Y1 Y2 (l2 - l1) / (Y1 l2 - Y2 l1), is 0/0 for a symmetric rig (l1 = l2), so Y is
  taken from the rays instead: the mean of Y_i (1 - Z / l_i).
- Image coordinates (x_i, y_i) are relative to the principal point with y pointing *up* (the
  object Y axis); ``image_coordinates`` converts OpenCV pixels (y down).

Its assumptions - the alignment above, no lens distortion, no camera roll - are what the
general method (``triangulation.py``) does not need; ``test_stereo_planar.py`` shows both
methods agree on an aligned rig and how the planar one drifts on a misaligned one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stereo_dic.errors import InputError


@dataclass(frozen=True)
class PlanarGeometry:
    """The parameters of Eq. C.1-C.3 (lengths in metres, angles in radians).

    ``planar.PlanarRigParameters`` (from a calibration) is one; any object with the same
    attribute names can be passed wherever a ``PlanarGeometry`` is expected.
    """

    m1: float
    m2: float
    c1: float
    c2: float
    l1: float
    l2: float
    alpha1: float | None = None
    alpha2: float | None = None
    principal_point1: tuple[float, float] = (0.0, 0.0)
    principal_point2: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("m1", "m2", "c1", "c2", "l1", "l2"):
            if not getattr(self, name) > 0:
                raise InputError(f"planar geometry: {name} must be positive ([Nguyen thesis], C.3)")
        if self.alpha1 is None:
            object.__setattr__(self, "alpha1", math.atan2(self.c1, self.l1))
        if self.alpha2 is None:
            object.__setattr__(self, "alpha2", math.atan2(self.c2, self.l2))

    @property
    def h1(self) -> float:
        """Distance of camera 1 from the object-frame origin (m)."""
        return math.hypot(self.c1, self.l1)

    @property
    def h2(self) -> float:
        """Distance of camera 2 from the object-frame origin (m)."""
        return math.hypot(self.c2, self.l2)


def _h(p) -> tuple[float, float]:
    return math.hypot(p.c1, p.l1), math.hypot(p.c2, p.l2)


def image_coordinates(pixels, principal_point) -> np.ndarray:
    """OpenCV pixels (N, 2), y down -> the seed's image coordinates (x right, y up)."""
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    cx, cy = principal_point
    return np.c_[px[:, 0] - cx, cy - px[:, 1]]


def pixels_from_image_coordinates(xy, principal_point) -> np.ndarray:
    """Inverse of ``image_coordinates``."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    cx, cy = principal_point
    return np.c_[xy[:, 0] + cx, cy - xy[:, 1]]


def object_plane_points(p, xy1, xy2) -> tuple[np.ndarray, np.ndarray]:
    """Eq. C.1 and C.2: image coordinates of both cameras -> (X_i, Y_i) on the object plane."""
    xy1 = np.asarray(xy1, dtype=np.float64).reshape(-1, 2)
    xy2 = np.asarray(xy2, dtype=np.float64).reshape(-1, 2)
    h1, h2 = _h(p)
    s1, c1 = math.sin(p.alpha1), math.cos(p.alpha1)
    s2, c2 = math.sin(p.alpha2), math.cos(p.alpha2)
    x1, y1 = xy1[:, 0], xy1[:, 1]
    x2, y2 = xy2[:, 0], xy2[:, 1]
    X1 = h1 * p.m1 * x1 / (h1 * c1 - p.m1 * x1 * s1)
    Y1 = p.m1 * y1 * (1.0 + X1 * s1 / h1)
    X2 = h2 * p.m2 * x2 / (h2 * c2 + p.m2 * x2 * s2)
    Y2 = p.m2 * y2 * (1.0 - X2 * s2 / h2)
    return np.c_[X1, Y1], np.c_[X2, Y2]


def intersect(p, plane1, plane2) -> np.ndarray:
    """Eq. C.3: object-plane points of both cameras -> (X, Y, Z) (N, 3) in the object frame."""
    X1, Y1 = plane1[:, 0], plane1[:, 1]
    X2, Y2 = plane2[:, 0], plane2[:, 1]
    d1 = p.c1 + X1
    d2 = p.c2 - X2
    den = d1 * p.l2 + d2 * p.l1
    Z = p.l1 * p.l2 * (X1 - X2) / den
    X = X1 - d1 * Z / p.l1
    Y = 0.5 * (Y1 * (1.0 - Z / p.l1) + Y2 * (1.0 - Z / p.l2))
    return np.c_[X, Y, Z]


def planar_reconstruct(p, xy1, xy2) -> np.ndarray:
    """Eq. C.1-C.3 in one call: image coordinates -> 3D points in the object frame."""
    return intersect(p, *object_plane_points(p, xy1, xy2))


def corresponding_points(p, xy1) -> np.ndarray:
    """Camera-2 image coordinates of the flat specimen's points seen at ``xy1`` by camera 1.

    The reference correspondence without stereo matching: C.1 puts camera 1's point on the
    object plane, the inverse of C.2 brings it into camera 2. (Reading the seed's "same pixel
    in both images" literally is off by the keystone of the tilted views, ~2 X sin(a)/h.)
    """
    xy1 = np.asarray(xy1, dtype=np.float64).reshape(-1, 2)
    plane1, _ = object_plane_points(p, xy1, xy1)
    X, Y = plane1[:, 0], plane1[:, 1]
    _, h2 = _h(p)
    s2, c2 = math.sin(p.alpha2), math.cos(p.alpha2)
    x2 = X * h2 * c2 / (p.m2 * (h2 - X * s2))
    y2 = Y / (p.m2 * (1.0 - X * s2 / h2))
    return np.c_[x2, y2]


class PlanarReconstructor:
    """Reference state and Eq. C.4 for the ``reconstruction: planar`` mode.

    ``geometry``: a ``PlanarGeometry`` or ``planar.PlanarRigParameters`` (from a calibration
    via ``planar.planar_parameters``). ``set_reference`` / ``update`` take the seed's image
    coordinates (``image_coordinates``); the ``*_pixels`` variants take pixels and use the
    geometry's principal points. The result is in the object frame (origin where the optical
    axes meet the specimen, Z its normal towards the cameras, X along the baseline).
    """

    def __init__(self, geometry) -> None:
        self.geometry = geometry
        self.xyz_ref: np.ndarray | None = None

    def set_reference(self, xy1, xy2=None) -> np.ndarray:
        """Reference points; without ``xy2`` camera 2's come from ``corresponding_points``."""
        if xy2 is None:
            xy2 = corresponding_points(self.geometry, xy1)
        self.xyz_ref = planar_reconstruct(self.geometry, xy1, xy2)
        return self.xyz_ref

    def update(self, xy1, xy2) -> tuple[np.ndarray, np.ndarray]:
        """Current (X, Y, Z) and the displacement (dX, dY, dZ) from the reference (C.4)."""
        if self.xyz_ref is None:
            raise InputError("no planar reference: call set_reference with the first pair")
        xyz = planar_reconstruct(self.geometry, xy1, xy2)
        if xyz.shape != self.xyz_ref.shape:
            raise InputError(f"{len(xyz)} points but the reference has {len(self.xyz_ref)}")
        return xyz, xyz - self.xyz_ref

    def _principal_points(self):
        g = self.geometry
        return (getattr(g, "principal_point1", (0.0, 0.0)),
                getattr(g, "principal_point2", (0.0, 0.0)))

    def reference_right_pixels(self, left_px) -> np.ndarray:
        """Camera 2's points of interest (pixels) for camera 1's: the right tracker's seeds."""
        pp1, pp2 = self._principal_points()
        xy2 = corresponding_points(self.geometry, image_coordinates(left_px, pp1))
        return pixels_from_image_coordinates(xy2, pp2)

    def set_reference_pixels(self, left_px, right_px=None) -> np.ndarray:
        pp1, pp2 = self._principal_points()
        xy2 = None if right_px is None else image_coordinates(right_px, pp2)
        return self.set_reference(image_coordinates(left_px, pp1), xy2)

    def update_pixels(self, left_px, right_px) -> tuple[np.ndarray, np.ndarray]:
        pp1, pp2 = self._principal_points()
        return self.update(image_coordinates(left_px, pp1), image_coordinates(right_px, pp2))
