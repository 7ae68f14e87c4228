"""Parameters of the simplified flat-specimen method ([Nguyen thesis], Appendix C) from a
calibration.

The method (reconstruction in ``planar_method.py``) assumes both cameras lie in the
XZ plane of an object frame on the specimen (Z its normal towards the cameras), camera 1 at
(-c1, 0, l1) and camera 2 at (c2, 0, l2), both optical axes passing through the origin at
angles alpha_i from the normal, no camera roll (image x in the XZ plane) and no distortion;
m_i = h_i / f_i is the magnification (metres per pixel) at the distance h_i = sqrt(c_i^2 + l_i^2)
(Eq. C.5 with the focal length f_i in pixels).

``planar_parameters`` derives them from a full stereo calibration and a specimen plane, and
says how far the real rig is from those assumptions (``alignment``): where the two optical
axes meet the plane and how far apart, how far each camera sits out of the XZ plane, each
camera's roll, the actual angle of each axis to the normal, and the lens distortion the
method ignores. The object frame: origin midway between the two axis/plane intersections,
Z the plane normal towards the cameras, X along the baseline projected onto the plane
(camera 1 to camera 2), Y = Z x X (up in the images).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stereo_dic.core.stereo.camera import CameraModel, StereoRig
from stereo_dic.core.stereo.planar_method import PlanarGeometry
from stereo_dic.errors import CalibrationError


@dataclass(frozen=True)
class PlanarRigParameters(PlanarGeometry):
    """m_i (m/px), c_i, l_i, h_i (m), alpha_i (rad) of Eq. C.1-C.4; camera 1 is the left one.

    The ``PlanarGeometry`` of a calibrated rig plus where it puts the object frame and how
    well the rig meets the method's assumptions. ``principal_point1/2`` are the pixel origins
    of the seed's image coordinates (use ``planar_method.image_coordinates``);
    ``object_rotation`` and ``object_origin`` map the left optical frame into the object
    frame: X_obj = object_rotation (X_left - object_origin).
    """

    object_rotation: np.ndarray = field(default_factory=lambda: np.eye(3), compare=False)
    object_origin: np.ndarray = field(default_factory=lambda: np.zeros(3), compare=False)
    alignment: dict = field(default_factory=dict, compare=False)

    @property
    def aligned(self) -> bool:
        return bool(self.alignment.get("aligned", False))

    def to_dict(self) -> dict:
        return {
            "m1": self.m1, "m2": self.m2, "c1": self.c1, "c2": self.c2, "l1": self.l1,
            "l2": self.l2, "alpha1": self.alpha1, "alpha2": self.alpha2, "h1": self.h1,
            "h2": self.h2, "principal_point1": list(self.principal_point1),
            "principal_point2": list(self.principal_point2),
            "object_rotation": np.asarray(self.object_rotation).tolist(),
            "object_origin": np.asarray(self.object_origin).tolist(),
            "alignment": self.alignment,
        }


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if n < 1e-15:
        raise CalibrationError("planar parameters: degenerate geometry (zero-length vector)")
    return v / n


def _axis_on_plane(centre, axis, p0, normal) -> np.ndarray:
    cos = float(normal @ axis)
    if abs(cos) < 1e-9:
        raise CalibrationError("planar parameters: an optical axis is parallel to the plane")
    s = float(normal @ (p0 - centre)) / cos
    if s <= 0:
        raise CalibrationError("planar parameters: the plane lies behind a camera")
    return centre + s * axis


def _line_distance(c1, a1, c2, a2) -> float:
    """Closest distance between two lines (point, unit direction)."""
    cross = np.cross(a1, a2)
    n = float(np.linalg.norm(cross))
    if n < 1e-12:
        return float(np.linalg.norm(np.cross(c2 - c1, a1)))
    return abs(float((c2 - c1) @ cross)) / n


def _max_distortion_px(cam: CameraModel) -> float:
    """Largest shift the lens distortion causes at the image corners and edge midpoints."""
    w, h = cam.width - 1, cam.height - 1
    px = np.array([[0, 0], [w, 0], [0, h], [w, h], [w / 2, 0], [0, h / 2], [w, h / 2],
                   [w / 2, h]], dtype=np.float64)
    return float(np.max(np.linalg.norm(cam.undistort_pixels(px) - px, axis=1)))


def planar_parameters(rig: StereoRig, plane_R, plane_t, *, tolerance_deg: float = 0.5,
                      tolerance_rel: float = 0.01) -> PlanarRigParameters:
    """Seed 000's m_i, c_i, l_i, alpha_i, h_i from a calibrated rig and the specimen plane.

    ``plane_R``, ``plane_t`` place the plane in the left optical frame (X_left = plane_R X +
    plane_t, the plane being z = 0 of that frame), e.g. a target pose from the calibration with
    the target lying on the specimen. ``alignment["aligned"]`` is True when the rig meets the
    method's assumptions within ``tolerance_deg`` (angles) and ``tolerance_rel`` (distances
    relative to h).
    """
    rig = rig.in_left_frame()
    plane_R = np.asarray(plane_R, dtype=np.float64).reshape(3, 3)
    p0 = np.asarray(plane_t, dtype=np.float64).ravel()
    cams = (rig.left, rig.right)
    centres = [c.center for c in cams]
    axes = [c.R.T @ np.array([0.0, 0.0, 1.0]) for c in cams]
    normal = _unit(plane_R[:, 2])
    if normal @ (centres[0] - p0) < 0:  # the seed's Z points towards the cameras
        normal = -normal
    hits = [_axis_on_plane(c, a, p0, normal) for c, a in zip(centres, axes, strict=True)]
    origin = 0.5 * (hits[0] + hits[1])
    baseline = centres[1] - centres[0]
    X = _unit(baseline - (baseline @ normal) * normal)
    Z = normal
    Y = np.cross(Z, X)
    R_obj = np.vstack([X, Y, Z])
    q = [R_obj @ (c - origin) for c in centres]
    c1, l1 = -q[0][0], q[0][2]
    c2, l2 = q[1][0], q[1][2]
    if min(c1, c2, l1, l2) <= 0:
        raise CalibrationError(
            "planar parameters: the cameras are not on opposite sides of the specimen normal "
            f"(c1 {c1:.4f} m, c2 {c2:.4f} m, l1 {l1:.4f} m, l2 {l2:.4f} m); the simplified "
            "method does not apply to this rig")
    h1, h2 = math.hypot(c1, l1), math.hypot(c2, l2)
    alpha1, alpha2 = math.atan2(c1, l1), math.atan2(c2, l2)
    m1, m2 = h1 / cams[0].K[0, 0], h2 / cams[1].K[0, 0]

    actual_alpha = [math.acos(float(np.clip(-a @ Z, -1, 1))) for a in axes]
    # roll: the camera's image x axis should lie in the XZ plane (perpendicular to Y)
    roll = [math.degrees(math.asin(float(np.clip(c.R[0] @ Y, -1, 1)))) for c in cams]
    h_mean = 0.5 * (h1 + h2)
    misses = [float(np.linalg.norm(hit - origin)) for hit in hits]
    alignment = {
        "axis_miss_on_plane_m": float(np.linalg.norm(hits[0] - hits[1])),
        "axis_hit_from_origin_m": misses,
        "axes_closest_distance_m": _line_distance(centres[0], axes[0], centres[1], axes[1]),
        "out_of_xz_plane_m": [float(q[0][1]), float(q[1][1])],
        "alpha_model_deg": [math.degrees(alpha1), math.degrees(alpha2)],
        "alpha_actual_deg": [math.degrees(a) for a in actual_alpha],
        "roll_deg": roll,
        "aspect_ratio_fy_fx": [float(c.K[1, 1] / c.K[0, 0]) for c in cams],
        "max_distortion_px": [_max_distortion_px(c) for c in cams],
        "skew": [c.skew for c in cams],  # K[0][1]: the closed form has no skew (PlanarCheck)
    }
    angle_dev = max(abs(math.degrees(a - b)) for a, b in
                    zip(actual_alpha, (alpha1, alpha2), strict=True))
    dist_dev = max(alignment["axis_miss_on_plane_m"], *map(abs, alignment["out_of_xz_plane_m"]))
    alignment["aligned"] = bool(angle_dev <= tolerance_deg
                                and max(map(abs, roll)) <= tolerance_deg
                                and dist_dev <= tolerance_rel * h_mean)
    alignment["summary"] = (
        f"optical axes meet the plane {alignment['axis_miss_on_plane_m'] * 1e3:.2f} mm apart; "
        f"cameras {abs(q[0][1]) * 1e3:.2f} / {abs(q[1][1]) * 1e3:.2f} mm out of the XZ plane; "
        f"roll {roll[0]:.2f} / {roll[1]:.2f} deg; axis angle off the model by {angle_dev:.3f} "
        f"deg; distortion up to {max(alignment['max_distortion_px']):.1f} px ignored"
        + (f"; skew {alignment['skew'][0]:.4g} / {alignment['skew'][1]:.4g} ignored"
           if any(alignment["skew"]) else ""))
    return PlanarRigParameters(
        m1=m1, m2=m2, c1=c1, c2=c2, l1=l1, l2=l2, alpha1=alpha1, alpha2=alpha2,
        principal_point1=(float(cams[0].K[0, 2]), float(cams[0].K[1, 2])),
        principal_point2=(float(cams[1].K[0, 2]), float(cams[1].K[1, 2])),
        object_rotation=R_obj, object_origin=origin, alignment=alignment)


class PlanarMethod:
    """Seed 000's closed form (Eq. C.1-C.3) on a calibrated rig, as a triangulation.

    ``plane_R``, ``plane_t`` place the flat specimen in the left optical frame (X_left =
    plane_R X + plane_t, the specimen being z = 0), e.g. ``triangulation.specimen_frame`` of
    the reference points (``plane_R`` = its rotation transposed, ``plane_t`` its origin).
    ``points`` takes the pixels as the cameras saw them - the method ignores lens distortion,
    which is one of its assumptions - and returns 3D points in the left optical frame.
    """

    def __init__(self, rig: StereoRig, plane_R, plane_t) -> None:
        self.rig = rig
        self.plane_R = np.asarray(plane_R, dtype=np.float64).reshape(3, 3)
        self.plane_t = np.asarray(plane_t, dtype=np.float64).ravel()
        self.parameters = planar_parameters(rig, self.plane_R, self.plane_t)

    def points(self, left_px, right_px) -> np.ndarray:
        """Pixels of both cameras (N, 2) -> (N, 3) metres in the left optical frame."""
        from stereo_dic.core.stereo.planar_method import image_coordinates, planar_reconstruct
        p = self.parameters
        xy1 = image_coordinates(left_px, p.principal_point1)
        xy2 = image_coordinates(right_px, p.principal_point2)
        obj = planar_reconstruct(p, xy1, xy2)
        # X_obj = R_obj (X_left - origin)  ->  X_left = R_obj^T X_obj + origin (row vectors)
        return obj @ np.asarray(p.object_rotation) + np.asarray(p.object_origin)


#: what ``check_planar_rig`` allows by default: 0.1 % of the displacement
PLANAR_ERROR_BUDGET = 1e-3


@dataclass(frozen=True)
class PlanarCheck:
    """What the flat-specimen method costs on a rig: displacement errors against the rig's
    full calibration, relative to the displacement.

    ``relative_error``: the worst over a displacement along each specimen axis (x, y in the
    plane, z out of it) of RMS |error| / |displacement| over the points, ``by_axis`` each of
    them; ``geometry_error``: the same with the lens distortion left out (axis offsets, roll,
    aspect ratio alone), so that ``relative_error - geometry_error`` is roughly what the
    ignored distortion adds. ``alignment``: ``PlanarRigParameters.alignment`` (the deviations
    themselves).
    """

    relative_error: float
    geometry_error: float
    by_axis: dict
    budget: float
    alignment: dict

    @property
    def within_budget(self) -> bool:
        return bool(self.relative_error <= self.budget)

    def summary(self) -> str:
        a = self.alignment
        return (f"planar reconstruction: displacement error {100 * self.relative_error:.3g} % "
                f"(budget {100 * self.budget:.3g} %; without lens distortion "
                f"{100 * self.geometry_error:.3g} %); optical axes meet the specimen "
                f"{a['axis_miss_on_plane_m'] * 1e3:.3g} mm apart, cameras "
                f"{abs(a['out_of_xz_plane_m'][0]) * 1e3:.3g} / "
                f"{abs(a['out_of_xz_plane_m'][1]) * 1e3:.3g} mm out of the XZ plane, roll "
                f"{a['roll_deg'][0]:.3g} / {a['roll_deg'][1]:.3g} deg, distortion up to "
                f"{max(a['max_distortion_px']):.3g} px"
                + (f", skew {a['skew'][0]:.3g} / {a['skew'][1]:.3g}" if any(a["skew"]) else ""))

    def to_dict(self) -> dict:
        """Flat: one number (or a pair of them, per camera) per key."""
        return {"relative_error": self.relative_error, "geometry_error": self.geometry_error,
                **{f"relative_error_{axis}": e for axis, e in self.by_axis.items()},
                "budget": self.budget, "within_budget": self.within_budget,
                **{k: v for k, v in self.alignment.items() if k != "summary"}}


def _without_distortion(rig: StereoRig) -> StereoRig:
    def plain(c: CameraModel) -> CameraModel:
        return CameraModel(c.K, np.zeros_like(c.dist), c.width, c.height, c.R, c.t, c.name)
    return StereoRig(plain(rig.left), plain(rig.right))


def _relative_errors(rig: StereoRig, plane_R, plane_t, points: np.ndarray,
                     step: float) -> dict:
    """RMS error of the planar displacement / displacement, per specimen axis."""
    rig = rig.in_left_frame()
    method = PlanarMethod(rig, plane_R, plane_t)
    ref = method.points(rig.left.project(points), rig.right.project(points))
    out = {}
    for name, axis in zip("xyz", np.asarray(plane_R).T, strict=True):
        d = step * axis
        moved = points + d
        cur = method.points(rig.left.project(moved), rig.right.project(moved))
        err = (cur - ref) - d
        out[name] = float(np.sqrt(np.nanmean(np.sum(err ** 2, axis=1)))) / step
    return out


def check_planar_rig(rig: StereoRig, plane_R, plane_t, points, *,
                     budget: float = PLANAR_ERROR_BUDGET) -> PlanarCheck:
    """How well the flat-specimen method reproduces displacements on this rig.

    ``points`` (N, 3): reference points on the specimen in the left optical frame (the
    triangulated reference pair). Each is moved by 1 % of the points' extent along each
    specimen axis, projected through the full calibration (distortion included) and
    reconstructed with ``PlanarMethod``; the error is relative to the displacement, which it
    is proportional to for small displacements (the [Nguyen thesis] method maps pixels to the object
    frame with a fixed, slightly wrong geometry). Raises ``CalibrationError`` when the rig
    does not fit the method at all (see ``planar_parameters``).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < 3:
        raise CalibrationError("check_planar_rig needs at least 3 reference points")
    step = 0.01 * float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    if not step > 0:
        raise CalibrationError("check_planar_rig: the reference points have no extent")
    by_axis = _relative_errors(rig, plane_R, plane_t, pts, step)
    geometry = _relative_errors(_without_distortion(rig), plane_R, plane_t, pts, step)
    alignment = planar_parameters(rig, plane_R, plane_t).alignment
    return PlanarCheck(max(by_axis.values()), max(geometry.values()), by_axis, budget,
                       alignment)
