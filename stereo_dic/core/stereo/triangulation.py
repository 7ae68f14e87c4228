"""Triangulation of stereo pairs, the specimen frame and 3D displacement.

Everything here works on all N points at once (numpy expressions; the triangulation itself
is one compiled loop over the points) and is NaN-safe: a point with a NaN coordinate in either
image comes out as NaN. 3D points are metres in the left optical frame; the ``specimen``
frame of ../shared/INTERFACE.md is a rigid transform applied at the end (``specimen_frame`` /
``to_frame``).

Triangulation is the linear DLT on normalised (undistorted) coordinates, refined by a few
Gauss-Newton steps on the reprojection error in ideal pixels of both cameras. That is the
maximum-likelihood two-view estimate under isotropic pixel noise, like Hartley-Sturm's optimal
method, with a 3 x 3 solve per point.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from stereo_dic.core.stereo.camera import CameraModel, StereoRig
from stereo_dic.errors import InputError

OUTPUT_FRAMES = ("specimen", "left_camera_optical_frame")
#: how 3D points are computed: full triangulation, or the [Nguyen thesis] flat-specimen closed form
RECONSTRUCTIONS = ("general", "planar")
_GN_STEPS = 5


def _as_points(a, name: str) -> np.ndarray:
    pts = np.asarray(a, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise InputError(f"{name} must be an (N, 2) array of pixels, got shape {pts.shape}")
    return pts


def _as_pair(left_px, right_px) -> tuple[np.ndarray, np.ndarray]:
    left_px = _as_points(left_px, "left_px")
    right_px = _as_points(right_px, "right_px")
    if len(left_px) != len(right_px):
        raise InputError(f"left and right point counts differ ({len(left_px)} vs "
                         f"{len(right_px)}); pass the same points of interest to both")
    return left_px, right_px


def _normalised(camera, pixels: np.ndarray, undistorted: bool) -> np.ndarray:
    """Pixels -> ideal normalised coordinates (x/z, y/z); NaN rows stay NaN."""
    out = np.full(pixels.shape, np.nan)
    ok = np.all(np.isfinite(pixels), axis=1)
    if not ok.any():
        return out
    if undistorted:
        Kinv = np.linalg.inv(camera.K)
        h = np.c_[pixels[ok], np.ones(int(ok.sum()))] @ Kinv.T
        out[ok] = h[:, :2] / h[:, 2:]
    else:
        out[ok] = camera.undistort_normalized(pixels[ok])
    return out


def _ideal_pixels(camera, normalised: np.ndarray) -> np.ndarray:
    return normalised @ camera.K[:2, :2].T + camera.K[:2, 2]


@njit(cache=True, nogil=True)
def _solve3_into(H, g, x, min_det):
    """x = H^-1 g for one symmetric 3 x 3 H by the adjugate; False if |det H| <= min_det."""
    a, b, c = H[0, 0], H[0, 1], H[0, 2]
    d, e, f = H[1, 1], H[1, 2], H[2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A + b * B + c * C
    if not abs(det) > min_det:
        return False
    inv = 1.0 / det
    x[0] = (A * g[0] + B * g[1] + C * g[2]) * inv
    x[1] = (B * g[0] + D * g[1] + E * g[2]) * inv
    x[2] = (C * g[0] + E * g[1] + F * g[2]) * inv
    return True


@njit(cache=True, nogil=True)
def _normal_equations_into(J, e, H, g):
    """H = J^T J and g = J^T e over the first three columns of the 4-row J."""
    for a in range(3):
        g[a] = 0.0
        for b in range(3):
            s = 0.0
            for r in range(4):
                s += J[r, a] * J[r, b]
            H[a, b] = s
        for r in range(4):
            g[a] += J[r, a] * e[r]


@njit(cache=True, nogil=True)
def _project_into(X, K, q, J):
    """Ideal pixel q (2,) of the camera-frame point X and d(pixel)/dX into J (2, 3): K2
    [[1/z, 0, -x/z], [0, 1/z, -y/z]] written out entry by entry, x, y normalised."""
    inv_z = 1.0 / X[2]
    nx, ny = X[0] * inv_z, X[1] * inv_z
    fx, skew, fy = K[0, 0], K[0, 1], K[1, 1]
    q[0] = fx * nx + skew * ny + K[0, 2]
    q[1] = fy * ny + K[1, 2]
    J[0, 0] = fx * inv_z
    J[0, 1] = skew * inv_z
    J[0, 2] = -(fx * nx + skew * ny) * inv_z
    J[1, 0] = 0.0
    J[1, 1] = fy * inv_z
    J[1, 2] = -fy * ny * inv_z


@njit(cache=True, nogil=True)
def _triangulate_points(nl, nr, R, T, Kl, Kr, steps, xyz, err):
    """Per point: the linear DLT with P_left = [I|0], P_right = [R|T] (inhomogeneous form, a
    3 x 3 normal-equation solve), then Gauss-Newton on the summed squared reprojection error
    in ideal pixels of both cameras; ``err`` the RMS reprojection error over both cameras.

    A per-point loop: as numpy expressions over all points the same arithmetic took ~100
    small array operations per pair (~5 ms for 2,000 points, holding the GIL).
    Rows of ``xyz``/``err`` stay NaN where an input is NaN, the DLT is singular, or the point
    lies behind a camera."""
    A = np.empty((4, 4))
    H = np.empty((3, 3))
    g = np.empty(3)
    X = np.empty(3)
    Xr = np.empty(3)
    step = np.empty(3)
    q = np.empty(4)  # left then right ideal pixel
    J = np.empty((4, 3))  # their Jacobian d(q)/dX
    ql = np.empty(2)
    qr = np.empty(2)
    Jl = np.empty((2, 3))
    Jr = np.empty((2, 3))
    pix = np.empty(4)
    e = np.empty(4)  # residuals of the current linear system
    for i in range(nl.shape[0]):
        xl, yl, xr, yr = nl[i, 0], nl[i, 1], nr[i, 0], nr[i, 1]
        if not (np.isfinite(xl) and np.isfinite(yl) and np.isfinite(xr) and np.isfinite(yr)):
            continue
        pix[0] = Kl[0, 0] * xl + Kl[0, 1] * yl + Kl[0, 2]
        pix[1] = Kl[1, 0] * xl + Kl[1, 1] * yl + Kl[1, 2]
        pix[2] = Kr[0, 0] * xr + Kr[0, 1] * yr + Kr[0, 2]
        pix[3] = Kr[1, 0] * xr + Kr[1, 1] * yr + Kr[1, 2]
        # DLT rows n * P[2] - P[0..1]: left P = [I|0], right P = [R|T]
        for k in range(4):
            A[0, k] = (xl if k == 2 else 0.0) - (1.0 if k == 0 else 0.0)
            A[1, k] = (yl if k == 2 else 0.0) - (1.0 if k == 1 else 0.0)
        for k in range(3):
            A[2, k] = xr * R[2, k] - R[0, k]
            A[3, k] = yr * R[2, k] - R[1, k]
        A[2, 3] = xr * T[2] - T[0]
        A[3, 3] = yr * T[2] - T[1]
        for r in range(4):
            e[r] = -A[r, 3]
        _normal_equations_into(A, e, H, g)
        if not _solve3_into(H, g, X, 1e-30) or not X[2] > 0.0:
            continue
        ok = True
        for _ in range(steps):
            for a in range(3):
                Xr[a] = R[a, 0] * X[0] + R[a, 1] * X[1] + R[a, 2] * X[2] + T[a]
            _project_into(X, Kl, ql, Jl)
            _project_into(Xr, Kr, qr, Jr)
            for r in range(2):  # the right camera's rows chained through X_r = R X + T
                q[r], q[2 + r] = ql[r], qr[r]
                for b in range(3):
                    J[r, b] = Jl[r, b]
                    J[2 + r, b] = Jr[r, 0] * R[0, b] + Jr[r, 1] * R[1, b] + Jr[r, 2] * R[2, b]
            for r in range(4):
                e[r] = q[r] - pix[r]
            _normal_equations_into(J, e, H, g)
            if not _solve3_into(H, g, step, 0.0):
                ok = False
                break
            biggest = 0.0
            for a in range(3):
                X[a] -= step[a]
                biggest = max(biggest, abs(step[a]))
            if biggest < 1e-12:
                break
        if not ok or not np.isfinite(X[0] + X[1] + X[2]):
            continue
        for a in range(3):
            Xr[a] = R[a, 0] * X[0] + R[a, 1] * X[1] + R[a, 2] * X[2] + T[a]
        if not (X[2] > 0.0 and Xr[2] > 0.0):
            continue
        _project_into(X, Kl, ql, Jl)
        _project_into(Xr, Kr, qr, Jr)
        e2 = 0.0
        for r in range(2):
            e2 += (ql[r] - pix[r]) ** 2 + (qr[r] - pix[2 + r]) ** 2
        xyz[i, 0], xyz[i, 1], xyz[i, 2] = X[0], X[1], X[2]
        err[i] = np.sqrt(0.5 * e2)


def triangulate(rig: StereoRig, left_px, right_px, *,
                undistorted: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """3D points from matched pixels of both cameras.

    ``left_px``, ``right_px`` are (N, 2) pixel positions as the cameras saw them (distorted;
    pass ``undistorted=True`` for ideal pixels). Returns ``xyz`` (N, 3) in metres in the left
    optical frame and the RMS reprojection error per point over both cameras (ideal pixels).
    Rows with a NaN in either input, or that triangulate behind a camera, are NaN.
    """
    left_px, right_px = _as_pair(left_px, right_px)
    return _triangulate_normalised(rig, _normalised(rig.left, left_px, undistorted),
                                   _normalised(rig.right, right_px, undistorted))


def warm_up() -> None:
    """Compile ``_triangulate_points`` (or load it from numba's cache) for the types every
    caller passes, before a stream needs it (see ``core.tracking.warmup``)."""
    camera = CameraModel(np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]]), np.zeros(5),
                         100, 100)
    rig = StereoRig.from_extrinsics(camera, camera, np.eye(3), np.array([-0.1, 0.0, 0.0]))
    _triangulate_normalised(rig, np.full((1, 2), 0.1), np.full((1, 2), 0.1))


def _triangulate_normalised(rig: StereoRig, nl: np.ndarray, nr: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """``triangulate`` from ideal normalised coordinates (the undistortion is the costly
    part, ~2 us per point: callers that also need epipolar distances do it once)."""
    n = len(nl)
    xyz = np.full((n, 3), np.nan)
    err = np.full(n, np.nan)
    _triangulate_points(np.ascontiguousarray(nl, dtype=np.float64),
                        np.ascontiguousarray(nr, dtype=np.float64),
                        np.ascontiguousarray(rig.R, dtype=np.float64),
                        np.ascontiguousarray(rig.T, dtype=np.float64).ravel(),
                        np.ascontiguousarray(rig.left.K, dtype=np.float64),
                        np.ascontiguousarray(rig.right.K, dtype=np.float64), _GN_STEPS, xyz, err)
    return xyz, err


def epipolar_distance(rig: StereoRig, left_px, right_px, *, undistorted: bool = False,
                      signed: bool = False) -> np.ndarray:
    """Symmetric distance (pixels) of each pair to the other's epipolar line.

    The mean of the right point's distance to the left point's epipolar line and vice versa,
    in ideal (undistorted) pixels. ``signed=True`` keeps the sign of x_r^T F x_l, which lets
    a caller tell a systematic shift (a moved camera) from random matching noise.
    """
    left_px, right_px = _as_pair(left_px, right_px)
    return _epipolar_normalised(rig, _normalised(rig.left, left_px, undistorted),
                                _normalised(rig.right, right_px, undistorted), signed)


def _epipolar_normalised(rig: StereoRig, nl: np.ndarray, nr: np.ndarray,
                         signed: bool) -> np.ndarray:
    hl = np.c_[_ideal_pixels(rig.left, nl), np.ones(len(nl))]
    hr = np.c_[_ideal_pixels(rig.right, nr), np.ones(len(nr))]
    F = rig.fundamental_matrix()
    line_r = hl @ F.T  # epipolar lines in the right image
    line_l = hr @ F  # epipolar lines in the left image
    algebraic = np.sum(hr * line_r, axis=1)
    d = 0.5 * algebraic * (1.0 / np.hypot(line_r[:, 0], line_r[:, 1])
                           + 1.0 / np.hypot(line_l[:, 0], line_l[:, 1]))
    return d if signed else np.abs(d)


def specimen_frame(xyz_ref, valid=None, *,
                   left_x_axis=(1.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """The ``specimen`` frame of the reference points: rotation ``R`` and ``origin``.

    The origin is the centroid of the valid reference points, z the normal of their
    least-squares plane pointing towards the cameras (the left camera centre, the origin of
    the left optical frame), x the left image's x axis projected onto that plane, y = z x x.
    ``R`` has the specimen axes as rows (in left optical coordinates), so a point maps as
    ``R @ (X - origin)`` (see ``to_frame``).
    """
    pts = np.asarray(xyz_ref, dtype=np.float64).reshape(-1, 3)
    mask = np.all(np.isfinite(pts), axis=1)
    if valid is not None:
        mask &= np.asarray(valid, dtype=bool).ravel()
    if mask.sum() < 3:
        raise InputError(f"the specimen frame needs at least 3 valid reference points, got "
                         f"{int(mask.sum())}; check the stereo match of the reference pair")
    p = pts[mask]
    origin = p.mean(axis=0)
    _, s, vh = np.linalg.svd(p - origin, full_matrices=False)
    if s[1] <= 1e-9 * max(s[0], 1e-300):
        raise InputError("the valid reference points are collinear; no specimen plane exists")
    z = vh[2]
    if np.dot(z, -origin) < 0:  # point towards the cameras
        z = -z
    x_hint = np.asarray(left_x_axis, dtype=np.float64)
    x = x_hint - np.dot(x_hint, z) * z
    if np.linalg.norm(x) < 1e-6:
        raise InputError("left_x_axis is perpendicular to the specimen plane; pass another axis")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.vstack([x, y, z]), origin


def to_frame(xyz, R, origin) -> np.ndarray:
    """Points (N, 3) in the left optical frame -> the frame of (R, origin)."""
    return (np.asarray(xyz, dtype=np.float64) - np.asarray(origin)) @ np.asarray(R).T


@dataclass(frozen=True)
class PointsResult:
    """One stereo pair's 3D result; every array is flat (N,) or (N, 3), NaN where not valid."""

    xyz: np.ndarray
    dxyz: np.ndarray
    zncc: np.ndarray
    valid: np.ndarray
    reprojection_error: np.ndarray
    epipolar_distance: np.ndarray  # signed, pixels
    epipolar_rms_px: float
    frame: str

    @property
    def valid_fraction(self) -> float:
        return float(np.mean(self.valid)) if self.valid.size else 0.0


@dataclass(frozen=True)
class ReconstructorState:
    """What a ``StereoReconstructor`` needs to go on exactly where it was (``state`` /
    ``restore``): the rig and the tracked pixels of the reference pair, the settings, and the
    self-recalibrations applied since, in order (side, rotation). Replaying them on the
    reference rig gives back the corrected rig, the planar plane and the frame turn."""

    rig: StereoRig
    left_px: np.ndarray
    right_px: np.ndarray
    valid: np.ndarray
    method: str = "general"
    output_frame: str = "specimen"
    max_reprojection_px: float | None = 2.0
    left_x_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    corrections: tuple[tuple[str, np.ndarray], ...] = ()


class StereoReconstructor:
    """Holds the reference state and turns each tracked stereo pair into 3D displacement.

    ``max_reprojection_px`` rejects pairs whose rays miss each other by more than that (a bad
    match or a moved camera); ``None`` keeps every triangulated pair.

    ``method``: ``general`` (triangulation with the full calibration) or ``planar``, the
    flat-specimen closed form of the first seed's Appendix C (``planar.PlanarMethod``) on the
    specimen plane fitted to the triangulated reference pair; the reprojection test and the
    epipolar distances stay those of the full calibration. ``planar_check`` then says what
    the rig's deviation from that method's assumptions costs (``planar.check_planar_rig``).

    The ``specimen`` frame (``specimen_pose``) is fixed by ``set_reference`` whatever
    ``output_frame`` is, so ``output_frame`` can change at run time (``configure``).
    """

    def __init__(self, rig: StereoRig, *, output_frame: str = "specimen",
                 max_reprojection_px: float | None = 2.0,
                 left_x_axis=(1.0, 0.0, 0.0), method: str = "general") -> None:
        if method not in RECONSTRUCTIONS:
            raise InputError(f"method must be one of {RECONSTRUCTIONS}, got {method!r}")
        self.rig = rig
        self.method = method
        self.left_x_axis = left_x_axis
        self.xyz_ref: np.ndarray | None = None
        self.valid_ref: np.ndarray | None = None
        self.frame_R = np.eye(3)
        self.frame_origin = np.zeros(3)
        self.specimen_pose: tuple[np.ndarray, np.ndarray] | None = None
        self.planar = None  # planar.PlanarMethod when method == "planar"
        self.planar_plane: tuple[np.ndarray, np.ndarray] | None = None  # its plane_R, plane_t
        self.planar_check = None  # planar.PlanarCheck of the reference
        self._reference: tuple | None = None  # xyz, reprojection error, valid as given
        self._left_turn = np.eye(3)  # reference left frame -> current (self-recalibration)
        self.recalibrated: str | None = None
        self._given: tuple | None = None  # rig, left_px, right_px, valid of set_reference
        self._planar_bias: np.ndarray | None = None  # (N, 3), see _planar_offset
        self._corrections: list[tuple[str, np.ndarray]] = []
        self.output_frame = output_frame
        self.max_reprojection_px = max_reprojection_px
        self.configure(output_frame=output_frame, max_reprojection_px=max_reprojection_px)

    @property
    def has_reference(self) -> bool:
        return self.xyz_ref is not None

    def configure(self, *, output_frame: str, max_reprojection_px: float | None) -> None:
        """Change the output frame and the reprojection limit (from the next pair on); the
        reference, the specimen frame and a self-recalibration are kept."""
        if output_frame not in OUTPUT_FRAMES:
            raise InputError(f"output_frame must be one of {OUTPUT_FRAMES}, got {output_frame!r}")
        if output_frame == "specimen" and self._reference is not None \
                and self.specimen_pose is None:
            raise InputError("the reference points define no specimen plane; keep "
                             "output_frame left_camera_optical_frame")
        self.output_frame = output_frame
        self.max_reprojection_px = max_reprojection_px
        if self._reference is not None:
            self._validate_reference()

    def correct_camera_motion(self, side: str, rotation) -> None:
        """Self-recalibration: one camera turned about its centre by ``rotation`` (its old
        optical frame -> its new one, e.g. ``rig_health.CameraMotion.rotation``).

        The reference state stays; later pairs are triangulated with the corrected rig and
        expressed in the reference's frame. Reported in ``recalibrated``; use only when the
        rig monitor says exactly one camera moved.
        """
        Rd = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        cam = getattr(self.rig, side)
        moved = cam.with_pose(Rd @ cam.R, Rd @ cam.t)
        if side == "left":
            self.rig = StereoRig(moved, self.rig.right)
            self._left_turn = Rd @ self._left_turn
        elif side == "right":
            self.rig = StereoRig(self.rig.left, moved)
        else:
            raise InputError(f"side must be 'left' or 'right', got {side!r}")
        self._corrections.append((side, Rd.copy()))
        if self.planar is not None:
            # the same specimen plane, seen from the corrected (current) left frame
            L = self._left_turn
            self.planar = _planar_method(self.rig, L @ self.planar_plane[0],
                                         L @ self.planar_plane[1])
            self._planar_bias = self._planar_offset()
        self.recalibrated = side

    def _planar_offset(self) -> np.ndarray:
        """The planar method's position error at each reference point under the corrected rig.

        The closed form is exact only on the rig it assumes; a bumped camera breaks that, and
        its position error (~0.3 % of the distance for a 0.05 deg pan) would read as
        displacement, since the reference was taken before the bump. Reprojecting the
        reference points into the corrected cameras and taking the method's error there makes
        the reference and the later pairs share the bias, as they do without a bump."""
        self._planar_bias = None
        X = self._reference[0]  # the reference left frame
        ok = np.all(np.isfinite(X), axis=1)
        here = StereoRig.from_extrinsics(self.rig.left, self.rig.right, self.rig.R, self.rig.T)
        now = X[ok] @ self._left_turn.T  # -> the current left frame, where `here` has its origin
        left_px = np.full((len(X), 2), np.nan)
        right_px = np.full((len(X), 2), np.nan)
        left_px[ok], right_px[ok] = here.left.project(now), here.right.project(now)
        xyz, _, _, _ = self._triangulate(left_px, right_px, ok)
        return np.where(np.isfinite(xyz), xyz - X, 0.0)

    def _triangulate(self, left_px, right_px, valid):
        """xyz, reprojection error, ok and the signed epipolar distances (one undistortion
        per camera for both); xyz from the planar method when it is the one in use."""
        left_px, right_px = _as_pair(left_px, right_px)
        nl = _normalised(self.rig.left, left_px, False)
        nr = _normalised(self.rig.right, right_px, False)
        xyz, err = _triangulate_normalised(self.rig, nl, nr)
        epi = _epipolar_normalised(self.rig, nl, nr, True)
        if self.planar is not None:
            xyz = np.where(np.isfinite(xyz), self.planar.points(left_px, right_px), np.nan)
        xyz = xyz @ self._left_turn  # current left frame -> the reference's (R^T x, rows)
        if self._planar_bias is not None:
            xyz = xyz - self._planar_bias
        ok = np.asarray(valid, dtype=bool).ravel() & np.all(np.isfinite(xyz), axis=1)
        if self.max_reprojection_px is not None:
            ok &= err <= self.max_reprojection_px
        return xyz, err, ok, epi

    def set_reference(self, left_px, right_px, valid=None, zncc_left=None,
                      zncc_right=None) -> PointsResult:
        """Triangulate the reference pair; fixes the specimen frame (and, for ``planar``, the
        specimen plane of the method); returns its result."""
        left_px = _as_points(left_px, "left_px")
        if valid is None:
            valid = np.ones(len(left_px), dtype=bool)
        self.planar = self.planar_check = self._planar_bias = None
        self._left_turn = np.eye(3)
        self.recalibrated = None
        self._corrections = []
        self._given = (self.rig, left_px.copy(), np.array(right_px, dtype=np.float64),
                       np.asarray(valid, dtype=bool).ravel().copy())
        xyz, err, ok, epi = self._triangulate(left_px, right_px, valid)
        try:
            R, origin = specimen_frame(xyz, ok, left_x_axis=self.left_x_axis)
            self.specimen_pose = (R, origin)
        except InputError:
            if self.output_frame == "specimen" or self.method == "planar":
                raise
            self.specimen_pose = None
        if self.method == "planar":
            from stereo_dic.core.stereo.planar_rig import check_planar_rig
            self.planar_plane = (R.T, origin)
            self.planar = _planar_method(self.rig, R.T, origin)
            self.planar_check = check_planar_rig(self.rig, R.T, origin, xyz[ok])
            xyz, err, ok, epi = self._triangulate(left_px, right_px, valid)
        self._reference = (xyz, err, np.asarray(valid, dtype=bool).ravel().copy())
        ok = self._validate_reference()
        return self._result(np.where(ok[:, None], xyz, np.nan), err, ok, epi, zncc_left,
                            zncc_right)

    def state(self) -> ReconstructorState:
        """The reference and the corrections made since, for ``restore``."""
        if self._given is None:
            raise InputError("no reference state yet: call set_reference first")
        rig, left_px, right_px, valid = self._given
        return ReconstructorState(
            rig, left_px.copy(), right_px.copy(), valid.copy(), self.method,
            self.output_frame, self.max_reprojection_px, tuple(self.left_x_axis),
            tuple((side, R.copy()) for side, R in self._corrections))

    def restore(self, state: ReconstructorState) -> None:
        """Take up a saved state: later ``update`` calls give what the saved reconstructor
        would have given."""
        if state.method not in RECONSTRUCTIONS:
            raise InputError(f"method must be one of {RECONSTRUCTIONS}, got {state.method!r}")
        self.rig, self.method = state.rig, state.method
        self.left_x_axis = state.left_x_axis
        self._reference = self._given = None
        self._corrections = []
        self.configure(output_frame=state.output_frame,
                       max_reprojection_px=state.max_reprojection_px)
        self.set_reference(state.left_px, state.right_px, state.valid)
        for side, rotation in state.corrections:
            self.correct_camera_motion(side, rotation)

    def _validate_reference(self) -> np.ndarray:
        """Reference points and frame under the current settings."""
        xyz, err, valid = self._reference
        ok = valid & np.all(np.isfinite(xyz), axis=1)
        if self.max_reprojection_px is not None:
            ok &= err <= self.max_reprojection_px
        self.xyz_ref, self.valid_ref = np.where(ok[:, None], xyz, np.nan), ok
        if self.output_frame == "specimen":
            self.frame_R, self.frame_origin = self.specimen_pose
        else:
            self.frame_R, self.frame_origin = np.eye(3), np.zeros(3)
        return ok

    def update(self, left_px, right_px, valid=None, zncc_left=None,
               zncc_right=None) -> PointsResult:
        """3D position and displacement from the reference for the current tracked pair."""
        if self.xyz_ref is None:
            raise InputError("no reference state: call set_reference with the first pair first")
        left_px = _as_points(left_px, "left_px")
        if len(left_px) != len(self.xyz_ref):
            raise InputError(f"{len(left_px)} points but the reference has "
                             f"{len(self.xyz_ref)}; the point grid must not change")
        if valid is None:
            valid = np.ones(len(left_px), dtype=bool)
        xyz, err, ok, epi = self._triangulate(left_px, right_px, valid)
        ok &= self.valid_ref
        return self._result(xyz, err, ok, epi, zncc_left, zncc_right)

    def _result(self, xyz, err, ok, epi, zncc_left, zncc_right) -> PointsResult:
        n = len(xyz)
        dxyz = xyz - self.xyz_ref if self.xyz_ref is not None else np.zeros((n, 3))
        if self.output_frame == "specimen":
            xyz = to_frame(xyz, self.frame_R, self.frame_origin)
            dxyz = dxyz @ self.frame_R.T
        zncc = _lower_zncc(zncc_left, zncc_right, n)
        xyz = np.where(ok[:, None], xyz, np.nan)
        dxyz = np.where(ok[:, None], dxyz, np.nan)
        epi = np.where(ok, epi, np.nan)
        err = np.where(ok, err, np.nan)
        zncc = np.where(ok, zncc, np.nan)
        rms = float(np.sqrt(np.mean(epi[ok] ** 2))) if ok.any() else float("nan")
        return PointsResult(xyz, dxyz, zncc, ok, err, epi, rms, self.output_frame)


def _planar_method(rig: StereoRig, plane_R, plane_t):
    from stereo_dic.core.stereo.planar_rig import PlanarMethod
    return PlanarMethod(rig, plane_R, plane_t)


def _lower_zncc(zl, zr, n: int) -> np.ndarray:
    if zl is None and zr is None:
        return np.full(n, np.nan)
    parts = [np.asarray(z, dtype=np.float64).ravel() for z in (zl, zr) if z is not None]
    return np.minimum.reduce(parts) if len(parts) > 1 else parts[0]
